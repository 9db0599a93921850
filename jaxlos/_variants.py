"""Variants: many values of one scenario run as batches, for sweeps, tuning and user code.

One layer serves `jaxlos sweep`, `jaxlos tune` and the Python API:

- `batch`: one scenario's `Params` with a leading variant axis on every leaf;
- keys: the dotted config keys of `jaxlos.merge` (``"pitch.load_torque.sines.0.amp"``);
- `Draw`: a random draw at a key, one schema for sweep specs and tuning jobs;
- `load_batch`: a scenario with one value per variant at some keys, as batched `Params`
  whose every leaf has the variant axis, or a `ConfigError` before anything compiles;
- `Group` and `group_by_structure`: batches that share one compiled structure merged
  into one (signals padded to a common length);
- `plan_chunks`: how a batch is split into chunks.
"""

import copy
import math
from dataclasses import dataclass, field
from pathlib import Path

import jax
import numpy as np

from . import _signals
from ._config import ConfigError, _Reader, merge, params_from_dict, read_toml, set_key
from ._devices import chunk_size
from ._params import Params, _leaf_name
from ._signals import Signal

# The top-level tables of a scenario config: a batch key lies in one of them.
SECTIONS = ("sim", "noise", "metrics", "plant", "motor", "base", "pitch", "yaw")
# Config keys that set the compiled program (static structure, not leaves): one value per
# batch. Sweeps may put them on a grid axis (one group per value); nothing can draw them.
STRUCTURAL_KEYS = (
    "sim.mode", "sim.horizon", "sim.current_loop_hz", "sim.rate_loop_hz", "sim.substeps",
    "sim.delay_samples", "sim.anti_windup", "motor.voltage_limit", "pitch.controller",
    "yaw.controller",
)  # fmt: skip

# -- batches ----------------------------------------------------------------------------


def batch(params: Params, size: int, reference: Params | None = None) -> Params:
    """Give every leaf a leading batch axis of ``size`` (for `simulate_batch`).

    Without ``reference`` every leaf is broadcast to ``(size, *leaf.shape)``. With it (the
    same config loaded with scalar values), leaves already holding one value per variant,
    as `params_from_dict` makes from numpy arrays, are kept and the rest broadcast:
    each leaf becomes ``(size, *reference_leaf.shape)``.

    Raises ValueError naming the leaf when a leaf holds one value per variant but no
    ``reference`` says so, or when its variants are not ``size``.
    """
    what = f"batch: expected size = an integer >= 1 (the variant count), got {size!r}"
    if isinstance(size, bool) or not isinstance(size, (int, np.integer)):
        raise TypeError(what)
    if size < 1:
        raise ValueError(what)
    if reference is None:
        _check_one_variant(params)
        return jax.tree_util.tree_map(lambda x: np.broadcast_to(x, (size,) + np.shape(x)), params)

    def grow(path, x, r):
        one = np.shape(r)
        try:
            return np.broadcast_to(x, (size, *one))
        except ValueError:
            raise ValueError(
                f"batch: {_leaf_name(path)} has shape {np.shape(x)}; expected {one} (one "
                f"value for every variant) or {(size, *one)} (one per variant, size = {size})"
            ) from None

    return jax.tree_util.tree_map_with_path(grow, params, reference)


def _check_one_variant(params: Params):
    """Fail where a leaf has more axes than one variant's value has (e.g. ``k1`` loaded
    from an array): broadcast again, its variants would become part of each variant's
    shape and the simulation would fail deep inside its scan. One variant's shapes are
    those of the default config with the same mode and controllers."""
    axes = {n: {"controller": params.axis(n).controller} for n in ("pitch", "yaw")}
    one = params_from_dict({"sim": {"mode": params.sim.mode}, **axes}, "<one variant>")
    # By name, not by tree structure: the structure also holds static values (step
    # counts, switches) that differ from the defaults' without changing any leaf's rank.
    shapes = {_leaf_name(k): np.shape(r) for k, r in jax.tree_util.tree_leaves_with_path(one)}
    for path, x in jax.tree_util.tree_leaves_with_path(params):
        name = _leaf_name(path)
        if name in shapes and np.ndim(x) > len(shapes[name]):
            raise ValueError(
                f"batch: {name} has shape {np.shape(x)}, more axes than one variant's value "
                f"(shape {shapes[name]} in the default config): it already holds one value "
                "per variant. Pass reference= (the same config loaded with scalar values) "
                "so that batch keeps such leaves and broadcasts the rest"
            )



# -- draws ------------------------------------------------------------------------------

# Each distribution's parameters, in the order of `Draw.args`.
DISTRIBUTIONS = {
    "uniform": ("low", "high"),
    "log_uniform": ("low", "high"),
    "normal": ("mean", "std"),
    "integers": ("low", "high"),  # low <= value < high
}


