"""Sweep specs: a TOML file (or a dict) naming a base scenario, controllers, grid axes and
Monte Carlo draws, parsed and checked here before anything compiles.

A spec's keys (see ``configs/sweep_*.toml``)::

    config = "case2.toml"            # base scenario, relative to the spec file
    controllers = ["pid", "sosmc_ftdo"]   # set on every axis; default: the config's
    dtype = "float32"                # default: JAX's default float
    memory_budget_gb = 4.0           # per chunk in flight (params, loop state, XLA temps)
    chunk_size = 32768               # at most this many variants per chunk (default:
                                     # 32768 per CPU device, 2^20 per accelerator)
    [overrides]                      # dotted keys applied to every variant
    "sim.horizon" = 1.0
    [controller_overrides.pid]       # dotted keys for one controller only
    "pitch.gains.kp" = 150.0
    [[grid]]                         # one axis of the cartesian product
    key = "pitch.load_torque.sines.0.amp"
    start = 0.05, stop = 1.0, num = 64, spacing = "linear"   # or "log"; or values = [..]
    label = "load sine amplitude", unit = "N m", mark = 0.35, mark_label = "Case 2"
    [monte_carlo]                    # `samples` draws at every grid point
    samples = 100, seed = 0, vary_noise_seed = true
    [[monte_carlo.draw]]             # a draw (`jaxlos.Draw`), the schema of tuning jobs
    key = "plant.inertia_scale", dist = "uniform", low = 0.8, high = 1.2
    [plot]
    metric = "rms_error_deg_s"       # or a list; "pitch.rms_error_deg_s" names the axis
    x = "...", y = "...", reduce = "mean", log_color = true
"""

import copy
import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .._config import ConfigError, _Reader, check_depth, merge, read_toml, split_key
from .._metrics import METRICS
from .._resources import find_config
from .._sizes import check_sweep_count
from .._variants import parse_draw
from ..controllers import CONTROLLERS

SPACINGS = ("linear", "log")
REDUCTIONS = ("mean", "median", "max", "min")
DTYPES = ("float32", "float64")
DEFAULT_BUDGET_GB = 4.0  # safe on a 24 GiB machine: the chunk, its host copy, the table
# Cap on variants per chunk and device, for progress and resume granularity: on CPU a
# chunk of Case 2 then takes about a minute; accelerators need larger batches to fill.
DEFAULT_CHUNK = {"cpu": 32768, "other": 1 << 20}


@dataclass(frozen=True)
class GridAxis:
    key: str  # dotted config key, e.g. "pitch.load_torque.sines.0.amp"
    values: np.ndarray
    spacing: str = "linear"  # how the values were made; "log" also means a log plot axis
    label: str | None = None
    unit: str | None = None
    mark: float | None = None  # a reference value drawn on plots (e.g. the Table I gain)
    mark_label: str | None = None
    explicit: bool = False  # given as a list of values (not start/stop/num)


@dataclass(frozen=True)
class PlotSpec:
    metrics: tuple = ("rms_error_deg_s",)
    x: str | None = None  # grid keys of the heatmap axes (default: the first two)
    y: str | None = None
    reduce: str = "mean"  # over Monte Carlo samples and the grid axes not plotted
    log_color: bool = True


@dataclass(frozen=True)
class SweepSpec:
    """A parsed, checked sweep (see the module docstring for the keys)."""

    source: str  # the spec file (or "<dict>"), named in every error
    name: str
    config_source: str  # the base scenario's file, or "<dict>"
    config: dict  # the base scenario table with the spec's overrides applied
    controllers: tuple | None  # None: keep the config's controllers
    controller_overrides: dict = field(default_factory=dict)
    grid: tuple = ()
    draws: tuple = ()
    samples: int = 1
    mc_seed: int = 0
    vary_noise_seed: bool = False
    dtype: str | None = None
    memory_budget_gb: float = DEFAULT_BUDGET_GB
    chunk_size: int | None = None  # None: DEFAULT_CHUNK per device
    plot: PlotSpec = PlotSpec()
    description: str = ""

    @property
    def axis_keys(self) -> tuple:
        return tuple(a.key for a in self.grid) + tuple(d.key for d in self.draws)

    def resolved(self) -> dict:
        """Everything that decides the results (not the chunking, not the pictures)."""
        return dict(
            config=self.config,
            controllers=self.controllers,
            controller_overrides=self.controller_overrides,
            grid=[(a.key, np.asarray(a.values, float).tolist()) for a in self.grid],
            draws=[(d.key, d.dist, list(d.args)) for d in self.draws],
            samples=self.samples,
            mc_seed=self.mc_seed,
            vary_noise_seed=self.vary_noise_seed,
            dtype=self.dtype,
        )

    @property
    def hash(self) -> str:
        """SHA-256 of `resolved`: a resumed output folder must carry the same one."""
        text = json.dumps(self.resolved(), sort_keys=True, default=_json_default)
        return hashlib.sha256(text.encode()).hexdigest()


