"""Gradient tuning: optax (clipped Adam with a learning-rate schedule) on the smoothed
objective, per-site widths scaled by a homotopy factor over the run, gains kept in bounds
by projection.

The smoothed model is only a surrogate: every ``eval_every`` steps the gains are scored on
the exact model (every width 0) over the training set, and the result is the best-scoring
iterate (``select = "best_exact"``). A step whose loss or gradient is not finite is
skipped (no update) and reported, never returned.
"""

import warnings
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np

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
    import optax


def make_optimizer(job) -> "optax.GradientTransformation":
    import optax  # here: slow to load, and each command start imports this module

    o = job.optimizer
    if o.schedule == "constant":
        lr = optax.constant_schedule(o.learning_rate)
    elif o.schedule == "cosine":
        lr = optax.cosine_decay_schedule(o.learning_rate, o.steps, alpha=o.final_lr_fraction)
    else:
        lr = optax.exponential_decay(o.learning_rate, o.steps, o.final_lr_fraction)
    base = {"adam": optax.adam, "adamw": optax.adamw, "sgd": optax.sgd}[o.name](lr)
    return optax.chain(optax.clip_by_global_norm(o.clip_norm), base), lr


def zeroth_order(ev, job, thetas, key, pairs: int, sigma: float, seeds=None):
    """Gaussian-smoothing estimates of the exact objective's gradient at each of
    ``thetas`` ``(K, d)``: ``mean_i (L(t + s u_i) - L(t - s u_i)) / (2 s) u_i`` over
    ``pairs`` antithetic directions, all in one exact-model call (padded to the screen's
    size, so that it reuses the screen's compiled kernel). ``(losses (K,), grads (K, d),
    variances (K,))``, a variance the trace of the mean's over the pairs."""
    K, d = thetas.shape
    u = np.asarray(jax.random.normal(key, (K, pairs, d)), float)
    cand = np.concatenate([thetas[:, None] + sigma * u, thetas[:, None] - sigma * u], axis=1)
    cand = np.vstack([cand.reshape(-1, d), thetas])
    n = len(cand)
    size = max(n, job.optimizer.screen)
    padded = np.vstack([cand, np.repeat(thetas[:1], size - n, axis=0)])
    obj = ev.objective_of(ev.population_values(padded, 0.0, **_given(seeds)))[:n]
    plus = obj[: K * 2 * pairs].reshape(K, 2 * pairs)[:, :pairs]
    minus = obj[: K * 2 * pairs].reshape(K, 2 * pairs)[:, pairs:]
    diff = np.where(np.isfinite(plus - minus), plus - minus, 0.0)
    samples = (diff / (2 * sigma))[..., None] * u  # (K, pairs, d)
    variances = np.sum(np.var(samples, axis=1, ddof=1), axis=-1) / pairs
    return obj[K * 2 * pairs :], samples.mean(axis=1), variances


def alpha_order(ev, job, thetas, factor, key, pairs: int, sigma: float, seeds=None):
    """The alpha-order estimate of Suh et al. (2022, "Do differentiable simulators give
    better policy gradients?"): ``alpha g1 + (1 - alpha) g0`` per chain, with ``g1`` the
    smoothed model's gradient and ``g0`` the zeroth-order estimate of the exact objective
    (`zeroth_order`). ``alpha`` minimises the mix's variance, ``var0 / (var0 + var1)`` (the
    variants and the pairs taken as independent draws), capped where ``g1`` is biased: the
    part of ``|g1 - g0|`` beyond two standard deviations of ``g0`` is taken as ``g1``'s
    bias, and the mix's, ``alpha`` times that, must stay below ``gamma |g1|``
    (``gradient.alpha_gamma``). Suh et al. add ``g0``'s confidence radius to the bias
    instead; with a few pairs that radius exceeds ``|g1|`` and leaves zeroth order alone.
    ``(losses (K,), grads (K, d), alphas (K,))``."""
    losses, g1 = ev.values_and_grads(thetas, factor, **_given(seeds))
    var1 = ev.variances
    _, g0, var0 = zeroth_order(ev, job, np.asarray(thetas, float), key, pairs, sigma, seeds)
    alphas = np.zeros(len(g1))
    for k in range(len(g1)):
        if not (np.all(np.isfinite(g1[k])) and np.isfinite(var1[k])):
            continue  # no first-order estimate: zeroth-order alone
        alpha = var0[k] / (var0[k] + var1[k]) if var0[k] + var1[k] > 0 else 1.0
        bias = np.linalg.norm(g1[k] - g0[k]) - 2 * np.sqrt(var0[k])
        if bias > 0:
            alpha = min(alpha, job.gradient.alpha_gamma * np.linalg.norm(g1[k]) / bias)
        alphas[k] = alpha
    g1 = np.where(np.isfinite(g1), g1, 0.0)
    return losses, alphas[:, None] * g1 + (1 - alphas[:, None]) * g0, alphas


