"""Tuning job files (TOML) -> a validated, frozen `Job`.

Everything a job can get wrong is a `jaxlos.ConfigError` naming the job file and the key,
raised here, before any scenario is built or anything compiles. See
``configs/tune_default.toml`` for every key with a comment.
"""

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path

import jax

import jaxlos
from jaxlos import METRICS, SITES, ConfigError, read_toml
from jaxlos.controllers import CONTROLLERS, stw
from jaxlos.internal import STRUCTURAL_KEYS, check_depth, parse_draw, split_key
from jaxlos.internal import ConfigReader as _Reader

# The shipped configs: the default job, and where scenario paths are looked up last.
CONFIGS = jaxlos.shipped_configs()
DEFAULT_JOB = CONFIGS / "tune_default.toml"

AGGREGATES = ("mean", "cvar", "smooth_max")
OPTIMIZERS = ("adam", "adamw", "sgd")
LR_SCHEDULES = ("constant", "cosine", "exponential")
FOLLOW = ("point", "mean", "initial")  # [smoothing] follow: how the RMS widths move
# [smoothing] scale's defaults: a site's RMS width times this. FTDO level 0's signed power
# (exponent 2/3) smoothed at its own RMS biases the objective past what the gradient can
# follow (measured on both shipped jobs: a tenth of it keeps the gradient informative).
SITE_SCALE = {site: 0.1 if site == "ftdo_0" else 1.0 for site in SITES}
MAX_FACTOR = 10.0  # largest homotopy factor: widths of ten times a site's steady RMS
# Metrics an objective may weigh: everything but the divergence flag. Settling and
# observer-convergence times are piecewise constant in the gains (zero gradient); they
# still count for CMA-ES and in the report.
OBJECTIVE_METRICS = tuple(m for m in METRICS if m != "diverged")


@dataclass(frozen=True)
class GainSpec:
    """One tuned gain: ``group`` is ``"gains"`` (rate controller) or ``"current_gains"``
    (STW current loop) of ``axis`` (``None``: the job's ``tune.axis``)."""

    group: str
    name: str
    init: float
    lower: float
    upper: float
    log: bool = True
    axis: str | None = None  # given in the key ("yaw.k1"), else the job's axis

    @property
    def key(self) -> str:
        if self.axis is None:
            return self.name if self.group == "gains" else f"current.{self.name}"
        return f"{self.axis}.{self.name}" if self.group == "gains" else (
            f"{self.axis}.current_gains.{self.name}")  # fmt: skip


@dataclass(frozen=True)
class Term:
    metric: str
    weight: float
    scale: float | None  # None: the scenario's mean at the initial gains (exact model)


@dataclass(frozen=True)
class Objective:
    terms: tuple  # of Term
    axes: tuple | None  # None: every simulated axis
    aggregate: str
    cvar_level: float
    temperature: float


@dataclass(frozen=True)
class Smoothing:
    """Per-site smoothing widths of the gradient's model: ``widths`` (site -> width) when
    the job gives them, else (``None``) each site's steady RMS on the exact model at the
    starting gains, per scenario; either times the homotopy factor of the step."""

    factors: tuple  # homotopy knots, spread evenly over the steps (geometric in between)
    widths: dict | None = None
    # The RMS widths after an exact-model evaluation that finds a new best point: that
    # point's site RMS ("point"), its geometric mean with the widths before ("mean"), or
    # the initial gains' throughout ("initial").
    follow: str = "point"
    scale: dict = field(default_factory=lambda: dict(SITE_SCALE))  # site -> RMS multiplier

    def factor(self, step: int, steps: int) -> float:
        """Homotopy factor at optimizer step ``step`` of ``steps``."""
        f = self.factors
        if len(f) == 1:
            return f[0]
        pos = step / max(steps - 1, 1) * (len(f) - 1)
        i = min(int(pos), len(f) - 2)
        frac = min(pos - i, 1.0)
        return f[i] * (f[i + 1] / f[i]) ** frac


