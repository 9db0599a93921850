"""Normalized sensitivities ``d ln(metric) / d ln(p)`` of a scenario's metrics to its
numeric parameters, by forward mode on the smoothed model, checked against central
differences of the exact model.

Parameters are named by dotted config keys (``motor.Rs``, ``pitch.gains.k1``,
``base.q_deg_s.sines.0.amp``; an inertia entry ``plant.dJ_A.0.1`` is the symmetric pair
``[0][1]`` and ``[1][0]``). A normalized sensitivity does not depend on the unit of the
key, so the loader's unit conversions cancel.

One run of the exact model gives, in one batch, the metrics at the point, each sign
site's steady RMS there (the smoothing widths of the forward pass) and the metrics at
``p e^(+-h)`` for every parameter (the central differences). The Params direction of each
parameter, ``d leaves / d ln p``, is ``(leaves(p e^h) - leaves(p e^-h)) / (2 sinh h)``
from the same loads: exact for the loader's linear unit conversions, and it follows a key
into every leaf it sets (``motor.*`` sets both axes' motors). A second compiled pass
runs ``jax.jvp`` along each direction, one tangent per lane, all lanes one vmapped batch.
"""

import copy
import functools
import math
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from . import _config, _hardware
from ._config import ConfigError, params_from_dict, read_toml, set_key, split_key
from ._devices import map_variants
from ._loop import simulate, simulate_batch
from ._metrics import METRICS, OBSERVER_METRICS
from ._params import SITES
from ._sizes import MAX_VARIANT_STEPS, check_size, steps_of
from ._variants import STRUCTURAL_KEYS, check_key, with_keys
from .controllers import CONTROLLERS, stw

DEFAULT_METRICS = ("rms_error_deg_s", "los_jitter_urad", "chattering")
AGGREGATES = ("mean", "cvar")
# Chosen by measurement on Case 1 (benchmarks/README.md): the exact loop's metrics move
# by a few per cent with any change of a parameter (its switching pattern changes), so
# central differences at steps of 0.01-0.03 in ln p are that noise over the step; from
# 0.1 they settle (0.1 and 0.3 agree), while the forward pass is checked at 0.01.
DEFAULT_STEP = 0.1
# Below this in magnitude both ways, a sensitivity is negligible: a sign or factor
# disagreement there is not flagged.
DEFAULT_FLOOR = 0.01
_MATRICES = {
    "J_A_nominal": _config.J_A_NOMINAL, "dJ_A": _config.ZERO3,
    "J_K_nominal": _config.J_K_NOMINAL, "dJ_K": _config.ZERO3,
}  # fmt: skip
_SIGNAL_FIELDS = {
    "steps": (("amp", None), ("t0", 0.0), ("rise", 0.01)),
    "sines": (("amp", None), ("freq_hz", None), ("phase_deg", 0.0)),
    "chirps": (("amp", None), ("f0_hz", None), ("f1_hz", None), ("t0", 0.0), ("duration", None)),
}  # fmt: skip


@dataclass(frozen=True)
class Parameter:
    key: str  # dotted config key
    value: float  # at the point (the first variant's, for a variant set)
    group: str  # plant, motor, gains, disturbance, reference, noise


# -- the parameters of a scenario --------------------------------------------------------


def _get(table, key, default=None):
    node = table
    for part in split_key(key):
        try:
            node = node[part]
        except (KeyError, IndexError, TypeError):
            return default
    return node


def _matrix_entry(key):
    """``(name, i, j)`` for an inertia entry key ``plant.<name>.i.j``, else None."""
    parts = key.split(".")
    ijs = ("0", "1", "2")
    if len(parts) == 4 and parts[0] == "plant" and parts[1] in _MATRICES:
        if parts[2] in ijs and parts[3] in ijs:
            return parts[1], int(parts[2]), int(parts[3])
    return None


def _with_value(table, key, value, source):
    """A copy of ``table`` with ``key`` set to ``value`` (both entries of an inertia pair)."""
    entry = _matrix_entry(key)
    if entry is None:
        return with_keys(table, {key: value}, source)
    name, i, j = entry
    out = copy.deepcopy(table)
    plant = out.setdefault("plant", {})
    m = plant[name] = [list(map(float, row)) for row in plant.get(name, _MATRICES[name])]
    m[i][j] = m[j][i] = value
    return out


