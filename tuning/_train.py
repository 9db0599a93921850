"""Gradient tuning: optax (clipped Adam with a learning-rate schedule) on the smoothed
objective, per-site widths scaled by a homotopy factor over the run, gains kept in bounds
by projection.

The smoothed model is only a surrogate: every ``eval_every`` steps the gains are scored on
the exact model (every width 0) over the training set, and the result is the best-scoring
iterate (``select = "best_exact"``). A step whose loss or gradient is not finite is
skipped (no update) and reported, never returned.
"""

import time
import warnings
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np
import optax

from . import _checkpoint, _scenarios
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


def make_optimizer(job) -> optax.GradientTransformation:
    o = job.optimizer
    if o.schedule == "constant":
        lr = optax.constant_schedule(o.learning_rate)
    elif o.schedule == "cosine":
        lr = optax.cosine_decay_schedule(o.learning_rate, o.steps, alpha=o.final_lr_fraction)
    else:
        lr = optax.exponential_decay(o.learning_rate, o.steps, o.final_lr_fraction)
    base = {"adam": optax.adam, "adamw": optax.adamw, "sgd": optax.sgd}[o.name](lr)
    return optax.chain(optax.clip_by_global_norm(o.clip_norm), base), lr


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


def initial_scores(ev, theta0):
    """Exact-model values at the initial gains: they fix the objective's scales and the
    smoothing widths (each site's steady RMS, per scenario)."""
    values = ev.population_values(theta0[None], 0.0)
    ev.set_scales_from([v[0] for v in values])
    ev.set_widths_from([v[0] for v in ev.last_sites])
    objective = float(ev.objective_of(values)[0])
    if not np.isfinite(objective):
        refuse_diverged_start(ev, values, objective)  # before the loop, with the cause
    return objective


def exact_objective(ev, theta) -> float:
    return float(ev.objective_of(ev.population_values(np.asarray(theta)[None], 0.0))[0])


def screen(ev, job, tuned, keep: int = 1):
    """Score ``optimizer.screen`` gain vectors on the exact model in one batched call (the
    initial gains and log-uniform draws within the bounds); ``(the best ``keep`` thetas,
    their objectives, summary)``. The landscape is not convex (at Table I's gains Cases
    1-2 improve with a larger k1, while the better basin lies at a far smaller one):
    gradient descent refines the best screened points."""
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


def zeroth_order(ev, job, thetas, key, pairs: int, sigma: float):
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
    obj = ev.objective_of(ev.population_values(padded, 0.0))[:n]
    plus = obj[: K * 2 * pairs].reshape(K, 2 * pairs)[:, :pairs]
    minus = obj[: K * 2 * pairs].reshape(K, 2 * pairs)[:, pairs:]
    diff = np.where(np.isfinite(plus - minus), plus - minus, 0.0)
    samples = (diff / (2 * sigma))[..., None] * u  # (K, pairs, d)
    variances = np.sum(np.var(samples, axis=1, ddof=1), axis=-1) / pairs
    return obj[K * 2 * pairs :], samples.mean(axis=1), variances


def alpha_order(ev, job, thetas, factor, key, pairs: int, sigma: float):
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
    losses, g1 = ev.values_and_grads(thetas, factor)
    var1 = ev.variances
    _, g0, var0 = zeroth_order(ev, job, np.asarray(thetas, float), key, pairs, sigma)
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


def checkpoint_shapes(job, problem) -> dict:
    """The arrays of a gradient run's checkpoint and their shapes (traced, not compiled)."""
    K, d = job.optimizer.starts, len(problem.tuned.names)
    opt, _ = make_optimizer(job)
    thetas = jax.ShapeDtypeStruct((K, d), problem.dtype)
    return dict(
        thetas=(K, d), best_theta=(d,), chain_best_theta=(K, d),
        **_checkpoint.tree_shapes("opt", jax.eval_shape(jax.vmap(opt.init), thetas)),
        **_checkpoint.tree_shapes("key", jax.eval_shape(jax.random.key, 0)),
    )  # fmt: skip