@dataclass(frozen=True)
class Optimizer:
    name: str
    learning_rate: float
    schedule: str
    final_lr_fraction: float
    clip_norm: float
    steps: int
    checkpoint_every: int
    eval_every: int
    select: str  # "best_exact" | "last"
    screen: int  # exact-model candidates scored to choose the start (0 or 1: the init)
    starts: int = 1  # Adam chains run side by side from the screen's best candidates


@dataclass(frozen=True)
class Gradient:
    mode: str  # "forward" | "reverse"
    window: int  # rate-loop samples a tangent is carried for (0: the whole horizon)
    memory_budget_mb: float
    robust: bool  # forward mode: clip each variant's share of the gradient, drop NaN ones
    clip_factor: float  # ... at this multiple of the median share
    # "auto": zeroth-order where the check finds the gradient uninformative; "first",
    # "zeroth", or "alpha" (Suh et al.'s mix of the two, `tuning._train.alpha_order`)
    estimator: str = "auto"
    alpha_gamma: float = 0.5  # alpha-order: the mix's bias bound, a fraction of |g1|


@dataclass(frozen=True)
class CMAES:
    population: int
    generations: int
    sigma_init: float
    factor: float  # homotopy factor of the model CMA-ES sees (0: the exact model)
    checkpoint_every: int
    start: str = "initial"  # the first mean: the initial gains, or the screen's best
    gradient_every: int = 0  # generations between gradient injections (0: none)


@dataclass(frozen=True)
class SetSpec:
    """A scenario-variant set (training or held-out)."""

    seed: int
    variants: int  # per scenario
    horizon: float
    steady_start: float
    resample_seeds: bool  # training only: fresh gyro-noise seeds every optimizer step
    widen: float  # held-out only: ranges not given explicitly are the training ones widened


@dataclass(frozen=True)
class Scenario:
    name: str
    config: Path
    weight: float
    overrides: dict
    train: dict  # key -> jaxlos.internal.Draw
    heldout: dict  # key -> jaxlos.internal.Draw
    window: int  # rate-loop samples a tangent is followed here (gradient.window by default)


@dataclass(frozen=True)
class Stress:
    """A stress scenario: evaluated in the report on the exact model, never trained on.
    ``gains_on``: the axes that run the tuned controller with the tuned gains; an axis the
    job tunes no gain of gets those tuned on ``tune.axis`` (same names, same values)."""

    name: str
    config: Path
    overrides: dict
    draws: dict  # key -> jaxlos.internal.Draw
    set: SetSpec
    gains_on: tuple
    weight: float = 1.0  # (the report sums stress scenarios unweighted)
    window: int = 0  # (never differentiated)


@dataclass(frozen=True)
class Frequency:
    """A frequency term (``[[frequency]]``): the response magnitude at ``freq_hz`` to a
    probe sine of ``amp`` on ``input`` (`jaxlos.freqresp`), per variant, weighted into the
    objective like a scenario of one term. ``plan``: the checked `jaxlos.freqresp.Plan`
    (one frequency, one amplitude), whose window and horizon the term runs."""

    name: str
    config: Path
    input: str
    axis: str
    freq_hz: float
    amp: float
    weight: float
    scale: float | None  # None: the term's mean at the initial gains (exact model)
    overrides: dict
    draws: dict  # key -> jaxlos.internal.Draw (training; held-out: widened)
    variants: int
    window: int  # rate-loop samples a tangent is followed (0, the default: the whole run)
    plan: object  # jaxlos.freqresp.Plan


@dataclass(frozen=True)
class Job:
    name: str
    description: str
    source: Path
    axis: str
    controller: str
    dtype: str
    method: str
    gains: tuple  # of GainSpec
    objective: Objective
    smoothing: Smoothing
    optimizer: Optimizer
    gradient: Gradient
    cmaes: CMAES
    train: SetSpec
    heldout: SetSpec
    heldout_dtype: str
    compare: tuple  # controllers evaluated at Table I gains in the report
    scenarios: tuple  # of Scenario
    hash: str
    stress: tuple = ()  # of Stress
    frequency: tuple = ()  # of Frequency

    @property
    def gain_names(self) -> tuple:
        return tuple(g.key for g in self.gains)

    @property
    def tuned_axes(self) -> tuple:
        """The axes whose gains are tuned (``tune.axis`` first): each runs the controller."""
        return tuple(dict.fromkeys((self.axis, *(g.axis or self.axis for g in self.gains))))