def _signal_parameters(table, key, default_const=0.0):
    t = _get(table, key)
    if not isinstance(t, dict):
        return [(f"{key}.const", float(default_const))]
    out = [(f"{key}.const", float(t.get("const", 0.0)))]
    for kind, fields in _SIGNAL_FIELDS.items():
        for n, item in enumerate(t.get(kind, [])):
            out += [(f"{key}.{kind}.{n}.{f}", float(item.get(f, d) or 0.0)) for f, d in fields]
    return out


def scenario_parameters(table: dict, source="<config>") -> list:
    """Every numeric parameter of a scenario, as `Parameter` s (zero-valued ones too):
    noise, plant (inertia scale, the entries of each inertia matrix on and above the
    diagonal), motor, and per simulated axis its gains, current-loop gains, friction,
    reference and load; the base motion; in pitch mode the prescribed yaw rate. Not: the
    compiled structure, the seed, metric windows, smoothing widths, and the gains of an
    axis that is not simulated (the metric cannot depend on them)."""
    params = params_from_dict(table, source)
    out = [("noise.gyro_std_deg_s", float(_get(table, "noise.gyro_std_deg_s", 0.0)), "noise")]
    out.append(("plant.inertia_scale", float(_get(table, "plant.inertia_scale", 1.0)), "plant"))
    for name, default in _MATRICES.items():
        m = np.asarray(_get(table, f"plant.{name}", default), dtype=float)
        out += [(f"plant.{name}.{i}.{j}", float(m[i, j]), "plant")
                for i in range(3) for j in range(i, 3)]  # fmt: skip
    out += [(f"motor.{k}", float(_get(table, f"motor.{k}", v)), "motor")
            for k, v in _config.MOTOR.items()]  # fmt: skip
    for axis in params.axes:
        spec = CONTROLLERS[params.axis(axis).controller]
        for group, defaults in (("gains", spec.defaults), ("current_gains", stw.DEFAULTS)):
            out += [(f"{axis}.{group}.{k}", float(_get(table, f"{axis}.{group}.{k}", v)),
                     "gains") for k, v in defaults.items()]  # fmt: skip
        out += _hardware.scenario_parameters(table.get(axis, {}), axis, _config.FRICTION)
        ref = 60.0 if axis == "pitch" else 0.0  # the loader's default reference
        out += [(k, v, "reference") for k, v in _signal_parameters(
            table, f"{axis}.reference_deg_s", ref)]  # fmt: skip
        out += [(k, v, "disturbance") for k, v in _signal_parameters(
            table, f"{axis}.load_torque")]  # fmt: skip
    for c in "pqr":
        out += [(k, v, "disturbance") for k, v in _signal_parameters(table, f"base.{c}_deg_s")]
    if params.sim.mode == "pitch":
        out += [(k, v, "disturbance") for k, v in _signal_parameters(
            table, "yaw.prescribed_rate_deg_s")]  # fmt: skip
    return [Parameter(*p) for p in out]


def _select(available, keys, source):
    """The parameters named by ``keys`` (None: all), else a `ConfigError` naming the key."""
    if keys is None:
        return list(available)
    by_key = {p.key: p for p in available}
    chosen = []
    for key in keys:
        if key in by_key:
            if by_key[key] not in chosen:
                chosen.append(by_key[key])
            continue
        split_key(key, source)  # a malformed key gets the key syntax error
        check_key(key, source)
        if key in STRUCTURAL_KEYS:
            why = "a numeric parameter; this key sets the compiled structure"
        elif key.split(".")[0] in ("sim", "metrics"):
            why = "a numeric parameter of the scenario, not a simulation or metric setting"
        else:
            why = "a numeric parameter of this scenario"
        names = ", ".join(p.key for p in available)
        raise ConfigError(source, key, f"{why} (its parameters: {names})", key)
    return chosen


