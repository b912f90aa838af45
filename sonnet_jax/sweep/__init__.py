"""`sonnet-jax sweep`: a grid of LOSO runs from a TOML file, resumable, local or on Ray.

The pieces, one job a module: `config` (the sweep file's schema and the grid of points),
`data` (the one window cache a sweep reads), `runners` (local grid-batched and Ray runs, the sweep
directory's layout), `results` (the results table), `select` (nested selection on validation
only), `report` (the paper-style tables and plots). docs/sweeps.md describes the file and the
directory.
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