def load_job(path=None) -> Job:
    """Read and validate a tuning job (``None``: the default job)."""
    path = Path(path) if path is not None else DEFAULT_JOB
    if path == DEFAULT_JOB and not path.exists():
        raise ConfigError(
            path, "<file>", "the default job (pass a job file: this install has no configs/)"
        )
    table = read_toml(path)
    return parse_job(table, path)


def parse_job(table: dict, source) -> Job:
    """Validate a parsed job table; ``source`` is the file (for errors and relative paths)."""
    source = Path(source)
    check_depth(table, source)  # a table from Python may be nested past what a file can
    root = _Reader(source, table)
    name = root.raw("name", source.stem)
    description = root.raw("description", "")
    for key, value in (("name", name), ("description", description)):
        if not isinstance(value, str):
            raise root.error(key, "a string", value)

    t = root.sub("tune")
    controller = t.string("controller", "sosmc_ftdo", tuple(CONTROLLERS))
    axis = t.string("axis", "pitch", ("pitch", "yaw"))
    dtype = t.string("dtype", "float32", ("float32", "float64"))
    method = t.string("method", "grad", ("grad", "cmaes"))
    compare_default = [c for c in CONTROLLERS if c != controller]
    compare = t.raw("compare", compare_default)
    if not isinstance(compare, list) or any(
        not isinstance(c, str) or c not in CONTROLLERS for c in compare
    ):
        raise t.error("compare", "a list of controllers: " + ", ".join(CONTROLLERS), compare)
    t.done()
    _check_dtype(t, "dtype", dtype)

    gains = _gains(root, controller, axis)
    objective = _objective(root, controller)
    smoothing = _smoothing(root)
    optimizer = _optimizer(root)
    gradient = _gradient(root)
    cmaes = _cmaes(root)
    train = _set(root, "train", seed=0, variants=32, horizon=0.5)
    heldout = _set(root, "heldout", seed=1, variants=64, horizon=1.0)
    h = root.sub("heldout")
    heldout_dtype = h.string("dtype", "auto", ("auto", "float32", "float64"))
    if heldout_dtype == "auto":
        heldout_dtype = "float64" if jax.config.jax_enable_x64 else "float32"
    _check_dtype(h, "dtype", heldout_dtype)
    scenarios = _scenarios(root, source, heldout.widen, gradient.window)
    tuned_axes = tuple(dict.fromkeys((axis, *(g.axis or axis for g in gains))))
    stress = _stresses(root, source, heldout, tuned_axes)
    frequency = _frequencies(root, source, axis, scenarios)
    root.done()

    digest = _job_hash(table, (*scenarios, *stress, *frequency))
    return Job(
        name=name, description=str(description), source=source, axis=axis,
        controller=controller, dtype=dtype, method=method, gains=gains, objective=objective,
        smoothing=smoothing, optimizer=optimizer, gradient=gradient, cmaes=cmaes, train=train,
        heldout=heldout, heldout_dtype=heldout_dtype, compare=tuple(compare),
        scenarios=scenarios, hash=digest, stress=stress, frequency=frequency,
    )  # fmt: skip


def _check_dtype(r: _Reader, key, dtype):
    if dtype == "float64" and not jax.config.jax_enable_x64:
        raise r.error(key, "float32 here (float64 needs JAX_ENABLE_X64=1)", dtype)


AXES = ("pitch", "yaw")