def _metric_specs(metrics, axes, controllers, source) -> list:
    """``[(axis, name)]`` from ``name`` (every simulated axis) or ``axis.name``."""
    usable = [m for m in METRICS if m != "diverged"]
    out = []
    for item in metrics:
        axis, _, name = item.rpartition(".") if "." in item else ("", "", item)
        if name not in usable:
            raise ConfigError(source, "metrics", "a metric: " + ", ".join(usable), item)
        if axis and axis not in axes:
            raise ConfigError(source, "metrics", "an axis of this scenario: " + ", ".join(axes),
                              item)  # fmt: skip
        for a in [axis] if axis else axes:
            if name in OBSERVER_METRICS and not CONTROLLERS[controllers[a]].has_observer:
                raise ConfigError(source, "metrics", f"a metric of the {a} axis' controller "
                                  f"({controllers[a]} has no observer)", item)  # fmt: skip
            if (a, name) not in out:
                out.append((a, name))
    if not out:
        raise ConfigError(source, "metrics", "at least one metric", list(metrics))
    return out


# -- aggregates of a variant set ----------------------------------------------------------


def mean(values):
    return jnp.mean(values, axis=0)


def cvar(values, level):
    """Mean of the worst ``level`` fraction along axis 0 (a fractional last one weighted
    by its fraction): the tuner's definition. Differentiable (the sort is a permutation)."""
    n = values.shape[0]
    k = level * n
    worst_first = -jnp.sort(-values, axis=0)
    weights = jnp.clip(k - jnp.arange(n, dtype=values.dtype), 0.0, 1.0) / k
    return jnp.tensordot(weights, worst_first, axes=1)


# -- the result ----------------------------------------------------------------------------


@dataclass(frozen=True)
class SensitivityResult:
    """Sensitivities ``(N parameters, M metrics)``: ``forward`` (forward mode on the model
    smoothed at the point's site RMS) and ``fd`` (central differences of the exact model);
    ``value`` and ``smoothed`` the metrics at the point (aggregated over the variants).
    ``skipped``: key -> why it was left out (zero-valued: ``ln p`` undefined)."""

    parameters: tuple
    metrics: tuple  # "axis.metric"
    forward: np.ndarray
    fd: np.ndarray
    each_forward: np.ndarray  # (V, N, M): each variant's own, before the aggregate
    each_fd: np.ndarray
    value: np.ndarray
    smoothed: np.ndarray
    step: float
    check: str  # "exact" or "smoothed": the model of the central differences
    floor: float
    aggregate: str
    cvar_level: float
    variants: int
    widths: list  # per variant: site -> width (the factor applied)
    skipped: dict = field(default_factory=dict)
    timing: dict = field(default_factory=dict)

    @property
    def keys(self) -> tuple:
        return tuple(p.key for p in self.parameters)

    @property
    def disagree(self) -> np.ndarray:
        """``(N, M)``: sign or more than a factor of 2 apart, where either is past
        ``floor``; a NaN on either side counts as a disagreement."""
        a, b = self.forward, self.fd
        big = np.maximum(np.abs(a), np.abs(b)) >= self.floor
        with np.errstate(invalid="ignore", divide="ignore"):
            apart = (np.sign(a) != np.sign(b)) | (np.abs(a) > 2 * np.abs(b)) | (
                np.abs(b) > 2 * np.abs(a))  # fmt: skip
        return (big & apart) | ~np.isfinite(a) | ~np.isfinite(b)

    def order(self) -> np.ndarray:
        """Parameters by their largest ``|forward|`` over the metrics, largest first."""
        score = np.nan_to_num(np.abs(self.forward), nan=np.inf).max(axis=1)
        return np.argsort(-score, kind="stable")

    def rows(self) -> list:
        """The ranked table as dicts (one per parameter)."""
        out = []
        bad = self.disagree
        for rank, i in enumerate(self.order(), 1):
            p = self.parameters[i]
            row = {"rank": rank, "key": p.key, "value": p.value, "group": p.group}
            for j, m in enumerate(self.metrics):
                row[f"{m}.forward"] = float(self.forward[i, j])
                row[f"{m}.fd"] = float(self.fd[i, j])
                row[f"{m}.disagree"] = bool(bad[i, j])
            out.append(row)
        return out


# -- the computation -----------------------------------------------------------------------