@dataclass(frozen=True)
class Draw:
    """Random values at one config key: ``dist`` with ``args`` (`DISTRIBUTIONS` order)."""

    key: str
    dist: str
    args: tuple
    label: str | None = None
    unit: str | None = None

    def sample(self, n: int, rng: np.random.Generator) -> np.ndarray:
        a, b = self.args
        if self.dist == "uniform":
            return rng.uniform(a, b, n)
        if self.dist == "log_uniform":
            return np.exp(rng.uniform(np.log(a), np.log(b), n))
        if self.dist == "normal":
            return rng.normal(a, b, n)
        return rng.integers(int(a), int(b), size=n).astype(np.int64)

    def widened(self, factor: float) -> "Draw":
        """The same draw ``factor`` times as wide about its centre (in log space for
        log-uniform; a non-negative uniform range stays non-negative; integers as is)."""
        if self.dist == "integers" or factor == 1.0:
            return self
        a, b = self.args
        if self.dist == "normal":
            args = (a, b * factor)
        elif self.dist == "log_uniform":
            c, h = 0.5 * math.log(a * b), 0.5 * math.log(b / a)
            args = (math.exp(c - factor * h), math.exp(c + factor * h))
        else:
            c, h = 0.5 * (a + b), 0.5 * (b - a)
            low = c - factor * h
            args = (max(low, 0.0) if a >= 0 else low, c + factor * h)
        return Draw(self.key, self.dist, args, self.label, self.unit)


def parse_draw(key, spec, source, where, skip=()) -> Draw:
    """A draw at ``key`` from its spec: ``[low, high]`` (uniform) or a table
    ``{dist = "uniform", low, high, label, unit}`` (``dist`` one of `DISTRIBUTIONS`,
    default uniform; ``normal`` takes ``mean`` and ``std``). ``skip``: other keys of the
    table that the caller reads."""
    if isinstance(spec, list):
        if len(spec) != 2:
            raise ConfigError(source, where, "[low, high] or { dist, low, high }", spec)
        spec = {"low": spec[0], "high": spec[1]}
    t = _Reader(source, spec, where + ".")
    t.used.update(skip)
    dist = t.raw("dist", "uniform")
    if not isinstance(dist, str) or dist not in DISTRIBUTIONS:
        raise t.error("dist", "one of " + ", ".join(map(repr, DISTRIBUTIONS)), dist)
    integer = dist == "integers"
    args = tuple(float(t.number(a, integer=integer)) for a in DISTRIBUTIONS[dist])
    if dist == "normal" and args[1] <= 0:
        raise t.error("std", "a standard deviation > 0", args[1])
    if dist != "normal" and not args[1] > args[0]:
        raise t.error("high", f"a bound above low = {args[0]:g}", args[1])
    if dist == "log_uniform" and args[0] <= 0:
        raise t.error("low", "a bound > 0 for a log-uniform draw", args[0])
    label, unit = t.raw("label"), t.raw("unit")
    for name, v in (("label", label), ("unit", unit)):
        if v is not None and not isinstance(v, str):
            raise t.error(name, "a string", v)
    t.done()
    return Draw(key, dist, args, label, unit)


def draw_values(draws, n: int, seed=0, source="<draws>") -> dict:
    """``key -> n values``: ``draws`` is a list of `Draw` or a dict key -> draw spec (see
    `parse_draw`: ``[low, high]`` or ``{dist = "normal", mean, std}``...). Keys are drawn
    in order from one ``numpy.random.default_rng(seed)``."""
    if isinstance(draws, dict):
        draws = [parse_draw(k, v, source, k) for k, v in draws.items()]
    rng = np.random.default_rng(seed)
    return {d.key: d.sample(int(n), rng) for d in draws}


# -- one batch --------------------------------------------------------------------------


def check_key(key, source, where=None):
    """A key of a config section (see `SECTIONS`), else a `ConfigError`."""
    where = key if where is None else where
    head = key.split(".")[0] if isinstance(key, str) else None
    if head not in SECTIONS:
        raise ConfigError(
            source, where, "a key in a config section (" + ", ".join(SECTIONS) + ")", key
        )


def with_keys(table: dict, values: dict, source="<config>", where=None) -> dict:
    """A copy of ``table`` with ``values`` set at their keys (arrays kept as they are)."""
    out = copy.deepcopy(table)
    for key, v in values.items():
        set_key(out, key, v, source, key if where is None else where)
    return out