def _gains(root: _Reader, controller, axis) -> tuple:
    """``[gains]`` and ``[current_gains]``: gains of the tuned axis by bare name (``k1``,
    ``[current_gains] k1``), or of either axis by a key naming it (``"yaw.k1"``,
    ``"pitch.current_gains.k1"``, or the nested tables ``[gains.yaw]``,
    ``[gains.yaw.current_gains]``). Every axis named runs ``controller``."""
    defaults = CONTROLLERS[controller].defaults
    labels = {"gains": f"a gain of {controller}", "current_gains": "an STW current-loop gain"}
    known = {"gains": defaults, "current_gains": stw.DEFAULTS}
    expected_key = (f"a gain of {controller} (" + ", ".join(defaults) + "), or one of an axis: "
                    '"pitch.k1", "yaw.current_gains.k1"')  # fmt: skip
    out, seen = [], {}

    def add(r: _Reader, key, group, name, gain_axis):
        if name not in known[group]:
            raise r.error(key, f"{labels[group]}: " + ", ".join(known[group]), key)
        where = (gain_axis or axis, group, name)
        if where in seen:
            raise r.error(key, f"each gain once (this one is also {seen[where]})", key)
        seen[where] = r.key(key)
        zero_ok = group == "gains" and name in CONTROLLERS[controller].may_be_zero
        out.append(_gain(r.sub(key), group, name, known[group][name], gain_axis, zero_ok))

    g = root.sub("gains")
    for key, value in g.table.items():
        parts = key.split(".")
        if key in defaults:
            add(g, key, "gains", key, None)
        elif key in AXES and isinstance(value, dict):  # [gains.yaw]
            a = g.sub(key)
            for name, sub in a.table.items():
                if name == "current_gains" and isinstance(sub, dict):
                    c = a.sub(name)
                    for cname in c.table:
                        add(c, cname, "current_gains", cname, key)
                    c.done()
                else:
                    add(a, name, "gains", name, key)
            a.done()
        elif parts[0] in AXES and len(parts) == 2:
            add(g, key, "gains", parts[1], parts[0])
        elif parts[0] in AXES and len(parts) == 3 and parts[1] == "current_gains":
            add(g, key, "current_gains", parts[2], parts[0])
        else:
            raise g.error(key, expected_key, key)
    g.done()
    c = root.sub("current_gains")
    for name in c.table:
        add(c, name, "current_gains", name, None)
    c.done()
    if not out:
        raise root.error("gains", "at least one tuned gain, e.g. k1 = { lower = 5, upper = 500 }")
    return tuple(out)


def _gain(r: _Reader, group, name, default, axis=None, zero_ok=False) -> GainSpec:
    """One gain's bounds. ``zero_ok``: the config loader accepts the gain at 0 (its
    controller's ``may_be_zero``)."""
    log = r.boolean("log", True)
    lower = float(r.number("lower"))
    upper = float(r.number("upper"))
    init = float(r.number("init", default))
    if not lower < upper:
        raise r.error("lower", f"lower < upper (upper = {upper:g})", lower)
    if log and lower <= 0:
        raise r.error("lower", "a bound > 0 for a gain tuned in log space (or log = false)", lower)
    # log = false: the box projection keeps the gain in [lower, upper], so lower must be
    # a value the config loader accepts for it, else the tuner hands the simulator a gain
    # the loader refuses.
    if lower < 0 or (lower == 0 and not zero_ok):
        raise r.error(
            "lower", "a bound the config loader accepts for this gain ("
            + (">= 0" if zero_ok else "> 0") + ")", lower,
        )  # fmt: skip
    if not lower <= init <= upper:
        raise r.error("init", f"an initial value within the bounds [{lower:g}, {upper:g}]", init)
    r.done()
    return GainSpec(group, name, init, lower, upper, log, axis)


