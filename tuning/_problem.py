"""A tuning problem: the validated job with its training and held-out sets built (numpy
and jaxlos' loader only: every bad input is reported here, before anything compiles)."""

from dataclasses import dataclass, field

import jax.numpy as jnp
import numpy as np

from jaxlos import ConfigError

from . import _scenarios
from ._grad import Evaluator
from ._objective import objective_axes
from ._params import TunedGains


@dataclass
class Problem:
    job: object
    tuned: TunedGains
    axes: tuple  # the objective's axes
    train: object  # VariantSet
    heldout: dict  # controller -> VariantSet (exact-model evaluation)
    dtype: object
    stress: dict = field(default_factory=dict)  # controller -> VariantSet (never trained on)
    stress_axes: tuple = ()  # per stress group: the axes its objective sums over
    train_draws: dict = field(default_factory=dict)  # scenario -> key -> values (training)

    def evaluator(self, which: str = "train", controller: str | None = None, dtype=None,
                  scales=None, widths=None) -> Evaluator:  # fmt: skip
        """The `Evaluator` of the training set, or of the held-out set of ``controller``
        (default: the tuned one). ``dtype`` other than the set's: the training set built
        again from its draws in that precision (the float64 twin of the gradient check);
        ``scales`` and ``widths``: the objective's scales and the smoothing widths."""
        if which == "train":
            vset = self.train
            if dtype is not None and dtype != self.dtype:
                vset = _scenarios.build(self.job, "train", self.train_draws, dtype=dtype)
            dtype = dtype or self.dtype
        else:
            vset = self.heldout[controller or self.job.controller]
            dtype = getattr(jnp, self.job.heldout_dtype)
        return Evaluator(self.job, vset, self.tuned, self.axes, dtype, scales, widths)


def prepare(job) -> Problem:
    """Draw and load both sets (all controllers of the report), check them, compile nothing."""
    train_draws = _scenarios.draw(job, "train")
    heldout_draws = _scenarios.draw(job, "heldout")
    _scenarios.check_heldout_differs(job, train_draws, heldout_draws)
    train = _scenarios.build(job, "train", train_draws)
    held_dtype = getattr(jnp, job.heldout_dtype)
    heldout = {
        c: _scenarios.build(job, "heldout", heldout_draws, controller=c, dtype=held_dtype)
        for c in (job.controller, *job.compare)
    }
    stress, stress_axes = {}, ()
    if job.stress:
        stress_draws = _scenarios.draw(job, "stress")
        stress = {
            c: _scenarios.build(job, "stress", stress_draws, controller=c, dtype=held_dtype)
            for c in (job.controller, *job.compare)
        }
        stress_axes = tuple(_stress_axes(job, g) for g in stress[job.controller].groups)
    axes = None
    for group in train.groups:
        if group.probe is not None:  # a frequency term sums over its measured axis only
            continue
        params = group.params
        if job.axis not in params.axes:
            raise ConfigError(
                job.source, "tune.axis", f"an axis every scenario simulates {params.axes}",
                job.axis,
            )  # fmt: skip
        for spec in job.gains:
            if spec.axis is not None and spec.axis not in params.axes:
                raise ConfigError(
                    job.source, f"gains.{spec.key}",
                    f"a gain of an axis every scenario simulates {params.axes} (scenario "
                    f"'{group.scenarios[0]}' runs mode '{params.sim.mode}')", spec.key,
                )  # fmt: skip
        group_axes = objective_axes(job, params)
        if axes is not None and group_axes != axes:
            raise ConfigError(
                job.source, "objective.axes",
                "the axes to sum over, given explicitly when scenarios simulate different axes",
                "all",
            )  # fmt: skip
        axes = group_axes
    return Problem(
        job, TunedGains(job.axis, job.gains), axes, train, heldout, getattr(jnp, job.dtype),
        stress, stress_axes, train_draws,
    )  # fmt: skip


def refuse_diverged_start(ev, values, objective):
    """Raise the `ConfigError` of a training set whose exact-model objective at the
    initial gains, ``objective``, is not finite (``values``: `Evaluator.population_values`
    there). No step of such a run could count (each one's loss is NaN too), so it is
    refused before the loop: the error names the first scenario with diverging variants
    and what makes them diverge where that shows: a drawn key whose values set them apart
    from the variants that run, else the scenario's overrides."""
    job = ev.job
    index = {s.name: i for i, s in enumerate(job.scenarios)}
    terms = {f.name: i for i, f in enumerate(job.frequency)}
    for group, v in zip(ev.vset.groups, values):
        bad = ~np.all(np.isfinite(np.asarray(v[0])), axis=(-2, -1))  # per variant
        for name, (start, stop) in zip(group.scenarios, group.slices):
            b = bad[start:stop]
            if not b.any():
                continue
            if name in terms:
                i = terms[name]
                raise ConfigError(
                    job.source, f"frequency.{i}",
                    f"a frequency term whose variants run at the initial gains: {int(b.sum())} "
                    f"of {b.size} diverge or give no gain in '{name}' "
                    f"({job.frequency[i].config.name}), so the objective starts at "
                    f"{objective:g} (a smaller amp, or other gains' init)",
                )  # fmt: skip
            i = index[name]
            scn = job.scenarios[i]
            why = _separating_draw(ev.vset.draws.get(name, {}), b)
            if why is None and scn.overrides:
                given = (f"{k} = {v!r}" for k, v in scn.overrides.items())
                why = "its overrides: " + ", ".join(given)
            raise ConfigError(
                job.source, f"scenario.{i}",
                f"a scenario whose training variants run at the initial gains: {int(b.sum())} "
                f"of {b.size} diverge in '{name}' ({scn.config.name}), so the objective starts "
                f"at {objective:g} and no step could count"
                + (f"; {why}" if why else "") + " (change that, or the gains' init)",
            )  # fmt: skip
    raise ConfigError(
        job.source, "gains", "initial gains at which the training objective is finite",
        objective,
    )  # fmt: skip


def _separating_draw(draws: dict, bad) -> str | None:
    """``"they are those with KEY <= x"`` for a drawn key whose values set the diverging
    variants (``bad``) apart from the others, else ``None``."""
    if bad.all():
        return None
    for key, x in draws.items():
        x = np.asarray(x, float)
        if x[bad].max() < x[~bad].min():
            return f"they are those with {key} <= {x[bad].max():g}"
        if x[bad].min() > x[~bad].max():
            return f"they are those with {key} >= {x[bad].min():g}"
    return None


def _stress_axes(job, group) -> tuple:
    """A stress group's objective axes; its gains must go to axes it simulates."""
    i = [st.name for st in job.stress].index(group.scenarios[0])
    simulated = group.params.axes
    mode = group.params.sim.mode
    for axis in job.tuned_axes:
        if axis not in simulated:
            raise ConfigError(
                job.source, f"stress.{i}.config",
                f"a scenario that simulates every tuned axis {list(job.tuned_axes)} "
                f"(mode '{mode}' simulates {list(simulated)})", axis,
            )  # fmt: skip
    for axis in group.gains_on:
        if axis not in simulated:
            raise ConfigError(
                job.source, f"stress.{i}.gains_on",
                f"axes that mode '{mode}' simulates {list(simulated)}", group.gains_on,
            )  # fmt: skip
    axes = job.objective.axes or simulated
    for axis in axes:
        if axis not in simulated:
            raise ConfigError(
                job.source, "objective.axes",
                f"axes every stress scenario simulates (stress.{i}: {list(simulated)})", axis,
            )  # fmt: skip
    return tuple(axes)
