"""Variants of a sweep: grid points x Monte Carlo samples x controllers, built into
batched `Params` by `jaxlos.load_batch` (the one loader of batches).

Keys that set compiled structure (the horizon, the loop rates, the delay, the substeps)
cannot vary inside one batch: the variants at each of their values are one batch, and
`jaxlos.internal.group_by_structure` merges the batches that compile alike.
"""

import copy
from dataclasses import dataclass, replace

import jax
import numpy as np

from .._config import ConfigError, _Reader, merge, params_from_dict
from .._params import Params
from .._variants import Group, check_key, group_by_structure, load_batch, with_keys
from ._spec import SweepSpec, _grid_axes

AXES = ("pitch", "yaw")


@dataclass(frozen=True)
class Variants:
    """The inputs table (one row per variant) and its groups."""

    columns: dict  # variant, controller, point, sample, then one column per swept key
    groups: tuple
    axes: tuple  # driven axes, e.g. ("pitch",)
    grid_shape: tuple  # points per grid axis
    samples: int

    @property
    def n(self) -> int:
        return len(self.columns["variant"])


# -- values -----------------------------------------------------------------------------


def grid_values(axes: dict, source="<axes>") -> dict:
    """Cartesian product of grid axes, flattened (C order: the last axis varies fastest).

    ``axes``: key -> a list of values, or a table ``{start, stop, num, spacing}``.
    """
    items = [
        dict(key=k, values=list(v))
        if isinstance(v, (list, tuple, np.ndarray))
        else dict(key=k, **v)
        for k, v in axes.items()
    ]
    grid = _grid_axes(_Reader(source, {"grid": items}), source)
    mesh = np.meshgrid(*[a.values for a in grid], indexing="ij")
    return {a.key: m.ravel() for a, m in zip(grid, mesh)}


# -- the loader -------------------------------------------------------------------------


def _controller_table(config: dict, controller, overrides: dict, source) -> dict:
    """The base table with ``controller`` on every axis. An axis whose configured
    controller differs loses its ``gains`` table (those gains belong to the other
    controller); ``overrides`` (the spec's controller_overrides) are set after."""
    table = copy.deepcopy(config)
    if controller is not None:
        for axis in AXES:
            sub = table.setdefault(axis, {})
            if not isinstance(sub, dict):
                break  # the loader reports it
            if sub.get("controller", "sosmc_ftdo") != controller:
                sub.pop("gains", None)
            sub["controller"] = controller
    return merge(table, overrides, f"{source}: controller_overrides.{controller}")


def _with(table: dict, values: dict, source="<spec>") -> dict:
    return with_keys(table, values, source)


def _structure(params: Params):
    leaves, treedef = jax.tree_util.tree_flatten(params)
    return treedef, tuple(np.shape(x) for x in leaves)


def _load(table, source) -> Params:
    return params_from_dict(table, source)


# -- a spec's variants ------------------------------------------------------------------


def build_variants(spec: SweepSpec) -> Variants:
    """Every variant of ``spec``, checked and grouped by compiled structure (no compile)."""
    src = f"{spec.source} -> {spec.config_source}"
    grid = spec.grid
    shape = tuple(len(a.values) for a in grid)
    P, S = int(np.prod(shape)) if grid else 1, spec.samples
    controllers = spec.controllers or (None,)
    C = len(controllers)

    rng = np.random.default_rng(spec.mc_seed)
    drawn = {d.key: d.sample(S, rng) for d in spec.draws}
    if spec.vary_noise_seed:
        seed0 = int(spec.config.get("sim", {}).get("seed", 0))
        drawn["sim.seed"] = seed0 + np.arange(S, dtype=np.int64)

    bases = {}
    for c in controllers:
        table = _controller_table(spec.config, c, spec.controller_overrides.get(c, {}), spec.source)
        base = _load(table, src)  # the config and overrides alone
        bases[c] = (table, base)
    axes = bases[controllers[0]][1].axes
    names = {c: (c or bases[c][1].pitch.controller) for c in controllers}

    # Each axis on its own: is the key there, are its values valid, does it set structure?
    kinds = {}  # key -> "plain" | "scalar" (one value per batch) | "meta" (static switch)
    for c in controllers:
        table = bases[c][0]
        for i, a in enumerate(grid):
            kinds[a.key] = max(
                kinds.get(a.key, "plain"),
                _classify(spec, table, a.key, a.values, f"grid.{i}", src, True),
                key=("plain", "meta", "scalar").index,
            )
        for i, (key, v) in enumerate(drawn.items()):
            where = f"monte_carlo.draw.{i}" if key != "sim.seed" else "monte_carlo.vary_noise_seed"
            _classify(spec, table, key, np.unique(v), where, src, False)

    # The inputs table.
    rows = np.arange(C * P * S)
    c_idx, rest = np.divmod(rows, P * S)
    point, sample = np.divmod(rest, S)
    columns = {
        "variant": rows,
        "controller": np.asarray([names[c] for c in controllers])[c_idx],
        "point": point,
        "sample": sample,
    }
    grid_idx = np.unravel_index(point, shape) if grid else ()
    for a, idx in zip(grid, grid_idx):
        columns[a.key] = a.values[idx]
    for key, v in drawn.items():
        columns[key] = v[sample]

    groups = []
    structural = [a for a in grid if kinds[a.key] != "plain"]
    pos = [grid.index(a) for a in structural]
    for ci, c in enumerate(controllers):
        table = bases[c][0]
        mine = rows[c_idx == ci]
        combo = np.zeros(len(mine), int)  # one batch per combination of structural values
        if structural:
            combo = np.ravel_multi_index([grid_idx[p][mine] for p in pos], [shape[p] for p in pos])
        batches, scalars = [], {}
        for u in np.unique(combo):
            sel = mine[combo == u]
            vals = {a.key: columns[a.key][sel[0]].item() for a in structural}
            label = ", ".join([names[c]] + [f"{k} = {v:g}" for k, v in vals.items()])
            scalars[label] = tuple(v for k, v in vals.items() if kinds[k] == "scalar")
            batches.append((label, sel, _batch(spec, table, sel, columns, kinds, src)))
        rows_of = {label: sel for label, sel, _ in batches}
        merged = group_by_structure([(lb, p) for lb, _, p in batches], extra=scalars.get)
        for g in merged:
            groups.append(_sorted(g, np.concatenate([rows_of[m] for m in g.members]), columns))
    return Variants(columns, tuple(groups), axes, shape, S)