def _stack(trees):
    return jax.tree_util.tree_map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *trees)


def _pad(tree, multiple):
    """Rows padded with copies of the last to a multiple of ``multiple`` (devices)."""
    n = jax.tree_util.tree_leaves(tree)[0].shape[0]
    extra = -n % multiple
    if not extra:
        return tree
    return jax.tree_util.tree_map(
        lambda x: np.concatenate([x, np.repeat(x[-1:], extra, axis=0)]), tree)


def _floating(x):
    return jnp.issubdtype(jnp.asarray(x).dtype, jnp.floating)


def _lane(pair, specs):
    """One parameter's lane: the metrics and their derivative along its direction."""
    p, t = pair
    dtype = p.sim.dt.dtype

    def metrics(s):
        q = jax.tree_util.tree_map(lambda a, b: a + s * b if _floating(a) else a, p, t)
        m = simulate(q).metrics
        return jnp.stack([m[a][name].astype(dtype) for a, name in specs])

    return jax.jvp(metrics, (jnp.zeros((), dtype),), (jnp.ones((), dtype),))


@functools.lru_cache(maxsize=16)
def _kernel(specs):
    """The forward pass over lanes of (point, direction) pairs, one jitted function per
    metric list, so that a second call of the same shapes compiles nothing."""
    return jax.jit(lambda p, t: map_variants(lambda pair: _lane(pair, specs), (p, t)))


def _compiled(fn, *args, **static):
    """``fn`` (jitted) compiled for ``args`` (and its ``static`` options) ahead of the
    call, and the seconds it took."""
    t0 = time.perf_counter()
    out = fn.lower(*args, **static).compile()
    return out, time.perf_counter() - t0


def _loads(tables, chosen, step, source):
    """Params of each variant at the point and at ``p e^(+-step)`` of each parameter:
    rows ``[v0, v0 p1+, v0 p1-, ..., v1, ...]``."""
    rows = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the inertia warning: once for the point is enough
        for table in tables:
            rows.append(params_from_dict(table, source))
            for p in chosen:
                value = float(_get(table, p.key, p.value))
                for sign in (1.0, -1.0):
                    t = _with_value(table, p.key, value * math.exp(sign * step), source)
                    rows.append(params_from_dict(t, source))
    return rows


def _widths(metrics_rows, axes) -> dict:
    """Each site's width: its steady RMS on the exact model over the simulated axes."""
    w = {s: np.sqrt(np.mean([metrics_rows[a][f"site_rms_{s}"] ** 2 for a in axes], axis=0))
         for s in SITES}  # fmt: skip
    return w


def sensitivity(
    config,
    metrics=DEFAULT_METRICS,
    keys=None,
    overrides=None,
    variants=None,
    aggregate="mean",
    cvar_level=0.2,
    step=DEFAULT_STEP,
    floor=DEFAULT_FLOOR,
    widths=None,
    width_factor=1.0,
    check="exact",
    dtype=None,
    source=None,
    allow_large=False,
) -> SensitivityResult:
    """Normalized sensitivities ``d ln(metric) / d ln(p)`` of a scenario's metrics.

    Args:
        config: a scenario TOML path or a parsed table.
        metrics: metric names (`jaxlos.METRICS`; every simulated axis) or ``axis.name``.
        keys: dotted config keys of the parameters (default: every numeric parameter,
            `scenario_parameters`).
        overrides: keys set on the config first (as ``--set``).
        variants: config key -> one value per variant (as `jaxlos.load_batch` takes):
            sensitivities of the metrics aggregated over the variants (``aggregate``:
            ``"mean"`` or ``"cvar"`` at ``cvar_level``, as a tuning job's scenarios).
            None: at the one point.
        step: ``h``, the central differences' step in ``ln p``.
        floor: below this in magnitude both ways, forward and difference are not
            compared (`SensitivityResult.disagree`).
        widths: site -> smoothing width of the forward pass, for every variant (default:
            each site's steady RMS on the exact model at the variant's point).
        width_factor: the widths times this (1: at the site RMS; on Case 1, 0.3 cut the
            smoothing bias of the RMS rate error from -25% to -11%, 0.1 made the
            tangent blow up: benchmarks/README.md).
        check: ``"exact"``: central differences of the exact model (what a user
            simulates); ``"smoothed"``: of the model the forward pass differentiates
            (``widths`` required), which checks the forward pass alone, without the
            smoothing's bias.
        dtype: float dtype of the runs (default: jax's default float).
    Returns:
        `SensitivityResult`. A parameter at 0 (``ln p`` undefined; its normalized
        sensitivity ``p d ln m / d p`` is 0 there) is left out and named in ``skipped``.
        Every problem with the input is a `ConfigError` naming the key, raised before
        anything compiles.
    """
    return run(prepare(
        config, metrics, keys, overrides, variants, aggregate, cvar_level, step, floor, widths,
        width_factor, check, source, allow_large), dtype)