def _json_default(x):
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    raise TypeError(f"not serializable: {type(x)}")


# -- parsing ----------------------------------------------------------------------------


def load_spec(path, overrides: dict | None = None, allow_large=False) -> "SweepSpec":
    """Read and check a sweep spec TOML file. ``overrides`` replace top-level spec keys
    (e.g. ``{"memory_budget_gb": 1.0}``)."""
    path = Path(path)
    table = read_toml(path)
    table.update(overrides or {})
    return spec_from_dict(table, source=str(path), base_dir=path.parent, allow_large=allow_large)


def spec_from_dict(table: dict, source="<dict>", base_dir=".", allow_large=False) -> SweepSpec:
    """Check a spec table; ``config`` may be a path (relative to ``base_dir``) or a table.
    Its variant count is checked (`jaxlos._sizes`) before any axis is built."""
    check_depth(table, source)
    r = _Reader(source, table)
    check_sweep_count(table, source, allow_large)
    name = r.raw("name", Path(source).stem if source != "<dict>" else "sweep")
    description = r.raw("description", "")
    cfg = r.raw("config")
    if isinstance(cfg, dict):
        config_source, config = "<dict>", copy.deepcopy(cfg)
    elif isinstance(cfg, (str, Path)):
        cpath = Path(base_dir) / cfg
        if not cpath.is_file() and Path(cfg).name == str(cfg):
            cpath = find_config(cpath)  # a shipped config by its file name, as `simulate`
        if not cpath.is_file():
            raise r.error("config", "a scenario TOML file (path relative to the spec, or a "
                          "shipped config's name)", str(cfg))  # fmt: skip
        config_source, config = str(cpath), read_toml(cpath)
    else:
        raise r.error("config", "a scenario TOML path (relative to the spec) or a table", cfg)

    overrides = r.raw("overrides", {})
    if not isinstance(overrides, dict):
        raise r.error("overrides", "a table of dotted config keys", overrides)
    config = merge(config, overrides, source)

    controllers = r.raw("controllers", None)
    if controllers is not None:
        if isinstance(controllers, str):
            controllers = [controllers]
        if not isinstance(controllers, list) or not controllers:
            raise r.error("controllers", "a non-empty list of controller names", controllers)
        for c in controllers:
            if not isinstance(c, str) or c not in CONTROLLERS:
                raise r.error("controllers", "names among " + ", ".join(CONTROLLERS), c)
        if len(set(controllers)) != len(controllers):
            raise r.error("controllers", "each controller once", controllers)
        controllers = tuple(controllers)

    co = r.raw("controller_overrides", {})
    if not isinstance(co, dict):
        raise r.error("controller_overrides", "a table of tables, one per controller", co)
    for c, v in co.items():
        if c not in CONTROLLERS:
            raise r.error(f"controller_overrides.{c}", "a controller: " + ", ".join(CONTROLLERS))
        if not isinstance(v, dict):
            raise r.error(f"controller_overrides.{c}", "a table of dotted config keys", v)

    grid = _grid_axes(r, source)
    samples, mc_seed, vary, draws = _monte_carlo(r, source)
    keys = [a.key for a in grid] + [d.key for d in draws]
    for k in keys:
        if keys.count(k) > 1:
            raise r.error("grid", "each config key swept once (grid or draw)", k)
    if vary and "sim.seed" in keys:
        raise r.error("monte_carlo.vary_noise_seed", "false when 'sim.seed' is itself swept", True)
    for k in keys:
        if k in ("pitch.controller", "yaw.controller"):
            raise r.error("grid", "the 'controllers' list for the controller, not an axis", k)

    dtype = r.raw("dtype", None)
    if dtype is not None and dtype not in DTYPES:
        raise r.error("dtype", "one of " + ", ".join(map(repr, DTYPES)), dtype)
    budget = float(r.number("memory_budget_gb", DEFAULT_BUDGET_GB, positive=True))
    chunk = r.raw("chunk_size")
    if chunk is not None:
        chunk = int(r.number("chunk_size", positive=True, integer=True))
    plot = _plot(r, grid)
    r.done()
    return SweepSpec(
        source=source,
        name=str(name),
        config_source=config_source,
        config=config,
        controllers=controllers,
        controller_overrides=co,
        grid=tuple(grid),
        draws=tuple(draws),
        samples=samples,
        mc_seed=mc_seed,
        vary_noise_seed=vary,
        dtype=dtype,
        memory_budget_gb=budget,
        chunk_size=chunk,
        plot=plot,
        description=str(description),
    )