def load_batch(config, values: dict, overrides=None, source=None, size=None) -> Params:
    """Batched `Params`: a scenario with one value per variant at config keys.

    Args:
        config: a scenario TOML path or a parsed table.
        values: config key -> a 1-D array (one value per variant; all of one length) or a
            single number shared by every variant. Keys of compiled structure
            (`STRUCTURAL_KEYS`: horizon, loop rates, mode, controller...) take a single
            value only.
        overrides: keys set on the config first, shared by every variant.
        source: the name errors give the config (default: its path, or "<dict>").
        size: the variant count, if known: arrays must have this length (without arrays,
            every variant is the config's).
    Returns:
        `Params` whose every leaf has a leading axis of the variant count, ready for
        `jaxlos.simulate_batch`. Every problem (an unknown key, a length mismatch, a
        structural key given an array, a value the config rejects) is a `ConfigError`
        naming the key, raised before anything compiles.
    """
    if isinstance(config, (str, Path)):
        source = source or str(config)
        config = read_toml(config)
    if not isinstance(config, dict):
        raise TypeError(f"load_batch: expected a config path or table (dict), got "
                        f"{type(config).__name__}")  # fmt: skip
    for name, arg in (("values", values), ("overrides", overrides or {})):
        if not isinstance(arg, dict):
            raise TypeError(f"load_batch: expected {name} as a dict of config key -> value, "
                            f"got {type(arg).__name__}")  # fmt: skip
    if size is not None and (isinstance(size, bool) or not isinstance(size, (int, np.integer))):
        raise TypeError(f"load_batch: expected size = None or an integer, got {size!r}")
    source = source or "<dict>"
    table = merge(config, overrides or {}, source)
    values = dict(values)
    lengths = {}
    for key, v in values.items():
        check_key(key, source)
        if isinstance(v, (list, tuple)):
            v = values[key] = np.asarray(v)
        if np.ndim(v) == 0:
            continue
        if not isinstance(v, np.ndarray) or v.ndim != 1:
            raise ConfigError(source, key, "a number or a 1-D array (one value per variant)",
                              f"an array of shape {np.shape(v)}")  # fmt: skip
        if key in STRUCTURAL_KEYS:
            raise ConfigError(
                source, key,
                "a single value: this key sets the compiled structure, so every variant of "
                "a batch shares it (a sweep grid axis runs one batch per value)",
                f"an array of {len(v)} values",
            )  # fmt: skip
        lengths[key] = len(v)
    if size is not None and lengths:
        lengths = {"size": int(size)} | lengths
    if len(set(lengths.values())) > 1:
        got = ", ".join(f"{k}: {n} values" for k, n in lengths.items())
        raise ConfigError(
            source, ", ".join(lengths), "arrays of one length (one value per variant)", got
        )
    n = next(iter(lengths.values()), 1 if size is None else int(size))
    if n < 1:
        raise ConfigError(source, ", ".join(lengths), "at least one variant", 0)
    params = _load_arrays(table, values, source)
    return batch(params, n, reference=_reference(table, values, params, source))


def _load_arrays(table, values, source) -> Params:
    """The config with arrays at ``values``' keys through the loader; a key whose values
    cannot be leaves of one program (the loader wants one number) is named."""
    try:
        return params_from_dict(with_keys(table, values, source), source)
    except ConfigError:
        raise
    except (TypeError, ValueError):
        pass
    for key, v in values.items():  # which key: each alone
        if np.ndim(v):
            try:
                params_from_dict(with_keys(table, {key: v}, source), source)
            except ConfigError:
                raise
            except (TypeError, ValueError):
                raise ConfigError(
                    source, key,
                    "a key that can vary within one batch; this one sets the compiled "
                    "structure: give it a single value (or sweep it as a grid axis)",
                    f"an array of {len(v)} values",
                ) from None  # fmt: skip
    raise ConfigError(source, ", ".join(values), "keys that can vary within one batch")


def _reference(table: dict, values: dict, target, source) -> Params:
    """One variant's config with the structure of ``target`` (the batch's params): row 0
    first, then the rows at each key's extremes. `batch` broadcasts to its leaf shapes."""
    arrays = {k: v for k, v in values.items() if np.ndim(v)}
    n = len(next(iter(arrays.values()))) if arrays else 1
    candidates = [0, n - 1]
    for v in arrays.values():
        candidates += [int(np.argmax(v)), int(np.argmin(v))]
    want = jax.tree_util.tree_structure(target)
    for row in dict.fromkeys(candidates):
        one = {k: (v[row] if np.ndim(v) else v) for k, v in values.items()}
        ref = params_from_dict(with_keys(table, one, source), source)
        if jax.tree_util.tree_structure(ref) == want:
            return ref
    raise ConfigError(
        source, ", ".join(arrays),
        "keys that can vary within one batch (one of them switches the compiled structure "
        "with its value: give it a single value, or sweep it as a grid axis)",
    )  # fmt: skip


# -- groups of one compiled structure ----------------------------------------------------