def _classify(spec, table, key, values, where, src, grid_axis) -> str:
    """Check one axis alone (the others at the config's values): the key exists, the
    config accepts its values, and whether it sets compiled structure."""
    check_key(key, spec.source, f"{where}.key")
    values = np.asarray(values)
    try:
        _load(_with(table, {key: values[0]}, src), src)
    except ConfigError as e:
        if _takes_numbers(table, key, src):  # the key is fine: its value is not
            raise ConfigError(
                spec.source, f"{where} ({key})",
                f"values the config accepts ({e.key}: {e.expected})", values[0].item(),
            ) from None  # fmt: skip
        raise ConfigError(
            spec.source,
            f"{where}.key",
            f"a numeric key of the scenario config that takes this axis' values "
            f"({e.key}: {e.expected})",
            key,
        ) from None
    try:
        as_array = _load(_with(table, {key: values}, src), src)
    except ConfigError as e:
        raise ConfigError(
            spec.source,
            f"{where} ({key})",
            f"values the config accepts ({e.key}: {e.expected})",
            f"values in [{values.min():g}, {values.max():g}]",
        ) from None
    except (TypeError, ValueError):
        if not grid_axis:
            raise ConfigError(
                spec.source,
                f"{where}.key",
                "a key that can vary within one batch; this one "
                "sets the compiled structure (sample count or rate): sweep it as a [[grid]] axis",
                key,
            ) from None
        return "scalar"
    shared = _structure(as_array)[0]
    check = values if grid_axis else values[[0, -1]]
    for v in check:
        if _structure(_load(_with(table, {key: v}, src), src))[0] != shared:
            if not grid_axis:
                raise ConfigError(
                    spec.source,
                    f"{where}.key",
                    "a key that can vary within one batch; its "
                    "values switch compiled structure: sweep it as a [[grid]] axis",
                    key,
                )
            return "meta"
    return "plain"


def _takes_numbers(table, key, src) -> bool:
    """Whether ``key`` is a numeric key of the config at all (it loads at 1, a value
    most numeric keys accept), so that a refused axis value is reported as a value."""
    try:
        _load(_with(table, {key: 1}, src), src)
    except (ConfigError, TypeError, ValueError):
        return False
    return True


def _batch(spec, table, sel, columns, kinds, src) -> Params:
    """The variants at rows ``sel`` (one structural combination) as one batch: a key with
    one value over them (or of "scalar" kind) is set once, the others per variant."""
    keys = [k for k in spec.axis_keys] + (["sim.seed"] if spec.vary_noise_seed else [])
    values = {}
    for key in keys:
        v = columns[key][sel]
        values[key] = v[0] if kinds.get(key) == "scalar" or np.all(v == v[0]) else v
    return load_batch(table, values, source=src)


def _sorted(group: Group, rows, columns) -> Group:
    """``group`` with its variants in the order of the table (``rows`` ascending) and the
    keys that hold one value over them as ``fixed``."""
    order = np.argsort(rows, kind="stable")
    params = group.params
    if not np.array_equal(order, np.arange(len(rows))):
        params = jax.tree_util.tree_map(lambda x: np.asarray(x)[order], params)
    rows = rows[order]
    fixed = {}
    for key, col in columns.items():
        if key not in ("variant", "controller", "point", "sample"):
            v = col[rows]
            if np.all(v == v[0]):
                fixed[key] = v[0].item()
    return replace(group, params=params, rows=rows, fixed=fixed)
