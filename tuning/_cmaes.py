"""Derivative-free baseline: CMA-ES (pycma, N. Hansen's reference implementation) on the
same objective and sets.

CMA-ES needs no gradient, so by default it scores candidates on the exact model
(``[cmaes] factor = 0``). pycma asks for a generation, the evaluator scores it as one
compiled call over (population x variants), pycma is told the scores. Candidates outside
the bounds are projected onto them before they are scored and told (pycma clips a told
point that its distribution would not have sampled). Same checkpoints, resume, history
and cost accounting as the gradient method.
"""

import pickle
import warnings
from pathlib import Path
from typing import TYPE_CHECKING

import jax.numpy as jnp
import numpy as np

from jaxlos import ConfigError

from . import _checkpoint
from ._runner import (
    Clock,
    Result,
    finish,
    follow_widths,
    initial_scores,
    progress_bar,
    restore_widths,
    screen,
)

if TYPE_CHECKING:
    import cma


class _Normal:
    """pycma's ``randn(lam, N)`` from a generator of our own: pycma's default draws from
    numpy's global state, which any other code moves; this one is seeded by the job and
    pickled with the strategy, so a resumed run draws what the uninterrupted run drew."""

    def __init__(self, seed: int):
        self.rng = np.random.default_rng(seed)

    def __call__(self, *shape):
        return self.rng.standard_normal(shape)


def _strategy(job, theta0) -> "cma.CMAEvolutionStrategy":
    import cma  # here, not at the top: pycma loads matplotlib and scipy.stats (1.2 s)

    options = {
        "popsize": job.cmaes.population,
        "randn": _Normal(job.train.seed),
        "seed": np.nan,  # no reseeding of numpy's global state: `_Normal` draws
        "verbose": -9,  # no prints, no data files: the history is ours
        "verb_log": 0,
        "verb_disp": 0,
    }  # the run lasts `generations`: pycma's stopping rules (es.stop()) are not consulted
    return cma.CMAEvolutionStrategy(np.asarray(theta0, float), job.cmaes.sigma_init, options)


def _save_strategy(es) -> np.ndarray:
    return np.frombuffer(pickle.dumps(es), np.uint8)


def _load_strategy(out, arrays) -> "cma.CMAEvolutionStrategy":
    if "es" not in arrays:
        raise ConfigError(
            Path(out) / _checkpoint.NAME, "es",
            "a CMA-ES checkpoint with pycma's state (this one is from an older jaxlos); "
            "use --overwrite to start again",
        )  # fmt: skip
    # pickle: the strategy is a Python object; the file is the run's own checkpoint.
    return pickle.loads(arrays["es"].tobytes())


def _inject_gradient(es, ev, tuned, dtype, factor):
    """Hand pycma one candidate along the smoothed model's gradient at the mean, in the
    metric of its covariance (``-C g``); pycma rescales an injected direction to the
    length of a sample (Hansen 2011, "Injecting external solutions into CMA-ES"). The
    index of the candidate in the next ``ask`` (after pycma's own injections), or None
    where the gradient is not finite and nothing is injected."""
    mean = tuned.project(jnp.asarray(es.mean, dtype))
    _, g = ev.value_and_grad(mean, factor)
    g = np.asarray(g, float)
    if not np.all(np.isfinite(g)) or not np.any(g):
        return None
    y = -es.sm.C @ g
    index = len(es.pop_injection_directions)
    # longer than a sample, so that pycma rescales it to a sample's random length
    es.inject([es.mean + y * (2 * np.sqrt(es.N) / es.mahalanobis_norm(y))])
    return index


def _told_solutions(asked, population) -> list:
    """The scored candidates as pycma is told them: as asked, unless the bounds moved
    them. pycma knows the candidates it injects (and ours) by their exact value, so a
    candidate the gains' dtype only rounded is told as asked."""
    projected = np.asarray(population, float)
    rounded = np.all(np.isclose(asked, projected, rtol=1e-5, atol=1e-6), axis=1)
    return list(np.where(rounded[:, None], asked, projected))


def checkpoint_shapes(problem) -> dict:
    """The arrays of a CMA-ES run's checkpoint and their shapes (pycma's state: any)."""
    return dict(best_theta=(len(problem.tuned.names),), es=None)


