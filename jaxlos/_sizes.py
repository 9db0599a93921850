"""Size checks made before anything compiles: what a run will take (variant-steps, bytes
of one chunk, of the traces, of the results table, the variant count of a sweep), refused
past a limit with the estimate and the key to change. ``--allow-large`` lifts the limits
for those who mean it (a sweep's chunks still keep to its memory budget)."""

import math

import jax
import numpy as np

from ._config import ConfigError

# About an hour of a sweep on a 16-core CPU at the measured 1e8-3e8 variant-steps/s
# (benchmarks/README.md); a simulate of one variant runs about 1e7 steps/s.
MAX_VARIANT_STEPS = 1e12
MAX_SIMULATE_STEPS = 1e10
MAX_BYTES = 16e9  # one chunk, the traces of a simulate, the results table, a delay line
MAX_VARIANTS = 1e8
ALLOW = "pass --allow-large to run it anyway"


class SizeError(ConfigError):
    """A run past a size limit: ``file: key 'k': expected at most L (...), got an estimate
    of E``."""

    def __init__(self, source, key, what, estimate, limit, unit=""):
        self.estimate, self.limit = estimate, limit
        super().__init__(
            source, key, f"a run of at most {_num(limit)}{unit} {what} (change '{key}', or "
            f"{ALLOW})",
        )  # fmt: skip
        self.args = (f"{self.args[0]}, got an estimate of {_num(estimate)}{unit}",)


def _num(x) -> str:
    return f"{x:.3g}"


def check_size(source, key, what, estimate, limit, allow_large=False, unit=""):
    """Refuse ``estimate`` past ``limit`` (unless ``allow_large``)."""
    if not allow_large and not estimate <= limit:
        raise SizeError(source, key, what, estimate, limit, unit)


def gb(nbytes) -> float:
    return nbytes / 1e9


def steps_of(params) -> int:
    """Current-loop steps (each ``substeps`` RK4 steps) of one variant's horizon."""
    sim = params.sim
    return int(sim.n_rate) * int(sim.n_current) * int(sim.substeps)


def delay_bytes(params, itemsize=8) -> int:
    return int(params.sim.delay) * len(params.axes) * itemsize


def trace_bytes(params) -> int:
    """Bytes of a simulate's traces (every rate-loop sample kept): the outputs of one
    `step`, from its traced shapes, times the samples."""
    leaves = jax.tree_util.tree_leaves(jax.eval_shape(_one_sample, params))
    per_sample = sum(math.prod(x.shape) * x.dtype.itemsize for x in leaves)
    return int(per_sample) * int(params.sim.n_rate)


def _one_sample(params):
    """One rate-loop sample's outputs (a module-level function: jax keeps its trace, so
    sizing each of a command's runs traces it once)."""
    from ._loop import init_state, loop_params, step, step_inputs

    params = loop_params(params)
    return step(params, init_state(params), step_inputs(params, 0))[1]


def check_delay(params, source):
    """A delay line longer than the horizon: no command would ever arrive, and each step
    would shift the whole line (no --allow-large for this one)."""
    if params.sim.delay > params.sim.n_rate:
        raise ConfigError(
            source, "sim.delay_samples",
            f"a delay shorter than the horizon ({params.sim.n_rate} rate-loop samples)",
            params.sim.delay,
        )  # fmt: skip


def steps_key(params, limit) -> str:
    """The key to change for too many current-loop steps: ``sim.substeps`` where the run
    would fit with one substep, else ``sim.horizon``."""
    sim = params.sim
    if sim.substeps > 1 and steps_of(params) / sim.substeps <= limit:
        return "sim.substeps"
    return "sim.horizon"


def check_simulate(params: dict, source, allow_large=False, repeats=1):
    """``jaxlos simulate`` (and ``reproduce``): the steps of all runs together (each
    controller's, ``repeats`` times), the traces of one run per controller held at once
    (on the device and as the host copy written out), and each delay line."""
    limit = MAX_SIMULATE_STEPS / (len(params) * repeats)  # per run
    for p in params.values():
        check_delay(p, source)
        check_size(source, steps_key(p, limit), "current-loop steps", steps_of(p) * len(params)
                   * repeats, MAX_SIMULATE_STEPS, allow_large)  # fmt: skip
        check_size(source, "sim.delay_samples", "GB of delay line", gb(delay_bytes(p)),
              gb(MAX_BYTES), allow_large)  # fmt: skip
    runs = f"GB of traces ({len(params)} controller(s), device and host copies)"
    traces = 2 * sum(trace_bytes(p) for p in params.values())
    check_size(source, "sim.horizon", runs, gb(traces), gb(MAX_BYTES), allow_large)


def grid_count(table: dict) -> tuple:
    """``(variants, key)`` of a raw sweep spec table, without building its grid: the
    product of the axis lengths, the Monte Carlo samples and the controllers; ``key`` is
    the largest factor's key. Malformed entries count as 1 (the spec parser reports them)."""
    factors = []
    grid = table.get("grid", [])
    for i, item in enumerate(grid if isinstance(grid, list) else []):
        if not isinstance(item, dict):
            continue
        values, num = item.get("values"), item.get("num")
        if isinstance(values, list):
            factors.append((len(values), f"grid.{i}.values"))
        elif isinstance(num, (int, float)) and not isinstance(num, bool) and np.isfinite(num):
            factors.append((max(float(num), 1.0), f"grid.{i}.num"))
    mc = table.get("monte_carlo")
    if isinstance(mc, dict):
        s = mc.get("samples")
        if isinstance(s, (int, float)) and not isinstance(s, bool) and np.isfinite(s):
            factors.append((max(float(s), 1.0), "monte_carlo.samples"))
    c = table.get("controllers")
    if isinstance(c, list):
        factors.append((max(len(c), 1), "controllers"))
    total = math.prod(float(f) for f, _ in factors) if factors else 1.0
    key = max(factors, key=lambda f: f[0])[1] if factors else "grid"
    return total, key


def check_sweep_count(table: dict, source, allow_large=False):
    n, key = grid_count(table)
    check_size(source, key, "variants", n, MAX_VARIANTS, allow_large)


def check_sweep(spec, variants, dtype, allow_large=False):
    """A built sweep: its variant-steps and its results table."""
    steps = sum(len(g.rows) * g.steps for g in variants.groups)
    horizon_key = "sim.horizon" if "sim.horizon" not in spec.axis_keys else "grid (sim.horizon)"
    check_size(spec.source, horizon_key, "variant-steps", steps, MAX_VARIANT_STEPS, allow_large)
    columns = len(variants.columns) + len(variants.axes) * 16 + 1
    table = variants.n * columns * 8 * 2  # the npz columns and the CSV being written
    check_size(spec.source, "grid", "GB of results table", gb(table), gb(MAX_BYTES), allow_large)
    for g in variants.groups:
        check_delay(g.params, spec.source)
        check_size(spec.source, "sim.delay_samples", "GB of delay line per variant",
              gb(delay_bytes(g.params, dtype.itemsize)), gb(MAX_BYTES), allow_large)  # fmt: skip