def checkpoint_shapes(problem) -> dict:
    """The arrays of a gradient run's checkpoint and their shapes (traced, not compiled)."""
    job = problem.job
    K, d = job.optimizer.starts, len(problem.tuned.names)
    opt, _ = make_optimizer(job)
    thetas = jax.ShapeDtypeStruct((K, d), problem.dtype)
    return dict(
        thetas=(K, d), best_theta=(d,), chain_best_theta=(K, d),
        **_checkpoint.tree_shapes("opt", jax.eval_shape(jax.vmap(opt.init), thetas)),
        **_checkpoint.tree_shapes("key", jax.eval_shape(jax.random.key, 0)),
    )  # fmt: skip


def run_grad(problem, out, resume=False, progress=True, on_step=None,
             check_chaos=False) -> Result:  # fmt: skip
    """Gradient tuning of ``problem`` with ``optimizer.starts`` Adam chains side by side;
    checkpoints in ``out``; ``on_step(step)`` is called after each step (tests use it to
    interrupt a run). At the start the gradient is checked against finite differences
    of the exact model (`tuning._check`); where it is uninformative the run warns and
    steps along zeroth-order estimates of the exact objective instead. ``check_chaos``
    adds the float64 chaos test to the checks (one more compile)."""
    job = problem.job
    ev = problem.evaluator("train")
    tuned = problem.tuned
    dtype = problem.dtype
    opt, lr_schedule = make_optimizer(job)
    K = job.optimizer.starts
    theta0 = tuned.init_theta()
    saved = _checkpoint.load(out, job, "grad", checkpoint_shapes(problem)) if resume else None

    state = dict(step=0, history=[], skipped=[], best=None, best_step=0, elapsed=0.0,
                 variant_steps=0, compile_s=0.0, screen=None, restarts=[], checks=[],
                 estimator="first", chain_best=None, widths=[])  # fmt: skip
    exact0 = initial_scores(ev, theta0, job.optimizer.screen, state)  # the screen's kernel
    state.update(best=exact0, chain_best=[exact0] * K)
    thetas = jnp.asarray(np.repeat(theta0[None], K, axis=0), dtype)
    opt_state = jax.vmap(opt.init)(thetas)
    key = jax.random.key(job.train.seed)
    best_theta = np.asarray(theta0)
    chain_best_theta = np.repeat(theta0[None], K, axis=0)
    if saved is not None:
        meta, arrays = saved
        state.update({k: meta.get(k, v) for k, v in state.items()})
        thetas = jnp.asarray(arrays["thetas"], dtype)
        best_theta = arrays["best_theta"]
        chain_best_theta = arrays["chain_best_theta"]
        opt_state = _checkpoint.restore_tree("opt", opt_state, arrays)
        key = _checkpoint.restore_tree("key", key, arrays)
        restore_widths(ev, state)
    ev.variant_steps = state["variant_steps"]
    compile_before = state["compile_s"]  # compile time of the runs before a resume
    clock = Clock(ev, state["elapsed"])
    if saved is None:
        if job.optimizer.screen > 1:
            starts, scores, state["screen"] = screen(ev, K, state)
            state["screen"]["elapsed_s"] = clock.tick()
            if len(starts) < K:  # fewer candidates than chains: repeat the best
                starts = np.vstack([starts, np.repeat(starts[:1], K - len(starts), axis=0)])
                scores = np.concatenate([scores, np.repeat(scores[:1], K - len(scores))])
            thetas = jnp.asarray(starts, dtype)
            opt_state = jax.vmap(opt.init)(thetas)
            chain_best_theta, state["chain_best"] = np.asarray(starts), scores.tolist()
            if scores[0] < state["best"]:
                state["best"], best_theta = float(scores[0]), np.asarray(starts[0])
        state["estimator"] = _choose_estimator(problem, ev, np.asarray(thetas[0]), state,
                                               check_chaos)  # fmt: skip
    steps = job.optimizer.steps
    bar = progress_bar(job, steps, state["step"], progress)

    def checkpoint():
        _checkpoint.save(
            out, job, "grad",
            dict(state, elapsed=clock.elapsed, variant_steps=ev.variant_steps,
                 compile_s=compile_before + ev.compile_s),
            thetas=np.asarray(thetas), best_theta=np.asarray(best_theta),
            chain_best_theta=np.asarray(chain_best_theta),
            **_checkpoint.tree_arrays("opt", opt_state), **_checkpoint.tree_arrays("key", key),
        )  # fmt: skip

    optimizer_step = _optimizer_step(opt, tuned)
    for k in range(state["step"], steps):
        factor = job.smoothing.factor(k, steps)
        last_restart = state["restarts"][-1][0] if state["restarts"] else 0
        seeds = None
        key, sub, zkey = jax.random.split(key, 3)
        if job.train.resample_seeds:
            seeds = _new_seeds(sub, problem.train)
        alphas = None
        if state["estimator"] == "zeroth":
            losses, grads, _ = zeroth_order(ev, job, np.asarray(thetas, float), zkey,
                                            ZEROTH_PAIRS, ZEROTH_SIGMA, seeds)  # fmt: skip
        elif state["estimator"] == "alpha":
            losses, grads, alphas = alpha_order(ev, job, thetas, factor, zkey, ZEROTH_PAIRS,
                                                ZEROTH_SIGMA, seeds)  # fmt: skip
        elif K == 1:
            loss, grad = ev.value_and_grad(thetas[0], factor, **_given(seeds))
            losses, grads = np.asarray([loss]), np.asarray(grad)[None]
        else:
            losses, grads = ev.values_and_grads(thetas, factor, **_given(seeds))
        finite = np.isfinite(losses) & np.all(np.isfinite(grads), axis=1)
        safe = jnp.asarray(np.where(finite[:, None], grads, 0.0), dtype)
        thetas, opt_state = optimizer_step(safe, opt_state, thetas, finite)
        if not finite.all():
            state["skipped"].append(k + 1)
        lead = int(np.argmin(np.where(np.isfinite(losses), losses, np.inf)))
        row = dict(step=k + 1, loss=float(losses[lead]), factor=factor,
                   grad_norm=float(np.linalg.norm(grads[lead])),
                   lr=float(lr_schedule(k - last_restart)), skipped=int((~finite).sum()),
                   dropped=getattr(ev, "dropped", 0), exact="")  # fmt: skip
        if alphas is not None:
            row["alpha"] = float(alphas[lead])
        if (k + 1) % job.optimizer.eval_every == 0 or k + 1 == steps:
            values, sites = ev.population(np.asarray(thetas), 0.0)
            exact = ev.objective_of(values)
            exact = np.where(np.isfinite(exact), exact, np.inf)
            row["exact"] = float(exact.min())
            lead = int(np.argmin(exact))  # the row's gains: this chain's, after any restart
            last = job.optimizer.select == "last"
            if last or exact.min() < state["best"]:
                state["best"], state["best_step"] = float(exact.min()), k + 1
                best_theta = np.asarray(thetas[lead])
                follow_widths(ev, sites, lead, state, k + 1)  # the next steps' widths
            better = exact < np.asarray(state["chain_best"])
            for c in np.flatnonzero(better | last):
                state["chain_best"][c] = float(exact[c])
                chain_best_theta[c] = np.asarray(thetas[c])
            back = ~(better | last)
            if back.any():
                # Worse than the chain's best exact-model point so far: the smoothed
                # model's gradients are only locally informative, so the chain goes back
                # there with its optimizer restarted (a warm restart).
                thetas = _where_chains(back, jnp.asarray(chain_best_theta, dtype), thetas)
                opt_state = _where_chains(back, jax.vmap(opt.init)(thetas), opt_state)
                state["restarts"].append([k + 1, np.flatnonzero(back).tolist()])
        row.update(variant_steps=ev.variant_steps, elapsed_s=clock.tick(),
                   **tuned.as_dict(tuned.from_theta(np.asarray(thetas[lead]))))  # fmt: skip
        if k + 1 == _mid_eval(job) and state["estimator"] != "zeroth":
            counted = ev.variant_steps
            with clock.paused():  # it informs the report only: not the run's cost
                _record_check(problem, ev, best_theta, job.smoothing.factor(k + 1, steps),
                              "mid", state, check_chaos, pad=job.optimizer.screen)  # fmt: skip
            ev.variant_steps = counted
        state["history"].append(row)
        state["step"] = k + 1
        if (k + 1) % job.optimizer.checkpoint_every == 0 or k + 1 == steps:
            checkpoint()
        bar.update(1)
        bar.set_postfix(loss=f"{row['loss']:.4g}", grad=f"{row['grad_norm']:.3g}",
                        factor=f"{factor:.2g}", exact=f"{state['best']:.4g}",
                        skipped=len(state["skipped"]))  # fmt: skip
        if on_step is not None:
            on_step(k + 1)
    bar.close()
    result = finish("grad", ev, clock, state, best_theta, theta0, exact0, compile_before,
                    screen=state["screen"], restarts=state["restarts"], checks=state["checks"],
                    estimator=state["estimator"])  # fmt: skip
    if state["estimator"] != "zeroth" and steps:  # after the clock: not optimisation time
        factor = job.smoothing.factor(steps - 1, steps)
        _record_check(problem, ev, best_theta, factor, "result", state, check_chaos,
                      pad=job.optimizer.screen)  # fmt: skip
        result.checks = state["checks"]
    return result