@dataclass(frozen=True)
class Plan:
    """A checked sensitivity run (`prepare`), not yet compiled (`run`)."""

    source: str
    tables: list  # one config table per variant
    parameters: tuple
    specs: tuple  # (axis, metric)
    skipped: dict
    point: object  # the first variant's Params
    step: float
    floor: float
    aggregate: str
    cvar_level: float
    widths: dict | None
    width_factor: float
    check: str
    rows: list  # Params: each variant's point and p e^(+-step) of each parameter
    load_s: float


def prepare(config, metrics=DEFAULT_METRICS, keys=None, overrides=None, variants=None,
            aggregate="mean", cvar_level=0.2, step=DEFAULT_STEP, floor=DEFAULT_FLOOR,
            widths=None, width_factor=1.0, check="exact", source=None,
            allow_large=False) -> Plan:  # fmt: skip
    """Every check of `sensitivity` (its arguments, less ``dtype``), nothing compiled."""
    if isinstance(config, (str, Path)):
        source = source or str(config)
        config = read_toml(config)
    source = source or "<dict>"
    if isinstance(metrics, str):
        metrics = (metrics,)
    if aggregate not in AGGREGATES:
        raise ConfigError(source, "aggregate", "one of " + ", ".join(AGGREGATES), aggregate)
    if not (isinstance(cvar_level, (int, float)) and 0 < cvar_level <= 1):
        raise ConfigError(source, "cvar_level", "a fraction in (0, 1]", cvar_level)
    if not (isinstance(step, (int, float)) and 0 < step <= 0.5):
        raise ConfigError(source, "step", "a step in ln p in (0, 0.5]", step)
    if not (isinstance(width_factor, (int, float)) and width_factor > 0):
        raise ConfigError(source, "width_factor", "a factor > 0", width_factor)
    if not (isinstance(floor, (int, float)) and floor >= 0):
        raise ConfigError(source, "floor", "a magnitude >= 0", floor)
    if isinstance(keys, str):
        keys = (keys,)
    if check not in ("exact", "smoothed"):
        raise ConfigError(source, "check", "'exact' or 'smoothed'", check)
    if widths is not None:
        unknown = sorted(set(widths) - set(SITES))
        if unknown or not all(np.isfinite(float(w)) and float(w) >= 0 for w in widths.values()):
            raise ConfigError(source, "widths", "site -> width >= 0, sites: " + ", ".join(SITES),
                              widths)  # fmt: skip
        widths = {s: float(widths.get(s, 0.0)) for s in SITES}
    elif check == "smoothed":
        raise ConfigError(source, "widths", "the widths of the smoothed model (check = "
                          "'smoothed')")  # fmt: skip
    table = _config.merge(config, overrides or {}, source)
    tables = _variant_tables(table, variants, source)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        point = params_from_dict(tables[0], source)
        available = scenario_parameters(tables[0], source)
    chosen = _select(available, keys, source)
    controllers = {a: point.axis(a).controller for a in point.axes}
    specs = _metric_specs(metrics, point.axes, controllers, source)
    skipped = {p.key: "value 0: ln p undefined (p d ln m / d p is 0 there)"
               for p in chosen if p.value == 0.0}  # fmt: skip
    for t in tables[1:]:  # a variant set: a parameter at 0 in any variant is left out
        for p in chosen:
            if p.key not in skipped and float(_get(t, p.key, p.value)) == 0.0:
                skipped[p.key] = "value 0 in a variant: ln p undefined"
    chosen = [p for p in chosen if p.key not in skipped]
    if not chosen:
        raise ConfigError(source, "keys", "at least one parameter with a nonzero value",
                          sorted(skipped))  # fmt: skip
    V, N = len(tables), len(chosen)
    lanes = V * (1 + 2 * N) + 2 * V * N  # exact rows, and the jvp lanes (about two each)
    check_size(source, "sim.horizon", "variant-steps", lanes * steps_of(point),
               MAX_VARIANT_STEPS, allow_large)  # fmt: skip
    t0 = time.perf_counter()
    rows = _loads(tables, chosen, step, source)  # a perturbed value the loader refuses: here
    return Plan(source, tables, tuple(chosen), tuple(specs), skipped, point, float(step),
                float(floor), aggregate, float(cvar_level), widths, float(width_factor), check,
                rows, time.perf_counter() - t0)


