"""What both tuning methods share: the `Result` of a run, its clock (compile time taken
out), the start (exact-model scores at the initial gains, which fix the objective's
scales and the first smoothing widths), the widths that follow the best exact-model
point, the exact-model screen of candidate starts, the
progress bar, and the `Result` from a run's loop state.

A method (`_train.run_grad`: Adam; `_cmaes.run_cmaes`: CMA-ES) takes the `Problem`
(which holds its job) and returns a `Result`; `_report` turns that into files.
"""

import time
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np

from ._problem import refuse_diverged_start


@dataclass
class Result:
    """What a tuning run returns (both methods)."""

    method: str
    theta: np.ndarray  # the selected gains, in theta space
    initial_theta: np.ndarray
    history: list  # one dict per step / generation
    skipped: list = field(default_factory=list)  # steps with a non-finite loss or gradient
    exact_initial: float = float("nan")  # training objective, exact model
    exact_final: float = float("nan")
    selected_step: int = 0
    elapsed_s: float = 0.0  # wall-clock of the optimisation, compile time excluded
    compile_s: float = 0.0
    variant_steps: int = 0
    memory: dict = field(default_factory=dict)
    screen: dict | None = None  # the exact-model screen that chose the starting point
    restarts: list = field(default_factory=list)  # steps sent back to the best point
    widths: dict = field(default_factory=dict)  # scenario -> site -> width at factor 1 (last)
    widths_history: list = field(default_factory=list)  # {step, widths} as they moved
    checks: list = field(default_factory=list)  # gradient checks (`tuning._check`), as dicts
    estimator: str = "first"  # what the gradient run stepped along: first | zeroth | alpha


class Clock:
    """Wall-clock of a run with the evaluator's compile time taken out."""

    def __init__(self, ev, elapsed=0.0):
        self.ev, self.elapsed = ev, elapsed
        self._t, self._c = time.perf_counter(), ev.compile_s

    @contextmanager
    def paused(self):
        """Time spent inside is not the run's (a check that only informs the report)."""
        self.tick()
        try:
            yield
        finally:
            self._t, self._c = time.perf_counter(), self.ev.compile_s

    def tick(self) -> float:
        now, c = time.perf_counter(), self.ev.compile_s
        self.elapsed += (now - self._t) - (c - self._c)
        self._t, self._c = now, c
        return self.elapsed


def initial_scores(ev, theta0, pad_to: int = 1, state=None):
    """Exact-model values at the initial gains: they fix the objective's scales and the
    first smoothing widths (each site's steady RMS, per scenario, `follow_widths`), which
    the evaluator then uses. The objective there; a start where it is not finite is
    refused, with the cause. ``pad_to``: the gains repeated to the size of the method's
    later calls, so that this one reuses their compiled kernel instead of compiling its
    own. ``state``: a run's loop state, whose ``widths`` record this start."""
    values, sites = ev.population(np.repeat(theta0[None], max(1, pad_to), axis=0), 0.0)
    values = [v[:1] for v in values]
    ev.scales = ev.scales_from([v[0] for v in values])
    follow_widths(ev, sites, 0, state, 0, first=True)
    objective = float(ev.objective_of(values)[0])
    if not np.isfinite(objective):
        refuse_diverged_start(ev, values, objective)  # before the loop, with the cause
    return objective


def follow_widths(ev, sites, i, state=None, step=0, first=False):
    """The smoothing widths of the steps after an exact-model evaluation whose candidate
    ``i`` is the run's new best point (``sites``: `Evaluator.population`'s site RMS): the
    job's ``[smoothing] follow`` rule applied to that point's site RMS, per scenario. With
    `restore_widths` the only place a run's widths are set; each setting is recorded in
    ``state["widths"]`` (step, scenario -> site -> width), so a checkpoint holds them.
    ``first``: the run's start, where every rule takes the point's RMS."""
    new = ev.widths_from([s[i] for s in sites])
    rule = ev.job.smoothing.follow
    if first or rule == "point":
        ev.widths = new
    elif rule == "mean":  # geometric: a site's RMS moves by orders of magnitude
        ev.widths = [{k: np.sqrt(old[k] * w[k]) for k in w} for old, w in zip(ev.widths, new)]
    if state is not None:
        state.setdefault("widths", []).append(dict(step=step, widths=ev.widths_by_scenario()))


def restore_widths(ev, state):
    """The widths of a resumed run: its checkpoint's last record (per scenario, as the
    evaluator holds them, so the floats are the uninterrupted run's)."""
    ev.widths = ev.widths_of(state["widths"][-1]["widths"])


def screen(ev, keep: int = 1, state=None):
    """Score ``optimizer.screen`` gain vectors on the exact model in one batched call (the
    initial gains and log-uniform draws within the bounds); ``(the best ``keep`` thetas,
    their objectives, summary)``. The landscape is not convex (at Table I's gains Cases
    1-2 improve with a larger k1, while the better basin lies at a far smaller one):
    gradient descent refines the best screened points. The widths follow the best one
    (`follow_widths`, recorded in ``state``)."""
    job, tuned = ev.job, ev.tuned
    n = job.optimizer.screen
    lower, upper = tuned.bounds()
    rng = np.random.default_rng([job.train.seed, 0x5C2EE1])
    thetas = np.vstack([tuned.init_theta(), rng.uniform(lower, upper, (n - 1, tuned.size))])
    values, sites = ev.population(thetas, 0.0)
    scores = ev.objective_of(values)
    scores = np.where(np.isfinite(scores), scores, np.inf)
    order = np.argsort(scores, kind="stable")[:keep]
    i = int(order[0])
    if i != 0:  # the initial gains' widths are the run's already
        follow_widths(ev, sites, i, state, 0)
    summary = dict(candidates=n, best=float(scores[i]), initial=float(scores[0]),
                   best_gains=tuned.as_dict(tuned.from_theta(thetas[i])),
                   starts=[float(scores[j]) for j in order])  # fmt: skip
    return thetas[order], scores[order], summary


def finish(method, ev, clock, state, best_theta, theta0, exact0, compile_before, **extra):
    """The `Result` of a run (both methods) from its loop state."""
    return Result(
        method=method, theta=np.asarray(best_theta), initial_theta=theta0,
        history=state["history"], skipped=state["skipped"], exact_initial=exact0,
        exact_final=float(state["best"]), selected_step=int(state["best_step"]),
        elapsed_s=clock.tick(), compile_s=compile_before + ev.compile_s,
        variant_steps=ev.variant_steps, widths=ev.widths_by_scenario(),
        widths_history=state.get("widths", []),
        memory={f"{k[0]}[{k[1]}]": v for k, v in ev.memory.items()}, **extra,
    )  # fmt: skip


def progress_bar(job, total, initial, progress):
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=initial, desc=f"tune {job.name}", unit="step",
                disable=not progress, dynamic_ncols=True)  # fmt: skip