def _mid_eval(job) -> int:
    """The step of the exact-model evaluation halfway through the run (its mid check),
    0 where none lies strictly between the start and the last step."""
    every, steps = job.optimizer.eval_every, job.optimizer.steps
    k = -(-steps // (2 * every)) * every  # the first evaluation at or after half-way
    return k if 0 < k < steps else 0


ZEROTH_PAIRS = 6  # antithetic directions per zeroth-order estimate
ZEROTH_SIGMA = 0.05  # their length, theta (log-gain) units


def _record_check(problem, ev, theta, factor, where, state, check_chaos, pad):
    from . import _check

    ev64 = _check.float64_twin(problem, ev) if check_chaos else None
    c = _check.check_gradient(ev, theta, factor, where, ev64=ev64, pad_to=pad)
    state["checks"].append(c.as_dict())
    return c


def _choose_estimator(problem, ev, theta, state, check_chaos) -> str:
    """Check the gradient at the start (the initial gains and the screened point) and
    pick what the run steps along: the tuner's gradient where it is informative, else
    zeroth-order estimates of the exact objective (with a warning)."""
    from . import _check

    job = problem.job
    factor = job.smoothing.factor(0, max(job.optimizer.steps, 1))
    pad = job.optimizer.screen
    # The initial gains' check only informs (--check-gradient); the start's decides.
    where = (["initial"] if check_chaos or not state["screen"] else []) + (
        ["screened"] if state["screen"] else [])  # fmt: skip
    points = {"initial": problem.tuned.init_theta(), "screened": theta}
    checks = [_record_check(problem, ev, points[w], factor, w, state, check_chaos, pad)
              for w in where]  # fmt: skip
    start = checks[-1]
    if job.gradient.estimator != "auto":
        return job.gradient.estimator
    if start.informative:
        return "first"
    warnings.warn(
        f"tune {job.name}: the gradient is uninformative at the start "
        f"({_check.describe(start)}); stepping along zeroth-order estimates of the exact "
        f"objective ({ZEROTH_PAIRS} antithetic pairs, sigma {ZEROTH_SIGMA}) instead",
        UninformativeGradient, stacklevel=2,
    )  # fmt: skip
    return "zeroth"


class UninformativeGradient(UserWarning):
    """The tuner's gradient does not point where the exact model improves."""


def _optimizer_step(opt, tuned):
    """Every chain's optimizer step, projected into the bounds, jitted whole: run op by op,
    its few dozen small operations would each compile on the run's first step."""

    import optax

    def step(grads, opt_state, thetas, finite):
        updates, new_state = jax.vmap(opt.update)(grads, opt_state, thetas)
        moved = tuned.project(optax.apply_updates(thetas, updates))
        # a chain with a non-finite loss or gradient does not move
        return _where_chains(finite, moved, thetas), _where_chains(finite, new_state, opt_state)

    return jax.jit(step)


def _where_chains(mask, new, old):
    """Per chain (the leading axis of every leaf), ``new`` where ``mask`` else ``old``."""
    mask = jnp.asarray(mask)
    return jax.tree_util.tree_map(
        lambda n, o: jnp.where(mask.reshape((-1,) + (1,) * (n.ndim - 1)), n, o), new, old
    )


def _given(seeds) -> dict:
    """``seeds=seeds`` for the evaluator where a step draws new noise seeds."""
    return {} if seeds is None else {"seeds": seeds}


def _new_seeds(key, vset) -> list:
    """Fresh gyro-noise seeds per variant (for groups with noise)."""
    out = []
    for i, g in enumerate(vset.groups):
        seeds = jax.random.randint(jax.random.fold_in(key, i), (g.size,), 0, 2**31 - 1)
        out.append(np.asarray(seeds))
    return out