def _objective(root: _Reader, controller) -> Objective:
    o = root.sub("objective")
    terms_table = o.sub("terms")
    if not terms_table.table:
        raise o.error("terms", "at least one metric with a weight, e.g. { rms_error_deg_s = 1 }")
    scales = o.sub("scales")
    terms = []
    for metric in terms_table.table:
        if metric not in OBJECTIVE_METRICS:
            raise terms_table.error(metric, "a metric: " + ", ".join(OBJECTIVE_METRICS), metric)
        if metric in ("dhat_rms_error", "observer_convergence_s"):
            if not CONTROLLERS[controller].has_observer:
                raise terms_table.error(metric, f"a metric that {controller} reports", metric)
        weight = float(terms_table.number(metric, nonnegative=True))
        scale = None
        if scales.has(metric):
            scale = float(scales.number(metric, positive=True))
        terms.append(Term(metric, weight, scale))
    terms_table.done()
    scales.done()
    axes = o.raw("axes", "all")
    if axes == "all":
        axes = None
    elif not (isinstance(axes, list) and axes and set(axes) <= {"pitch", "yaw"}):
        raise o.error("axes", '"all" or a list of axes ("pitch", "yaw")', axes)
    else:
        axes = tuple(axes)
    aggregate = o.string("aggregate", "cvar", AGGREGATES)
    level = float(o.number("cvar_level", 0.25))
    if not 0.0 < level <= 1.0:
        raise o.error("cvar_level", "a level in (0, 1] (the worst fraction averaged)", level)
    temperature = float(o.number("temperature", 0.1, positive=True))
    o.done()
    return Objective(tuple(terms), axes, aggregate, level, temperature)


def _smoothing(root: _Reader) -> Smoothing:
    s = root.sub("smoothing")
    for old in ("eps_start", "eps_end", "schedule"):
        if s.has(old):
            raise s.error(
                old, "no single eps any more: a homotopy 'factor' (a number or a list, each "
                f"in (0, {MAX_FACTOR:g}]) times per-site widths ('widths' = \"rms\" or a table "
                "of " + ", ".join(SITES) + ")", s.table[old],
            )  # fmt: skip
    value = s.raw("factor", 1.0)
    items = value if isinstance(value, list) else [value]
    expected = f"a homotopy factor in (0, {MAX_FACTOR:g}] or a non-empty list of them"
    if not items:
        raise s.error("factor", expected, value)
    for v in items:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 < v <= MAX_FACTOR:
            raise s.error("factor", expected, value)
    widths = s.raw("widths", "rms")
    if widths == "rms":
        widths = None
    elif isinstance(widths, dict):
        w = s.sub("widths")
        for key in w.table:
            if key not in SITES:
                raise w.error(key, "a smoothing site: " + ", ".join(SITES), key)
        widths = {k: float(w.number(k, 0.0, nonnegative=True)) for k in SITES}
        w.done()
    else:
        raise s.error("widths", '"rms" or a table of per-site widths (' + ", ".join(SITES) + ")",
                      widths)  # fmt: skip
    follow = s.string("follow", "point", FOLLOW)
    scale = dict(SITE_SCALE)
    if s.has("scale"):
        if not isinstance(s.table["scale"], dict):
            raise s.error("scale", "a table of per-site multipliers of the RMS widths ("
                          + ", ".join(SITES) + ")", s.table["scale"])  # fmt: skip
        c = s.sub("scale")
        for key in c.table:
            if key not in SITES:
                raise c.error(key, "a smoothing site: " + ", ".join(SITES), key)
            scale[key] = float(c.number(key, 1.0, positive=True))
        c.done()
    s.done()
    return Smoothing(tuple(float(v) for v in items), widths, follow, scale)


def _optimizer(root: _Reader) -> Optimizer:
    o = root.sub("optimizer")
    steps = int(o.number("steps", 40, positive=True, integer=True))
    opt = Optimizer(
        name=o.string("name", "adam", OPTIMIZERS),
        learning_rate=float(o.number("learning_rate", 0.1, positive=True)),
        schedule=o.string("schedule", "cosine", LR_SCHEDULES),
        final_lr_fraction=float(o.number("final_lr_fraction", 0.1, positive=True)),
        clip_norm=float(o.number("clip_norm", 1.0, positive=True)),
        steps=steps,
        checkpoint_every=int(o.number("checkpoint_every", 5, positive=True, integer=True)),
        eval_every=int(o.number("eval_every", 5, positive=True, integer=True)),
        select=o.string("select", "best_exact", ("best_exact", "last")),
        screen=int(o.number("screen", 0, nonnegative=True, integer=True)),
        starts=int(o.number("starts", 1, positive=True, integer=True)),
    )
    if opt.starts > max(opt.screen, 1):
        raise o.error("starts", f"at most the screened candidates ({opt.screen})", opt.starts)
    o.done()
    return opt


