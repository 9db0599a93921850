"""Robustness sweeps: grids and Monte Carlo draws over any numeric config key, for one or
several controllers, chunked to a memory budget and sharded over every visible device.

From code::

    from jaxlos import sweep
    spec = sweep.load_spec("configs/sweep_load.toml")
    result = sweep.run_sweep(spec, out="runs/sweep_load")     # result.table: numpy columns
    values = sweep.draw_values({"plant.inertia_scale": [0.8, 1.2]}, n=256, seed=0)
    params = jaxlos.load_batch("configs/case2.toml", values)   # batched Params
    metrics = sweep.run_batch(params)                          # "pitch.rms_error_deg_s" -> array

Draws, batches, groups and chunks are jaxlos' variants layer (`jaxlos.load_batch`;
`jaxlos.internal.Draw`, `Group`, `plan_chunks`), shared with `jaxlos tune`.
"""

from .._variants import Draw as Draw
from .._variants import draw_values as draw_values
from ._grid import Variants as Variants
from ._grid import build_variants as build_variants
from ._grid import grid_values as grid_values
from ._run import SweepResult as SweepResult
from ._run import run_batch as run_batch
from ._run import run_sweep as run_sweep
from ._spec import GridAxis as GridAxis
from ._spec import SweepSpec as SweepSpec
from ._spec import load_spec as load_spec
from ._spec import spec_from_dict as spec_from_dict
from ._table import read_table as read_table

__all__ = [
    "SweepSpec",
    "GridAxis",
    "load_spec",
    "spec_from_dict",
    "build_variants",
    "Variants",
    "grid_values",
    "run_batch",
    "run_sweep",
    "SweepResult",
    "read_table",
    "Draw",
    "draw_values",
]