def run_cmaes(problem, out, resume=False, progress=True, on_step=None) -> Result:
    from cma.evolution_strategy import InjectionWarning  # pycma: see `_strategy`

    job = problem.job
    ev = problem.evaluator("train")
    tuned = problem.tuned
    theta0 = tuned.init_theta()
    saved = _checkpoint.load(out, job, "cmaes", checkpoint_shapes(problem)) if resume else None
    es = None if saved is None else _load_strategy(out, saved[1])  # refused before compiling

    state = dict(step=0, history=[], skipped=[], best=None, best_step=0, elapsed=0.0,
                 variant_steps=0, compile_s=0.0, screen=None, widths=[])  # fmt: skip
    exact0 = initial_scores(ev, theta0, job.cmaes.population, state)  # the generations' kernel
    state["best"] = exact0
    best_theta = np.asarray(theta0)
    clock = Clock(ev)
    mean0 = theta0
    if saved is None and job.cmaes.start == "screen" and job.optimizer.screen > 1:
        starts, scores, state["screen"] = screen(ev, 1, state)
        state["screen"]["elapsed_s"] = clock.tick()
        mean0 = starts[0]
        if scores[0] < state["best"]:
            state["best"], best_theta = float(scores[0]), np.asarray(starts[0])
    if es is None:
        es = _strategy(job, mean0)
    if saved is not None:
        meta, arrays = saved
        state.update({k: meta.get(k, v) for k, v in state.items()})
        best_theta = arrays["best_theta"]
        ev.variant_steps = state["variant_steps"]
        restore_widths(ev, state)
    compile_before = state["compile_s"]  # compile time of the runs before a resume
    clock = Clock(ev, state["elapsed"] + clock.tick())
    gens = job.cmaes.generations
    bar = progress_bar(job, gens, state["step"], progress)
    eps = job.cmaes.factor  # homotopy factor of the model it sees (0: exact)

    every = job.cmaes.gradient_every
    width = job.smoothing.factor(0, 1)  # the smoothed model the injected gradient is of
    for k in range(state["step"], gens):
        injected = None
        if every and k % every == 0:
            injected = _inject_gradient(es, ev, tuned, problem.dtype, width)
        asked = np.asarray(es.ask())
        population = tuned.project(jnp.asarray(asked, problem.dtype))
        values, sites = ev.population(population, eps)
        fitness = ev.objective_of(values)
        finite = np.isfinite(fitness)
        if not finite.all():
            state["skipped"].append(k + 1)
        told = np.where(finite, fitness, np.inf if finite.any() else 0.0)
        # An injected candidate the bounds moved is told as a plain sample: pycma warns.
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", InjectionWarning)
            es.tell(_told_solutions(asked, population), told.tolist())
        i = int(np.argmin(np.where(finite, fitness, np.inf)))
        gen_best = float(fitness[i]) if finite.any() else float("nan")
        if eps == 0 and finite.any() and gen_best < state["best"]:
            state["best"], state["best_step"] = gen_best, k + 1
            best_theta = np.asarray(population[i])
            follow_widths(ev, sites, i, state, k + 1)  # those of the injected gradient
        mean_loss = float(np.mean(fitness[finite])) if finite.any() else float("nan")
        exact = state["best"] if eps == 0 else ""
        row = dict(step=k + 1, loss=gen_best, mean_loss=mean_loss, sigma=float(es.sigma),
                   skipped=int(not finite.all()), exact=exact)  # fmt: skip
        if every:  # where the gradient's candidate ranked in its generation (1: best)
            i = injected
            row["gradient_rank"] = "" if i is None else int(np.sum(told < told[i])) + 1
        if eps > 0 and ((k + 1) % job.optimizer.eval_every == 0 or k + 1 == gens):
            mean = np.asarray(tuned.project(jnp.asarray(es.mean, problem.dtype)))
            exact = float(ev.objective_of(ev.population_values(mean[None], 0.0))[0])
            row["exact"] = exact
            if np.isfinite(exact) and exact < state["best"]:
                state["best"], state["best_step"], best_theta = exact, k + 1, mean
        row.update(variant_steps=ev.variant_steps, elapsed_s=clock.tick(),
                   **tuned.as_dict(tuned.from_theta(np.asarray(best_theta))))  # fmt: skip
        state["history"].append(row)
        state["step"] = k + 1
        if (k + 1) % job.cmaes.checkpoint_every == 0 or k + 1 == gens:
            _checkpoint.save(
                out, job, "cmaes",
                dict(state, elapsed=clock.elapsed, variant_steps=ev.variant_steps,
                 compile_s=compile_before + ev.compile_s),
                best_theta=np.asarray(best_theta), es=_save_strategy(es),
            )  # fmt: skip
        bar.update(1)
        bar.set_postfix(best=f"{state['best']:.4g}", gen=f"{gen_best:.4g}",
                        sigma=f"{float(es.sigma):.3g}")  # fmt: skip
        if on_step is not None:
            on_step(k + 1)
    bar.close()
    return finish("cmaes", ev, clock, state, best_theta, theta0, exact0, compile_before,
                  screen=state["screen"])  # fmt: skip