def run_grad(job, problem, out, resume=False, progress=True, on_step=None,
             check_chaos=False) -> Result:  # fmt: skip
    """Gradient tuning of ``problem`` with ``optimizer.starts`` Adam chains side by side;
    checkpoints in ``out``; ``on_step(step)`` is called after each step (tests use it to
    interrupt a run). At the start the gradient is checked against finite differences
    of the exact model (`tuning._check`); where it is uninformative the run warns and
    steps along zeroth-order estimates of the exact objective instead. ``check_chaos``
    adds the float64 chaos test to the checks (one more compile)."""
    ev = problem.evaluator("train")
    tuned = problem.tuned
    dtype = problem.dtype
    opt, lr_schedule = make_optimizer(job)
    K = job.optimizer.starts
    theta0 = tuned.init_theta()
    saved = _checkpoint.load(out, job, "grad", checkpoint_shapes(job, problem)) if resume else None

    exact0 = initial_scores(ev, theta0)
    thetas = jnp.asarray(np.repeat(theta0[None], K, axis=0), dtype)
    opt_state = jax.vmap(opt.init)(thetas)
    key = jax.random.key(job.train.seed)
    state = dict(step=0, history=[], skipped=[], best=exact0, best_step=0, elapsed=0.0,
                 variant_steps=0, compile_s=0.0, screen=None, restarts=[], checks=[],
                 estimator="first", chain_best=[exact0] * K)  # fmt: skip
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
    ev.variant_steps = state["variant_steps"]
    compile_before = state["compile_s"]  # compile time of the runs before a resume
    clock = Clock(ev, state["elapsed"])
    if saved is None:
        if job.optimizer.screen > 1:
            starts, scores, state["screen"] = screen(ev, job, tuned, K)
            state["screen"]["elapsed_s"] = clock.tick()
            if len(starts) < K:  # fewer candidates than chains: repeat the best
                starts = np.vstack([starts, np.repeat(starts[:1], K - len(starts), axis=0)])
                scores = np.concatenate([scores, np.repeat(scores[:1], K - len(scores))])
            thetas = jnp.asarray(starts, dtype)
            opt_state = jax.vmap(opt.init)(thetas)
            chain_best_theta, state["chain_best"] = np.asarray(starts), scores.tolist()
            if scores[0] < state["best"]:
                state["best"], best_theta = float(scores[0]), np.asarray(starts[0])
        state["estimator"] = _choose_estimator(job, problem, ev, np.asarray(thetas[0]), state,
                                               check_chaos)  # fmt: skip
    steps = job.optimizer.steps
    bar = _bar(job, steps, state["step"], progress)

    def checkpoint():
        _checkpoint.save(
            out, job, "grad",
            dict(state, elapsed=clock.elapsed, variant_steps=ev.variant_steps,
                 compile_s=compile_before + ev.compile_s),
            thetas=np.asarray(thetas), best_theta=np.asarray(best_theta),
            chain_best_theta=np.asarray(chain_best_theta),
            **_checkpoint.tree_arrays("opt", opt_state), **_checkpoint.tree_arrays("key", key),
        )  # fmt: skip

    update = jax.vmap(opt.update)
    for k in range(state["step"], steps):
        factor = job.smoothing.factor(k, steps)
        last_restart = state["restarts"][-1][0] if state["restarts"] else 0
        seeds = None
        key, sub, zkey = jax.random.split(key, 3)
        if job.train.resample_seeds:
            seeds = _new_seeds(sub, problem.train)
        alphas = None
        if state["estimator"] == "zeroth":
            losses, grads, _ = _with_seeds(ev, problem.train, seeds, zeroth_order, ev, job,
                                           np.asarray(thetas, float), zkey, ZEROTH_PAIRS,
                                           ZEROTH_SIGMA)  # fmt: skip
        elif state["estimator"] == "alpha":
            losses, grads, alphas = _with_seeds(ev, problem.train, seeds, alpha_order, ev, job,
                                                thetas, factor, zkey, ZEROTH_PAIRS,
                                                ZEROTH_SIGMA)  # fmt: skip
        elif K == 1:
            loss, grad = _with_seeds(ev, problem.train, seeds, ev.value_and_grad, thetas[0],
                                     factor)  # fmt: skip
            losses, grads = np.asarray([loss]), np.asarray(grad)[None]
        else:
            losses, grads = _with_seeds(ev, problem.train, seeds, ev.values_and_grads, thetas,
                                        factor)  # fmt: skip
        finite = np.isfinite(losses) & np.all(np.isfinite(grads), axis=1)
        safe = jnp.asarray(np.where(finite[:, None], grads, 0.0), dtype)
        updates, new_state = update(safe, opt_state, thetas)
        moved = tuned.project(optax.apply_updates(thetas, updates))
        thetas = _where_chains(finite, moved, thetas)  # a non-finite chain does not move
        opt_state = _where_chains(finite, new_state, opt_state)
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
            exact = ev.objective_of(ev.population_values(np.asarray(thetas), 0.0))
            exact = np.where(np.isfinite(exact), exact, np.inf)
            row["exact"] = float(exact.min())
            lead = int(np.argmin(exact))  # the row's gains: this chain's, after any restart
            last = job.optimizer.select == "last"
            if last or exact.min() < state["best"]:
                state["best"], state["best_step"] = float(exact.min()), k + 1
                best_theta = np.asarray(thetas[int(np.argmin(exact))])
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


