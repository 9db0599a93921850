"""Scenario-variant sets (training, held-out) built through jaxlos' variants layer.

Each scenario's values are drawn with numpy from the job's ranges (`jaxlos.internal.Draw`) and
loaded as one batch by `jaxlos.load_batch`. Scenarios whose compiled structure agrees
(mode, sample rates, delay, controller, ...) are merged by `jaxlos.internal.group_by_structure`
(signals padded with zero-amplitude terms to a common length), so Case 1 and Case 2
share one compile; each group remembers which rows belong to which scenario.
"""

import copy
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from jaxlos import ConfigError, cast, load_batch, merge, read_toml
from jaxlos.internal import Group, group_by_structure
from jaxlos.internal import set_key as set_path

from . import _frequency
from ._job import Stress


@dataclass(frozen=True)
class ScenarioGroup(Group):
    """A `jaxlos.internal.Group` whose members are scenarios, with what the objective weighs them
    by (a group's scenarios share the window: it is compiled in)."""

    weights: tuple = ()  # scenario weights of the objective
    window: int = 0  # truncated-sensitivity window of the group's scenarios
    gains_on: tuple = ()  # stress sets: the axes that get the tuned gains
    probe: object = None  # a frequency term's group: its `_frequency.ProbeTerm`

    @property
    def scenarios(self) -> tuple:
        return self.members

    @property
    def steps_per_variant(self) -> int:
        return self.steps


@dataclass(frozen=True)
class VariantSet:
    which: str  # "train" | "heldout"
    controller: str
    groups: tuple  # of Group
    draws: dict  # scenario -> {key: values}

    @property
    def scenarios(self) -> tuple:
        return tuple(s for g in self.groups for s in g.scenarios)


def draw(job, which: str) -> dict:
    """``scenario -> {key: np.ndarray}``: the drawn values of one set (numpy only)."""
    if which == "stress":  # each its own set; streams apart from the scenarios' ([seed, i])
        return {
            st.name: _sample(
                st.draws, st.set.variants, np.random.default_rng([st.set.seed, 1000 + i])
            )
            for i, st in enumerate(job.stress)
        }
    spec = getattr(job, which)
    out = {}
    for i, scn in enumerate(job.scenarios):
        rng = np.random.default_rng([spec.seed, i])
        out[scn.name] = _sample(getattr(scn, which), spec.variants, rng)
    widen = job.heldout.widen if which == "heldout" else 1.0
    for i, fr in enumerate(job.frequency):  # streams apart from the scenarios' ([seed, i])
        ranges = {k: d.widened(widen) for k, d in fr.draws.items()}
        out[fr.name] = _sample(ranges, fr.variants, np.random.default_rng([spec.seed, 2000 + i]))
    return out


def _sample(ranges: dict, n: int, rng) -> dict:
    return {key: ranges[key].sample(n, rng) for key in sorted(ranges)}


def check_heldout_differs(job, train: dict, heldout: dict):
    """A held-out variant equal to a training variant (same keys, same values) is an error:
    the report would not be a held-out evaluation."""
    for i, scn in enumerate(job.scenarios):
        tr, he = train[scn.name], heldout[scn.name]
        if set(tr) != set(he):
            continue
        keys = sorted(tr)
        seen = {tuple(float(tr[k][j]) for k in keys) for j in range(job.train.variants)}
        for j in range(job.heldout.variants):
            if tuple(float(he[k][j]) for k in keys) in seen:
                raise ConfigError(
                    job.source,
                    f"scenario.{i}.heldout",
                    "held-out variants different from the training ones (another [heldout] "
                    "seed, or other ranges)",
                    f"held-out variant {j} of '{scn.name}' equals a training variant",
                )


def members(job, which: str) -> tuple:
    """The scenarios of a set: the job's, or its stress scenarios (``which = "stress"``)."""
    return job.stress if which == "stress" else job.scenarios