def _gradient(root: _Reader) -> Gradient:
    g = root.sub("gradient")
    out = Gradient(
        mode=g.string("mode", "forward", ("forward", "reverse")),
        window=int(g.number("window", 20, nonnegative=True, integer=True)),
        memory_budget_mb=float(g.number("memory_budget_mb", 2048, positive=True)),
        robust=g.boolean("robust", True),
        clip_factor=float(g.number("clip_factor", 3.0, positive=True)),
        estimator=g.string("estimator", "auto", ("auto", "first", "zeroth", "alpha")),
        alpha_gamma=float(g.number("alpha_gamma", 0.5, positive=True)),
    )
    if out.estimator == "alpha" and out.mode != "forward":
        raise g.error("estimator", "'alpha' with mode = \"forward\" (its variance is per "
                      "variant)", out.estimator)  # fmt: skip
    g.done()
    return out


def _cmaes(root: _Reader) -> CMAES:
    c = root.sub("cmaes")
    out = CMAES(
        population=int(c.number("population", 12, positive=True, integer=True)),
        generations=int(c.number("generations", 60, positive=True, integer=True)),
        sigma_init=float(c.number("sigma_init", 0.5, positive=True)),
        factor=float(c.number("factor", 0.0, nonnegative=True)),
        checkpoint_every=int(c.number("checkpoint_every", 5, positive=True, integer=True)),
        start=c.string("start", "initial", ("initial", "screen")),
        gradient_every=int(c.number("gradient_every", 0, nonnegative=True, integer=True)),
    )
    if out.factor > MAX_FACTOR:
        raise c.error("factor", f"a homotopy factor in [0, {MAX_FACTOR:g}]", out.factor)
    if out.population < 4:
        raise c.error("population", "a population of at least 4", out.population)
    c.done()
    return out


def _set(root: _Reader, name, seed, variants, horizon) -> SetSpec:
    s = root.sub(name)
    h = float(s.number("horizon", horizon, positive=True))
    steady = float(s.number("steady_start", 0.4 * h, nonnegative=True))
    if steady >= h:
        raise s.error("steady_start", f"a time before the horizon ({h:g} s)", steady)
    out = SetSpec(
        seed=int(s.number("seed", seed, nonnegative=True, integer=True)),
        variants=int(s.number("variants", variants, positive=True, integer=True)),
        horizon=h,
        steady_start=steady,
        resample_seeds=s.boolean("resample_seeds", False) if name == "train" else False,
        widen=float(s.number("widen", 1.5, positive=True)) if name == "heldout" else 1.0,
    )
    if name == "heldout":
        s.used.add("dtype")  # read by the caller
    s.done()
    return out


def _draws(r: _Reader) -> dict:
    """``key -> jaxlos.internal.Draw``: ``"plant.inertia_scale" = [0.85, 1.15]`` (uniform) or a
    table ``{ dist = "log_uniform", low, high }`` (the schema of sweep specs' draws)."""
    out = {}
    for key, spec in r.table.items():
        r.used.add(key)
        split_key(key, r.source, r.key(key))
        if key in STRUCTURAL_KEYS:
            raise r.error(key, "a numeric key (structure keys cannot vary within a batch)", spec)
        out[key] = parse_draw(key, spec, r.source, r.key(key))
    return out


def _scenario_head(r: _Reader, source: Path, names: set, what: str):
    """``(config path, name, overrides)`` of a ``[[scenario]]`` or ``[[stress]]`` table;
    ``names``: the names taken so far (this one is added)."""
    config = r.raw("config")
    if not isinstance(config, str):
        raise r.error("config", "a scenario TOML path (relative to the job or configs/)")
    path = resolve_config(source, config)
    if path is None:
        raise r.error("config", "an existing scenario TOML file", config)
    name = r.raw("name", Path(config).stem)
    if not isinstance(name, str) or name in names:
        raise r.error("name", f"a name not used by another {what}", name)
    names.add(name)
    overrides = r.raw("overrides", {})
    if not isinstance(overrides, dict):
        raise r.error("overrides", "a table of dotted keys", overrides)
    return path, name, overrides