ZEROTH_PAIRS = 6  # antithetic directions per zeroth-order estimate
ZEROTH_SIGMA = 0.05  # their length, theta (log-gain) units


def _record_check(problem, ev, theta, factor, where, state, check_chaos, pad):
    from . import _check

    ev64 = _check.float64_twin(problem, ev) if check_chaos else None
    c = _check.check_gradient(ev, theta, factor, where, ev64=ev64, pad_to=pad)
    state["checks"].append(c.as_dict())
    return c


def _choose_estimator(job, problem, ev, theta, state, check_chaos) -> str:
    """Check the gradient at the start (the initial gains and the screened point) and
    pick what the run steps along: the tuner's gradient where it is informative, else
    zeroth-order estimates of the exact objective (with a warning)."""
    from . import _check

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


def _where_chains(mask, new, old):
    """Per chain (the leading axis of every leaf), ``new`` where ``mask`` else ``old``."""
    mask = jnp.asarray(mask)
    return jax.tree_util.tree_map(
        lambda n, o: jnp.where(mask.reshape((-1,) + (1,) * (n.ndim - 1)), n, o), new, old
    )


def _with_seeds(ev, vset, seeds, fn, *args):
    """``fn(*args)`` with the training set's gyro-noise seeds replaced by ``seeds``."""
    if seeds is None:
        return fn(*args)
    original = ev.vset
    try:
        groups = tuple(_scenarios.with_seeds(g, s) for g, s in zip(vset.groups, seeds))
        ev.vset = _replace_groups(vset, groups)
        return fn(*args)
    finally:
        ev.vset = original


def _replace_groups(vset, groups):
    from dataclasses import replace

    return replace(vset, groups=groups)


def _new_seeds(key, vset) -> list:
    """Fresh gyro-noise seeds per variant (for groups with noise)."""
    out = []
    for i, g in enumerate(vset.groups):
        seeds = jax.random.randint(jax.random.fold_in(key, i), (g.size,), 0, 2**31 - 1)
        out.append(np.asarray(seeds))
    return out


def _bar(job, total, initial, progress):
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=initial, desc=f"tune {job.name}", unit="step",
                disable=not progress, dynamic_ncols=True)  # fmt: skip