def run(plan: Plan, dtype=None) -> SensitivityResult:
    """The two compiled passes of a run that `prepare` checked."""
    t_start = time.perf_counter()
    source, tables, chosen, specs = plan.source, plan.tables, plan.parameters, plan.specs
    step, point, widths, check = plan.step, plan.point, plan.widths, plan.check
    aggregate, cvar_level = plan.aggregate, plan.cvar_level
    V, N, rows = len(tables), len(chosen), plan.rows
    dtype = dtype or jnp.asarray(0.0).dtype
    cast = _caster(dtype)
    loaded = _stack(rows)  # float64: the directions are differences of these, cast after
    batch = cast(loaded)
    if check == "smoothed":
        batch = _smoothed(batch, {s: plan.width_factor * w for s, w in widths.items()}, dtype)
    n_dev = jax.local_device_count()
    exact_fn, exact_compile = _compiled(simulate_batch, _pad(batch, n_dev), sites=widths is None)
    t0 = time.perf_counter()
    exact = jax.tree_util.tree_map(np.asarray, exact_fn(_pad(batch, n_dev)).metrics)
    exact_run = time.perf_counter() - t0
    if any(np.any(exact[a]["diverged"]) for a in point.axes):
        bad = [i for i in range(len(rows)) if any(exact[a]["diverged"][i] for a in point.axes)]
        raise ValueError(f"{source}: {len(bad)} of the {len(rows)} exact-model runs diverged "
                         "(the point or a perturbed one); try a smaller step or another point")
    m_exact = np.stack([exact[a][name][: len(rows)] for a, name in specs], axis=-1)
    m_exact = m_exact.reshape(V, 1 + 2 * N, len(specs)).astype(float)
    base_idx = np.arange(V) * (1 + 2 * N)
    if widths is None:
        widths = _widths({a: {k: v[base_idx] for k, v in exact[a].items()} for a in point.axes},
                         point.axes)  # fmt: skip
    else:
        widths = {s: np.full(V, w) for s, w in widths.items()}
    widths = {s: plan.width_factor * w for s, w in widths.items()}

    # The lanes of the forward pass: variant v's point, smoothed at its own widths, and
    # the direction of parameter i (from its two loads).
    def rows_of(offset):
        idx = (base_idx[:, None] + offset + 2 * np.arange(N)[None, :]).ravel()
        return jax.tree_util.tree_map(lambda x: x[idx], loaded)

    plus, minus = rows_of(1), rows_of(2)
    scale = 1.0 / (2.0 * math.sinh(step))
    tangents = jax.tree_util.tree_map(
        lambda a, b: (a - b) * scale if np.issubdtype(a.dtype, np.floating) else np.zeros_like(a),
        plus, minus)  # fmt: skip
    tangents = cast(tangents)
    primal = jax.tree_util.tree_map(lambda x: np.repeat(x[base_idx], N, axis=0), batch)
    primal = _smoothed(primal, {s: np.repeat(w, N) for s, w in widths.items()}, dtype)
    tangents = _smoothed(tangents, dict.fromkeys(SITES, 0.0), dtype)  # widths stay fixed
    kernel = _kernel(tuple(specs))
    args = (_pad(primal, n_dev), _pad(tangents, n_dev))
    fwd_fn, fwd_compile = _compiled(kernel, *args)
    t0 = time.perf_counter()
    values, dvalues = (np.asarray(x)[: V * N].astype(float) for x in fwd_fn(*args))
    fwd_run = time.perf_counter() - t0
    values = values.reshape(V, N, -1)[:, 0]  # (V, M): the smoothed metrics at each point
    dvalues = dvalues.reshape(V, N, -1)  # (V, N, M): d m / d ln p_i

    agg = mean if aggregate == "mean" else (lambda x: cvar(x, cvar_level))
    smoothed = np.asarray(agg(jnp.asarray(values)))
    forward = np.stack([
        np.asarray(jax.jvp(agg, (jnp.asarray(values),), (jnp.asarray(dvalues[:, i]),))[1])
        for i in range(N)]) / smoothed  # fmt: skip
    value = np.asarray(agg(jnp.asarray(m_exact[:, 0])))
    up = np.stack([np.asarray(agg(jnp.asarray(m_exact[:, 1 + 2 * i]))) for i in range(N)])
    down = np.stack([np.asarray(agg(jnp.asarray(m_exact[:, 2 + 2 * i]))) for i in range(N)])
    with np.errstate(invalid="ignore", divide="ignore"):
        fd = (np.log(up) - np.log(down)) / (2 * step)
        each_fd = (np.log(m_exact[:, 1::2]) - np.log(m_exact[:, 2::2])) / (2 * step)
        each_forward = dvalues / values[:, None, :]
        forward = np.where(smoothed > 0, forward, np.nan)
    return SensitivityResult(
        parameters=tuple(chosen),
        metrics=tuple(f"{a}.{name}" for a, name in specs),
        forward=forward, fd=fd, each_forward=each_forward, each_fd=each_fd, value=value,
        smoothed=smoothed, step=float(step), check=check,
        floor=plan.floor, aggregate=aggregate, cvar_level=float(cvar_level), variants=V,
        widths=[{s: float(w[v]) for s, w in widths.items()} for v in range(V)],
        skipped=dict(plan.skipped),
        timing=dict(
            load_s=plan.load_s, exact_compile_s=exact_compile, exact_run_s=exact_run,
            forward_compile_s=fwd_compile, forward_run_s=fwd_run,
            run_s=time.perf_counter() - t_start, exact_lanes=len(rows), forward_lanes=V * N,
            devices=n_dev,
        ),
    )  # fmt: skip


