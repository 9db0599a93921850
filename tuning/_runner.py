"""What both tuning methods share: the `Result` of a run, its clock (compile time taken
out), the start (exact-model scores at the initial gains, which fix the objective's
scales and the smoothing widths), the exact-model screen of candidate starts, the
progress bar, and the `Result` from a run's loop state.

A method (`_train.run_grad`: Adam; `_cmaes.run_cmaes`: CMA-ES) takes the `Problem`
(which holds its job) and returns a `Result`; `_report` turns that into files.
"""

import time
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
    widths: dict = field(default_factory=dict)  # scenario -> site -> width at factor 1
    checks: list = field(default_factory=list)  # gradient checks (`tuning._check`), as dicts
    estimator: str = "first"  # what the gradient run stepped along: first | zeroth | alpha


class Clock:
    """Wall-clock of a run with the evaluator's compile time taken out."""

    def __init__(self, ev, elapsed=0.0):
        self.ev, self.elapsed = ev, elapsed
        self._t, self._c = time.perf_counter(), ev.compile_s

    def tick(self) -> float:
        now, c = time.perf_counter(), self.ev.compile_s
        self.elapsed += (now - self._t) - (c - self._c)
        self._t, self._c = now, c
        return self.elapsed


def initial_scores(ev, theta0, pad_to: int = 1):
    """Exact-model values at the initial gains: they fix the objective's scales and the
    smoothing widths (each site's steady RMS, per scenario), which the evaluator then
    uses. The objective there; a start where it is not finite is refused, with the cause.
    ``pad_to``: the gains repeated to the size of the method's later calls, so that this
    one reuses their compiled kernel instead of compiling its own."""
    values, sites = ev.population(np.repeat(theta0[None], max(1, pad_to), axis=0), 0.0)
    values = [v[:1] for v in values]
    ev.scales = ev.scales_from([v[0] for v in values])
    ev.widths = ev.widths_from([s[0] for s in sites])
    objective = float(ev.objective_of(values)[0])
    if not np.isfinite(objective):
        refuse_diverged_start(ev, values, objective)  # before the loop, with the cause
    return objective


def screen(ev, keep: int = 1):
    """Score ``optimizer.screen`` gain vectors on the exact model in one batched call (the
    initial gains and log-uniform draws within the bounds); ``(the best ``keep`` thetas,
    their objectives, summary)``. The landscape is not convex (at Table I's gains Cases
    1-2 improve with a larger k1, while the better basin lies at a far smaller one):
    gradient descent refines the best screened points."""
    job, tuned = ev.job, ev.tuned
    n = job.optimizer.screen
    lower, upper = tuned.bounds()
    rng = np.random.default_rng([job.train.seed, 0x5C2EE1])
    thetas = np.vstack([tuned.init_theta(), rng.uniform(lower, upper, (n - 1, tuned.size))])
    scores = ev.objective_of(ev.population_values(thetas, 0.0))
    scores = np.where(np.isfinite(scores), scores, np.inf)
    order = np.argsort(scores, kind="stable")[:keep]
    i = int(order[0])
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
        memory={f"{k[0]}[{k[1]}]": v for k, v in ev.memory.items()}, **extra,
    )  # fmt: skip


def progress_bar(job, total, initial, progress):
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=initial, desc=f"tune {job.name}", unit="step",
                disable=not progress, dynamic_ncols=True)  # fmt: skip