def _labels(t: _Reader):
    """An axis' optional ``label`` and ``unit`` strings."""
    label, unit = t.raw("label"), t.raw("unit")
    for name, v in (("label", label), ("unit", unit)):
        if v is not None and not isinstance(v, str):
            raise t.error(name, "a string", v)
    return label, unit


def _grid_axes(r: _Reader, source) -> list:
    items = r.raw("grid", [])
    if not isinstance(items, list):
        raise r.error("grid", "a list of tables ([[grid]])", items)
    axes = []
    for i, item in enumerate(items):
        t = _Reader(source, item, f"grid.{i}.")
        key = t.raw("key")
        split_key(key, source, t.key("key"))
        where = f"grid.{i} ({key})"
        if t.has("values"):
            for k in ("start", "stop", "num"):
                if t.has(k):
                    raise t.error(k, "either 'values' or 'start'/'stop'/'num', not both")
            values = t.raw("values")
            if not isinstance(values, list) or not values:
                raise ConfigError(
                    source, f"{where}.values", "a non-empty list of numbers (empty axis)", values
                )
            if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
                raise ConfigError(source, f"{where}.values", "a list of numbers", values)
            if not np.all(np.isfinite(values)):
                raise ConfigError(source, f"{where}.values", "finite numbers", values)
            spacing = t.string("spacing", "linear", SPACINGS)
        else:
            for k in ("start", "stop", "num"):
                if not t.has(k):
                    raise ConfigError(
                        source, f"{where}.{k}", "a value ('values' or start/stop/num)"
                    )
            start, stop = float(t.number("start")), float(t.number("stop"))
            num = t.number("num", integer=True)
            if num < 1:
                raise ConfigError(source, f"{where}.num", "at least 1 point (empty axis)", int(num))
            spacing = t.string("spacing", "linear", SPACINGS)
            if spacing == "log":
                if start <= 0 or stop <= 0:
                    bad = "start" if start <= 0 else "stop"
                    raise ConfigError(
                        source, f"{where}.{bad}", "a bound > 0 on a log axis", min(start, stop)
                    )
                values = np.geomspace(start, stop, int(num))
            else:
                values = np.linspace(start, stop, int(num))
        values = np.atleast_1d(np.asarray(values, dtype=float))
        if values.ndim != 1:
            raise ConfigError(source, f"{where}.values", "a flat list of numbers", values.tolist())
        if spacing == "log" and np.any(values <= 0):
            raise ConfigError(source, f"{where}.values", "values > 0 on a log axis", values.min())
        if len(np.unique(values)) != len(values):
            raise ConfigError(source, f"{where}.values", "distinct values", values.tolist())
        label, unit = _labels(t)
        mark = t.raw("mark")
        if mark is not None:
            mark = float(t.number("mark"))
        mark_label = t.raw("mark_label")
        t.done()
        explicit = t.has("values")
        axes.append(GridAxis(key, values, spacing, label, unit, mark, mark_label, explicit))
    return axes


def _monte_carlo(r: _Reader, source):
    if not r.has("monte_carlo"):
        r.used.add("monte_carlo")
        return 1, 0, False, []
    m = r.sub("monte_carlo")
    samples = int(m.number("samples", integer=True, positive=True))
    seed = int(m.number("seed", 0, nonnegative=True, integer=True))
    vary = m.boolean("vary_noise_seed", True)
    items = m.raw("draw", [])
    if not isinstance(items, list):
        raise m.error("draw", "a list of tables ([[monte_carlo.draw]])", items)
    draws = []
    for i, item in enumerate(items):
        where = f"monte_carlo.draw.{i}"
        if not isinstance(item, dict):
            raise ConfigError(source, where, "a table { key, dist, low, high }", item)
        key = item.get("key")
        split_key(key, source, f"{where}.key")
        draws.append(parse_draw(key, item, source, where, skip=("key",)))
    m.done()
    return samples, seed, vary, draws


def _plot(r: _Reader, grid) -> PlotSpec:
    p = r.sub("plot")
    metrics = p.raw("metric", "rms_error_deg_s")
    metrics = [metrics] if isinstance(metrics, str) else metrics
    if not isinstance(metrics, list) or not metrics:
        raise p.error("metric", "a metric name or a list of them", metrics)
    for m in metrics:
        if not isinstance(m, str) or m.rpartition(".")[2] not in METRICS:
            raise p.error("metric", "metric names among " + ", ".join(METRICS), m)
    keys = [a.key for a in grid]
    xy = []
    for k in ("x", "y"):
        v = p.raw(k)
        if v is not None and v not in keys:
            raise p.error(k, "a grid key: " + (", ".join(keys) or "(no grid axes)"), v)
        xy.append(v)
    reduce = p.string("reduce", "mean", REDUCTIONS)
    log_color = p.boolean("log_color", True)
    p.done()
    return PlotSpec(tuple(metrics), xy[0], xy[1], reduce, log_color)