def _scenarios(root: _Reader, source: Path, widen: float, window: int) -> tuple:
    items = root.raw("scenario", [])
    if not isinstance(items, list) or not items:
        raise root.error("scenario", "one or more [[scenario]] tables")
    out, names = [], set()
    for i, item in enumerate(items):
        r = _Reader(source, item, f"scenario.{i}.")
        path, name, overrides = _scenario_head(r, source, names, "scenario")
        weight = float(r.number("weight", 1.0, positive=True))
        if r.has("eps_scale"):
            raise r.error("eps_scale", "no eps_scale any more: widths are per site and per "
                          "scenario ([smoothing] widths)", r.table["eps_scale"])  # fmt: skip
        win = int(r.number("window", window, nonnegative=True, integer=True))
        train = _draws(r.sub("train"))
        held = _draws(r.sub("heldout"))
        r.done()
        heldout = {k: d.widened(widen) for k, d in train.items()} | held
        out.append(Scenario(name, path, weight, overrides, train, heldout, win))
    return tuple(out)


def _stresses(root: _Reader, source: Path, heldout: SetSpec, tuned_axes: tuple) -> tuple:
    """``[[stress]]``: ``config``, ``name``, ``overrides`` and draws (``[stress.draws]``) as
    a scenario has them; its own ``variants`` (16), ``seed``, ``horizon`` and
    ``steady_start`` (the held-out set's), and ``gains_on`` (default: the tuned axes)."""
    items = root.raw("stress", [])
    if not isinstance(items, list):
        raise root.error("stress", "a list of [[stress]] tables", items)
    out, names = [], set()
    for i, item in enumerate(items):
        r = _Reader(source, item, f"stress.{i}.")
        path, name, overrides = _scenario_head(r, source, names, "stress scenario")
        for old in ("train", "heldout"):
            if r.has(old):
                raise r.error(
                    old, "no training or held-out draws in a stress scenario (it is never "
                    "trained on): one [stress.draws] table", r.table[old],
                )  # fmt: skip
        horizon = float(r.number("horizon", heldout.horizon, positive=True))
        default_steady = heldout.steady_start if heldout.steady_start < horizon else 0.4 * horizon
        steady = float(r.number("steady_start", default_steady, nonnegative=True))
        if steady >= horizon:
            raise r.error("steady_start", f"a time before the horizon ({horizon:g} s)", steady)
        spec = SetSpec(
            seed=int(r.number("seed", heldout.seed, nonnegative=True, integer=True)),
            variants=int(r.number("variants", 16, positive=True, integer=True)),
            horizon=horizon, steady_start=steady, resample_seeds=False, widen=1.0,
        )  # fmt: skip
        gains_on = r.raw("gains_on", list(tuned_axes))
        if not (
            isinstance(gains_on, list)
            and gains_on
            and set(gains_on) <= set(AXES)
            and len(set(gains_on)) == len(gains_on)
            and set(tuned_axes) <= set(gains_on)
        ):
            raise r.error("gains_on", "a list of axes (\"pitch\", \"yaw\") holding every tuned "
                          f"axis {list(tuned_axes)}", gains_on)  # fmt: skip
        draws = _draws(r.sub("draws"))
        r.done()
        out.append(Stress(name, path, overrides, draws, spec, tuple(gains_on)))
    return tuple(out)


# freqresp's option -> the [[frequency]] key it comes from (errors name the job's key)
_PLAN_KEYS = {
    "--freqs": "freq_hz", "--amps": "amp", "--input": "input", "--axis": "axis",
    "--base-axis": "base_axis", "--settle-s": "settle_s", "--measure-s": "measure_s",
}  # fmt: skip