def set_spec(job, scn, which: str):
    """Seed, variants, horizon of ``scn`` in a set (a stress scenario has its own)."""
    return scn.set if which == "stress" else getattr(job, which)


def controlled_axes(job, scn, which: str) -> tuple:
    """The axes that run the tuned controller (or, compared, the other one)."""
    return scn.gains_on if which == "stress" else job.tuned_axes


def scenario_table(job, scn, which: str, controller: str) -> dict:
    """The raw table of one scenario in one set (the drawn keys not yet set)."""
    spec = set_spec(job, scn, which)
    source = _source(job, scn)
    table = copy.deepcopy(read_toml(scn.config))
    for key, value in scn.overrides.items():
        set_path(table, key, copy.deepcopy(value), source)
    axes = controlled_axes(job, scn, which)
    table = merge(
        table,
        {
            "sim.horizon": spec.horizon,
            "metrics.steady_start": spec.steady_start,
            **{f"{axis}.controller": controller for axis in axes},
        },
    )
    if controller != job.controller:  # compared controllers run their Table I gains
        for axis in axes:
            table[axis].pop("gains", None)
    return table


def build(job, which: str, draws: dict, controller: str | None = None, dtype=None) -> VariantSet:
    """Load every scenario of a set (validated by jaxlos, no compile) and group them."""
    controller = controller or job.controller
    dtype = dtype or getattr(jnp, job.dtype)
    batches, scenarios = [], {}
    for scn in members(job, which):
        table = scenario_table(job, scn, which, controller)
        n = set_spec(job, scn, which).variants
        params = load_batch(table, draws[scn.name], source=_source(job, scn), size=n)
        batches.append((scn.name, params))
        scenarios[scn.name] = scn
    groups = []
    # a group shares its window (compiled in) and, in a stress set, the axes the gains go to
    extra = lambda name: (scenarios[name].window, getattr(scenarios[name], "gains_on", ()))  # noqa: E731
    for g in group_by_structure(batches, extra=extra):
        group_members = [scenarios[name] for name in g.members]
        params = cast(jax.tree_util.tree_map(jnp.asarray, g.params), dtype)
        groups.append(ScenarioGroup(
            params=params, members=g.members, slices=g.slices, steps=g.steps,
            weights=tuple(s.weight for s in group_members),
            window=group_members[0].window,
            gains_on=getattr(group_members[0], "gains_on", ()),
        ))  # fmt: skip
    if which != "stress":
        groups += [_frequency_group(job, i, which, draws, controller, dtype)
                   for i in range(len(job.frequency))]  # fmt: skip
    return VariantSet(which, controller, tuple(groups), draws)


def _frequency_group(job, i, which, draws, controller, dtype) -> ScenarioGroup:
    """One frequency term as a group of its own: its own horizon, and a kernel that
    computes the harmonic gain (`_frequency`) instead of ``simulate``'s metrics."""
    fr = job.frequency[i]
    source = f"{job.source} (frequency term '{fr.name}': {fr.config.name})"
    table = _frequency.term_table(job, fr, controller)
    params = load_batch(table, draws[fr.name], source=source, size=fr.variants)
    if not set(job.tuned_axes) <= set(params.axes):
        raise ConfigError(
            job.source, f"frequency.{i}.config",
            f"a scenario that simulates every tuned axis {list(job.tuned_axes)} (mode "
            f"'{params.sim.mode}' simulates {list(params.axes)})", fr.config.name,
        )  # fmt: skip
    sim = params.sim
    return ScenarioGroup(
        params=cast(jax.tree_util.tree_map(jnp.asarray, params), dtype), members=(fr.name,),
        slices=((0, fr.variants),), steps=int(sim.n_rate * sim.n_current),
        weights=(fr.weight,), window=fr.window, probe=_frequency.probe_term(fr, params.axes),
    )  # fmt: skip


def _source(job, scn) -> str:
    kind = "stress scenario" if isinstance(scn, Stress) else "scenario"
    return f"{job.source} ({kind} '{scn.name}': {scn.config.name})"
