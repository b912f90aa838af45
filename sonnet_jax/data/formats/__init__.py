"""Loaders for the real HHCD files (the reference pipeline's formats) and `import_real`.

One module per format: `openpose` (keypoint JSONs), `rtgene` (gaze and head-pose CSVs),
`speaking` (speaking status), `elan` (.eaf annotations), `samples` (the reference's
all_samples.npy); `common` holds what they share; `importer` holds `import_real`, which reads
them all and writes a sessions directory. The public names are re-exported here.

Every loader checks its input and raises `DataError` (a ValueError) whose message
names the file and the problem; nothing damaged passes through silently. The
exact layouts, ordering choices and repairs are documented in docs/formats.md.

Per-frame layout of one diner (spec.FEATURE_GROUPS, 173 values):
  body (28)  = x of the 14 kept BODY_25 points (spec.BODY25_KEEP order), then their y
  face (140) = x of the 70 face points, then their y
  gaze (2), headpose (2) from RT-GENE, speaking (1).
"All x then all y" is the reference pipeline's order (it concatenates the x block
and the y block). A keypoint with confidence 0 (OpenPose writes 0, 0, 0) is NaN.
"""

from sonnet_jax.data.formats.elan import EAF_TIERS, FOOD_LIFTED_VALUES, find_eaf_files, load_eaf
from sonnet_jax.data.formats.importer import import_real
from sonnet_jax.data.formats.openpose import OPENPOSE_WIDTH, load_openpose_dir
from sonnet_jax.data.formats.rtgene import load_rtgene_csv
from sonnet_jax.data.formats.samples import load_all_samples, read_sample_array
from sonnet_jax.data.formats.speaking import load_speaking, load_speaking_status, speaking_of

__all__ = [
    "EAF_TIERS",
    "FOOD_LIFTED_VALUES",
    "OPENPOSE_WIDTH",
    "load_openpose_dir",
    "load_rtgene_csv",
    "load_speaking_status",
    "speaking_of",
    "read_sample_array",
    "load_speaking",
    "load_eaf",
    "find_eaf_files",
    "load_all_samples",
    "import_real",
]
