"""`sonnet-jax sweep`: a grid of LOSO runs from a TOML file, resumable, local or on Ray.

A sweep file (see sweeps/*.toml and docs/sweeps.md):

    name = "gamma_lr"
    preset = "quick"                 # tiny | quick | paper; `--preset` overrides it
    [data]
    source = "synth"                 # "synth" or a path: sessions directory, window cache, all_samples.npy
    seed = 0                         # synthetic generator seed (synth only)
    [grid]                           # every value a list; the Cartesian product gives the points
    model = ["triplet-sonnet", "couplet-sonnet"]
    gamma = [1, 25, 50, 100]
    lr = [1e-4, 3e-4, 1e-3]
    [options]                        # fixed run_loso keywords for every point
    criterion = "val_loss"
    [models.svm]                     # per-model axes: a list replaces the axis, [] removes it, a scalar fixes it
    gamma = [100]
    [presets.quick]                  # entries that replace the above when the sweep runs at that preset
    grid = { gamma = [10], lr = [1e-3] }
    [select]
    criterion = "val_loss"           # nested selection: val_loss (lower) or val_f1 (higher)
    over = ["gamma", "lr"]           # the hyperparameters chosen per fold; the other axes name variants
    metric = "nmcc"                  # best-on-test view, heatmap, Wilcoxon

SWEEP_DIR/
  sweep.json          the resolved sweep (preset, data, points in grid order)
  data/               synthetic sessions and the window cache (when the sweep builds them)
  points/NAME/        one run directory per grid point (sonnet_jax.train.runners) plus point.json
  points/NAME.lock    held while a process runs the point (pid, host, heartbeat)
  results.csv         one row per grid point and fold, rebuilt from the run directories

Baselines ignore hyperparameters they do not have (always-feed: gamma, lr, seed; svm: lr), so those
axes collapse for them. Grid batching (local backend, default on): the points of one neural model
that differ only in gamma and lr train as ONE batched job, every (point, fold) a slot of one
compiled program (train/runners.py run_loso_grid; the folded-gamma equivalence is in train/folded_gamma.py and
tested); each point still gets its own run directory. `batch_grid=False` (CLI `--no-batch-grid`)
runs every point on its own. Ray runs one point per task.
"""

from sonnet_jax.sweep.config import Point, SweepConfig, expand_grid, load_sweep, point_name, sweep_from_dict
from sonnet_jax.sweep.results import collect_results, is_done, is_sweep_dir, point_dir, read_results, write_results
from sonnet_jax.sweep.runners import expand_grid_from_disk, grid_groups, run_sweep
from sonnet_jax.sweep.select import best_on_test, nested_select, point_axes, variant_columns

__all__ = [
    "Point",
    "SweepConfig",
    "best_on_test",
    "collect_results",
    "expand_grid",
    "expand_grid_from_disk",
    "grid_groups",
    "is_done",
    "is_sweep_dir",
    "load_sweep",
    "nested_select",
    "point_axes",
    "point_dir",
    "point_name",
    "read_results",
    "run_sweep",
    "sweep_from_dict",
    "variant_columns",
    "write_results",
]
