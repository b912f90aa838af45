"""Frame cleaning in numpy, the same rules as the window cache (sonnet_jax.data.windows.clean_features).

RT-GENE columns (gaze, head pose) with gaps are interpolated linearly over time (edges hold the
nearest value; a column with no value at all becomes 0); every other missing value (OpenPose
points, speaking status) becomes 0.

Missing means NaN or infinite: a detector that writes ``Infinity`` delivered no value, and an
infinite feature would otherwise become +-3.4e38 and saturate the model (one such value made
the streaming predictor feed with p = 1).
"""

from __future__ import annotations

import numpy as np

RTGENE_GROUPS = ("gaze", "headpose")


def interp_columns(groups_widths) -> list[int]:
    """Indices of the RT-GENE columns in a frame laid out as ``[(group, width), ...]``."""
    cols, start = [], 0
    for name, width in groups_widths:
        if name in RTGENE_GROUPS:
            cols.extend(range(start, start + int(width)))
        start += int(width)
    return cols


def clean_frames(features: np.ndarray, groups_widths) -> np.ndarray:
    """(..., n_frames, W) with NaN or +-Inf -> cleaned float32 copy; the time axis is the second to last.

    ``groups_widths`` is the frame layout, e.g. the bundle's ``[("body", 28), ...]``; W must be its
    total width.
    """
    with np.errstate(over="ignore"):  # a float64 beyond the float32 range becomes inf: missing, below
        f = np.array(features, dtype=np.float32, copy=True)
    width = sum(int(w) for _, w in groups_widths)
    if f.ndim < 2 or f.shape[-1] != width:
        raise ValueError(f"clean_frames: frames must be (..., n_frames, {width}), got {f.shape}")
    f[np.isinf(f)] = np.nan
    rt = interp_columns(groups_widths)
    if rt:
        lead = f.reshape((-1,) + f.shape[-2:])  # view: (D, n, W)
        t = np.arange(f.shape[-2])
        for d in range(lead.shape[0]):
            for c in rt:
                col = lead[d, :, c]
                ok = ~np.isnan(col)
                if ok.all():
                    continue
                if not ok.any():
                    col[:] = 0.0
                else:
                    col[~ok] = np.interp(t[~ok], t[ok], col[ok])
    np.nan_to_num(f, copy=False, nan=0.0)
    return f