@dataclass(frozen=True)
class Group:
    """Variants that share one compiled structure: they run as one batch.

    ``members`` are the batches merged into it (a sweep's grid points of a structural
    axis, a tuning job's scenarios), ``slices`` their rows. ``rows`` places each variant
    in the caller's table; ``fixed`` is the structural config key -> value it runs at."""

    params: Params  # every leaf with a leading axis of ``size``
    members: tuple  # labels, in row order
    slices: tuple  # (start, stop) rows of each member
    steps: int  # current-loop periods per variant (the unit of variant-steps/s)
    rows: np.ndarray | None = None
    fixed: dict = field(default_factory=dict)

    @property
    def size(self) -> int:
        return self.slices[-1][1]

    @property
    def gyro_noise(self) -> bool:
        return bool(self.params.sim.gyro_noise)


def _is_signal(x) -> bool:
    return isinstance(x, Signal)


def structure(params: Params):
    """What must agree for two batches to share a compile: the tree with its static
    structure and each non-signal leaf's shape past the variant axis (signals are padded
    to a common number of terms)."""
    nodes, treedef = jax.tree_util.tree_flatten(params, is_leaf=_is_signal)
    shapes = tuple(None if _is_signal(x) else np.shape(x)[1:] for x in nodes)
    return treedef, shapes


def group_by_structure(batches, extra=None) -> list:
    """Merge batches of one compiled structure into `Group` s, in order of first appearance.

    Args:
        batches: ``(label, params)`` pairs, each ``params`` batched (as `load_batch` makes).
        extra: ``extra(label)`` must also agree within a group (e.g. a setting the caller
            compiles in); None: structure only.
    """
    found = {}
    for label, params in batches:
        key = (structure(params), None if extra is None else extra(label))
        found.setdefault(key, []).append((label, params))
    groups = []
    for members in found.values():
        trees = common_signals([p for _, p in members])
        params = trees[0] if len(trees) == 1 else jax.tree_util.tree_map(
            lambda *xs: np.concatenate(xs, axis=0), *trees
        )  # fmt: skip
        sizes = [len(jax.tree_util.tree_leaves(p)[0]) for p in trees]
        starts = np.cumsum([0] + sizes)
        sim = members[0][1].sim
        groups.append(Group(
            params=params,
            members=tuple(label for label, _ in members),
            slices=tuple((int(a), int(b)) for a, b in zip(starts[:-1], starts[1:])),
            steps=int(sim.n_rate * sim.n_current),
        ))  # fmt: skip
    return groups


def common_signals(trees: list) -> list:
    """``trees`` with every signal padded to the most terms of each kind among the trees
    of its structure (the same tree but for how many terms its signals have): terms
    that add nothing, so that those trees run on one compiled structure."""
    flat = [jax.tree_util.tree_flatten(t, is_leaf=_is_signal) for t in trees]
    out = []
    for nodes, treedef in flat:
        peers = [n for n, d in flat if d == treedef]
        padded = []
        for k, node in enumerate(nodes):
            if _is_signal(node):
                counts = {kind: max(_signals.count(n[k], kind) for n in peers)
                          for kind in _signals.TERMS}  # fmt: skip
                node = _signals.padded(node, counts)
            padded.append(node)
        out.append(jax.tree_util.tree_unflatten(treedef, padded))
    return out


# -- chunks -----------------------------------------------------------------------------


@dataclass(frozen=True)
class Chunk:
    index: int
    group: int
    lo: int  # rows of the group
    hi: int
    size: int  # compiled batch: hi - lo, padded with copies of the last variant


def split_chunks(n: int, size: int, group: int = 0, first_index: int = 0) -> list:
    """`Chunk` s of ``size`` covering rows ``0..n`` of one group."""
    return [
        Chunk(first_index + i, group, lo, min(n, lo + size), size)
        for i, lo in enumerate(range(0, n, size))
    ]


def plan_chunks(sizes, bytes_per_variant, budget_bytes, cap, multiple=1, source="<batch>",
                budget_key="memory_budget_gb", unit=1e9) -> list:  # fmt: skip
    """Chunks of each group (``sizes[g]`` variants of ``bytes_per_variant[g]`` bytes): as
    large as ``budget_bytes`` per device (``multiple`` devices) and ``cap`` variants allow,
    balanced (`_devices.chunk_size`). A budget below one variant is a `ConfigError` on
    ``budget_key`` (stated in units of ``unit`` bytes)."""
    chunks = []
    for g, (n, b) in enumerate(zip(sizes, bytes_per_variant)):
        per_device = int(budget_bytes // b)
        if per_device < 1:
            name = {1e9: "GB", 2**20: "MiB"}.get(unit, f"x {unit:g} bytes")
            raise ConfigError(
                source, budget_key,
                f"at least {b / unit:.3g} {name}: one variant needs about {b} bytes",
                budget_bytes / unit,
            )  # fmt: skip
        size = chunk_size(n, min(per_device * multiple, cap), multiple)
        chunks += split_chunks(n, size, g, len(chunks))
    return chunks
