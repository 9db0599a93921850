"""Derivative-free baseline: CMA-ES (evosax) on the same objective and sets.

CMA-ES needs no gradient, so by default it scores candidates on the exact model
(``[cmaes] eps = 0``). A generation is one compiled call over (population x variants);
candidates outside the bounds are projected onto them before they are scored and told.
Same checkpoints, resume, history and cost accounting as the gradient method.
"""

import jax
import jax.numpy as jnp
import numpy as np

from . import _checkpoint
from ._train import Clock, Result, _bar, finish, initial_scores


def _allow_rank_promotion():
    """evosax broadcasts ranks implicitly; allow it inside its calls only (a scoped
    setting: the caller's global jax config is left alone)."""
    return jax.numpy_rank_promotion("allow")


def _strategy(job, d):
    from evosax.algorithms import CMA_ES  # imported here: only this method needs evosax

    es = CMA_ES(population_size=job.cmaes.population, solution=jnp.zeros((d,)))
    params = es.default_params.replace(std_init=jnp.asarray(job.cmaes.sigma_init))
    return es, params


def run_cmaes(job, problem, out, resume=False, progress=True, on_step=None) -> Result:
    ev = problem.evaluator("train")
    tuned = problem.tuned
    theta0 = tuned.init_theta()
    saved = _checkpoint.load(out, job, "cmaes") if resume else None
    es, es_params = _strategy(job, tuned.size)

    exact0 = initial_scores(ev, theta0)
    key = jax.random.key(job.train.seed)
    key, k_init = jax.random.split(key)
    with _allow_rank_promotion():
        es_state = es.init(k_init, jnp.asarray(theta0), es_params)
    state = dict(step=0, history=[], skipped=[], best=exact0, best_step=0, elapsed=0.0,
                 variant_steps=0, compile_s=0.0)  # fmt: skip
    best_theta = np.asarray(theta0)
    if saved is not None:
        meta, arrays = saved
        state.update({k: meta.get(k, v) for k, v in state.items()})
        best_theta = arrays["best_theta"]
        es_state = _checkpoint.restore_tree("es", es_state, arrays)
        key = _checkpoint.restore_tree("key", key, arrays)
    ev.variant_steps = state["variant_steps"]
    compile_before = state["compile_s"]  # compile time of the runs before a resume
    clock = Clock(ev, state["elapsed"])
    gens = job.cmaes.generations
    bar = _bar(job, gens, state["step"], progress)
    eps = job.cmaes.eps

    for k in range(state["step"], gens):
        key, k_ask, k_tell = jax.random.split(key, 3)
        with _allow_rank_promotion():
            population, es_state = es.ask(k_ask, es_state, es_params)
        population = tuned.project(jnp.asarray(population, problem.dtype))
        fitness = ev.objective_of(ev.population_values(population, eps=eps))
        finite = np.isfinite(fitness)
        if not finite.all():
            state["skipped"].append(k + 1)
        told = np.where(finite, fitness, np.inf if finite.any() else 0.0)
        with _allow_rank_promotion():
            es_state, _ = es.tell(k_tell, population, jnp.asarray(told), es_state, es_params)
        i = int(np.argmin(np.where(finite, fitness, np.inf)))
        gen_best = float(fitness[i]) if finite.any() else float("nan")
        if eps == 0 and finite.any() and gen_best < state["best"]:
            state["best"], state["best_step"] = gen_best, k + 1
            best_theta = np.asarray(population[i])
        mean_loss = float(np.mean(fitness[finite])) if finite.any() else float("nan")
        exact = state["best"] if eps == 0 else ""
        row = dict(step=k + 1, loss=gen_best, mean_loss=mean_loss, sigma=float(es_state.std),
                   skipped=int(not finite.all()), exact=exact)  # fmt: skip
        if eps > 0 and ((k + 1) % job.optimizer.eval_every == 0 or k + 1 == gens):
            mean = np.asarray(tuned.project(jnp.asarray(es_state.mean, problem.dtype)))
            exact = float(ev.objective_of(ev.population_values(mean[None], eps=0.0))[0])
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
                best_theta=np.asarray(best_theta), **_checkpoint.tree_arrays("es", es_state),
                **_checkpoint.tree_arrays("key", key),
            )  # fmt: skip
        bar.update(1)
        bar.set_postfix(best=f"{state['best']:.4g}", gen=f"{gen_best:.4g}",
                        sigma=f"{float(es_state.std):.3g}")  # fmt: skip
        if on_step is not None:
            on_step(k + 1)
    bar.close()
    return finish("cmaes", ev, clock, state, best_theta, theta0, exact0, compile_before)