def _frequencies(root: _Reader, source: Path, tune_axis, scenarios) -> tuple:
    """``[[frequency]]``: ``input`` (base | load | reference), ``freq_hz``, ``amp``
    (required); ``weight`` (1), ``scale``, ``name``, ``axis`` (``tune.axis``),
    ``base_axis``, ``still`` (true), ``settle_s`` / ``measure_s`` (freqresp's), ``window`` (0),
    ``variants`` and ``[frequency.draws]``. Without ``config``, the first scenario's config
    and overrides (``overrides`` go on top). The probe is checked by
    `jaxlos.freqresp.plan`, its errors renamed to this table's keys."""
    from jaxlos import freqresp

    items = root.raw("frequency", [])
    if not isinstance(items, list):
        raise root.error("frequency", "a list of [[frequency]] tables", items)
    out, names = [], {s.name for s in scenarios}
    for i, item in enumerate(items):
        r = _Reader(source, item, f"frequency.{i}.")
        kind = r.string("input", None, freqresp.INPUTS) if r.has("input") else None
        if kind is None:
            raise r.error("input", "one of " + ", ".join(freqresp.INPUTS) + " (required)")
        f = float(r.number("freq_hz", positive=True))
        amp = float(r.number("amp", positive=True))
        config = r.raw("config")
        if config is None:
            path, base_overrides = scenarios[0].config, dict(scenarios[0].overrides)
        else:
            path = resolve_config(source, config) if isinstance(config, str) else None
            if path is None:
                raise r.error("config", "an existing scenario TOML file", config)
            base_overrides = {}
        overrides = r.raw("overrides", {})
        if not isinstance(overrides, dict):
            raise r.error("overrides", "a table of dotted keys", overrides)
        name = r.raw("name", f"{kind}_{f:g}hz")
        if not isinstance(name, str) or name in names:
            raise r.error("name", "a name not used by a scenario or another frequency term",
                          name)  # fmt: skip
        names.add(name)
        axis = r.string("axis", tune_axis, AXES)
        base_axis = r.raw("base_axis")
        still = r.boolean("still", True)
        settle = float(r.number("settle_s", 0.3, positive=True))
        measure = float(r.number("measure_s", 0.2, positive=True))
        weight = float(r.number("weight", 1.0, nonnegative=True))
        scale = float(r.number("scale", positive=True)) if r.has("scale") else None
        # Tangents over the whole probe run by default: a truncated window misses the
        # slow observer gains' share of the response (benchmarks/README.md, Tuning).
        win = int(r.number("window", 0, nonnegative=True, integer=True))
        draws = _draws(r.sub("draws"))
        variants = int(r.number("variants", 8 if draws else 1, positive=True, integer=True))
        r.done()
        try:
            plan = freqresp.plan(
                path, input=kind, axis=axis, base_axis=base_axis, freqs=[f], amps=[amp],
                settle_s=settle, measure_s=measure, still=still,
                overrides={**base_overrides, **overrides}, allow_large=True,
            )  # fmt: skip
        except ConfigError as e:
            if e.key in _PLAN_KEYS:
                key = _PLAN_KEYS[e.key]
                expected = e.expected.replace("--input base", 'input = "base"')
                raise r.error(key, expected, r.table.get(key)) from None
            # a key of the config or of the overrides: named as the config has it
            got = str(e)[len(f"{e.source}: key '{e.key}': expected {e.expected}") :]
            where = f"{source} (frequency term '{name}': {path.name})"
            raise ConfigError(where, e.key, e.expected + got) from None
        overrides = {**base_overrides, **overrides}
        out.append(Frequency(name, path, kind, axis, f, amp, weight, scale, overrides, draws,
                             variants, win, plan))  # fmt: skip
    return tuple(out)


def resolve_config(job_source: Path, config: str) -> Path | None:
    """A scenario path: as given, beside the job file, or in the repository's configs/."""
    for candidate in (Path(config), job_source.parent / config, CONFIGS / config):
        if candidate.is_file():
            return candidate.resolve()
    return None


def _job_hash(table: dict, scenarios) -> str:
    """Hash of the job and of every scenario file it reads: a checkpoint of another job
    (or of this one after an edit) is refused by ``--resume``."""
    h = hashlib.sha256(json.dumps(table, sort_keys=True, default=str).encode())
    for s in scenarios:
        h.update(s.config.read_bytes())
    return h.hexdigest()[:16]