def _variant_tables(table, variants, source) -> list:
    """One config table per variant (``variants``: key -> one value per variant)."""
    if not variants:
        return [table]
    lengths = {}
    for key, v in variants.items():
        check_key(key, source)
        if key in STRUCTURAL_KEYS:
            raise ConfigError(source, key, "a key that can vary within one batch (this one "
                              "sets the compiled structure)", key)  # fmt: skip
        v = np.asarray(v, dtype=float)
        if v.ndim != 1 or len(v) < 1:
            raise ConfigError(source, key, "a 1-D array of values (one per variant)",
                              f"shape {v.shape}")  # fmt: skip
        lengths[key] = len(v)
    if len(set(lengths.values())) > 1:
        raise ConfigError(source, ", ".join(lengths), "arrays of one length (one value per "
                          "variant)", lengths)  # fmt: skip
    n = next(iter(lengths.values()))
    out = []
    for row in range(n):
        t = copy.deepcopy(table)
        for key, v in variants.items():
            set_key(t, key, float(np.asarray(v, dtype=float)[row]), source)
        out.append(t)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for t in out:
            params_from_dict(t, source)  # each variant checked before anything compiles
    return out


def _caster(dtype):
    def f(tree):
        return jax.tree_util.tree_map(
            lambda x: x.astype(dtype) if np.issubdtype(x.dtype, np.floating) else x, tree)

    return f


def _smoothed(params, widths: dict, dtype):
    from dataclasses import replace

    old = params.smoothing
    sm = replace(old, **{s: np.broadcast_to(np.asarray(w, dtype), np.shape(getattr(old, s)))
                         for s, w in widths.items()})  # fmt: skip
    return replace(params, smoothing=sm)
