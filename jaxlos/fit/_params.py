"""Fitted parameters: any numeric config key, by its dotted name, with bounds and a scale.

A config key reaches the model through the config loader (unit conversions, keys shared
by several leaves such as ``motor.phi`` on both motors). The loader runs outside jit, so
each key's effect is found by loading the config at three values: the leaves that move
must move affinely with it (``leaf = leaf0 + slope * (value - value0)``), which every
numeric key of the loader does; that map is then applied inside the traced residual.
A key that changes the structure (a step count, a switch) or moves a leaf nonlinearly is
refused, naming it.
"""

import math
from dataclasses import dataclass

import jax
import numpy as np

from .._config import ConfigError, merge, params_from_dict, split_key


@dataclass(frozen=True)
class FitParam:
    key: str  # dotted config key, as --set takes it
    lower: float
    upper: float
    log: bool  # fitted in log(value), else in value / scale
    init: float  # the config's value (the start)


@dataclass(frozen=True)
class LeafMap:
    """How one key moves the leaves: ``leaf[i] = base[i] + slope[i] * (value - init)``."""

    index: tuple  # positions in the flattened Params leaves
    slope: tuple


def parse_param(text: str, source="--param"):
    """``KEY=LO:HI`` or ``KEY=LO:HI:log`` / ``:lin`` -> ``(key, lo, hi, log)``. Without a
    scale: log where both bounds are positive, else linear."""
    key, sep, spec = text.partition("=")
    parts = spec.split(":")
    expected = "KEY=LO:HI[:log|:lin], e.g. plant.inertia_scale=0.5:2:log"
    if not sep or len(parts) not in (2, 3):
        raise ConfigError(source, text, expected)
    key = key.strip()
    split_key(key, source)
    try:
        lo, hi = float(parts[0]), float(parts[1])
    except ValueError:
        raise ConfigError(source, key, "numeric bounds LO:HI", spec) from None
    if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
        raise ConfigError(source, key, "finite bounds with LO < HI", spec)
    scale = parts[2].strip() if len(parts) == 3 else ("log" if lo > 0 else "lin")
    if scale not in ("log", "lin"):
        raise ConfigError(source, key, "the scale log or lin", scale)
    if scale == "log" and lo <= 0:
        raise ConfigError(source, key, "positive bounds for a log scale", spec)
    return key, lo, hi, scale == "log"


def _flat(params):
    leaves, tree = jax.tree_util.tree_flatten(params)
    return [np.asarray(x) for x in leaves], tree


def resolve(table: dict, source, specs) -> tuple:
    """``specs`` ``[(key, lo, hi, log)]`` against the config ``table`` -> ``(params,
    [FitParam], [LeafMap])``: the config's `Params` and each key's affine leaf map."""
    base = params_from_dict(table, source)
    leaves0, tree0 = _flat(base)
    fitted, maps, seen = [], [], {}
    for key, lo, hi, log in specs:
        if key in seen:
            raise ConfigError("--param", key, "each key once")
        probes = [lo, 0.5 * (lo + hi), hi]
        if log:
            probes[1] = math.sqrt(lo * hi)
        loaded = []
        for v in probes:
            try:
                p = params_from_dict(merge(table, {key: float(v)}, source), source)
            except ConfigError as e:
                expected = f"bounds the config accepts (at {v:g}: {e})"
                raise ConfigError("--param", key, expected) from None
            leaves, tree = _flat(p)
            if tree != tree0:
                raise ConfigError(
                    "--param", key,
                    "a key that changes values only (this one changes the model's structure: "
                    "a count, a switch or a signal's terms)",
                )  # fmt: skip
            loaded.append(leaves)
        moved = [
            i for i in range(len(leaves0))
            if any(not np.array_equal(loaded[j][i], loaded[0][i]) for j in (1, 2))
        ]  # fmt: skip
        if not moved:
            raise ConfigError("--param", key, "a key that moves the model (this one changes "
                              "no value of it)")  # fmt: skip
        slopes = []
        for i in moved:
            if not np.issubdtype(leaves0[i].dtype, np.floating):
                raise ConfigError("--param", key, "a real-valued key (it sets an integer)")
            s1 = (loaded[1][i] - loaded[0][i]) / (probes[1] - probes[0])
            s2 = (loaded[2][i] - loaded[1][i]) / (probes[2] - probes[1])
            if not np.allclose(s1, s2, rtol=1e-7, atol=1e-12 * np.max(np.abs(s1))):
                raise ConfigError("--param", key, "a key the model reads linearly (unit "
                                  "conversions aside); this one moves a value nonlinearly")
            slopes.append(s1)
        # The config's own value: where the first moved leaf stands now, mapped back.
        i0, s0 = moved[0], slopes[0]
        j = int(np.argmax(np.abs(s0)))
        init = probes[0] + float(
            (np.ravel(leaves0[i0])[j] - np.ravel(loaded[0][i0])[j]) / np.ravel(s0)[j]
        )
        if not lo <= init <= hi:
            raise ConfigError("--param", key, f"bounds around the config's value {init:.6g}",
                              f"{lo:g}:{hi:g}")  # fmt: skip
        fitted.append(FitParam(key, lo, hi, log, init))
        maps.append(LeafMap(tuple(moved), tuple(slopes)))
        seen[key] = True
    return base, fitted, maps


def apply(params, fitted, maps, values):
    """``params`` with each fitted key at ``values[k]`` (traced; the leaf maps of
    `resolve`)."""
    leaves, tree = jax.tree_util.tree_flatten(params)
    leaves = list(leaves)
    for p, m, v in zip(fitted, maps, values):
        for i, s in zip(m.index, m.slope):
            leaves[i] = leaves[i] + s * (v - p.init)
    return jax.tree_util.tree_unflatten(tree, leaves)


def to_values(fitted, z):
    """Fitted coordinates -> config values: ``exp(z)`` on a log scale, ``init + z * span``
    on a linear one (span: the bounds' width)."""
    import jax.numpy as jnp

    return jnp.stack([
        jnp.exp(z[k]) if p.log else p.init + z[k] * (p.upper - p.lower)
        for k, p in enumerate(fitted)
    ])  # fmt: skip


def to_coords(fitted, values):
    return np.array([
        math.log(v) if p.log else (v - p.init) / (p.upper - p.lower)
        for p, v in zip(fitted, values)
    ])  # fmt: skip


def value_slopes(fitted, values):
    """d value / d z at ``values`` (for the standard errors)."""
    return np.array([v if p.log else p.upper - p.lower for p, v in zip(fitted, values)])
