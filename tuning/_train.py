"""Gradient tuning: optax (clipped Adam with a learning-rate schedule) on the smoothed
objective, per-site widths scaled by a homotopy factor over the run, gains kept in bounds
by projection.

The smoothed model is only a surrogate: every ``eval_every`` steps the gains are scored on
the exact model (every width 0) over the training set, and the result is the best-scoring
iterate (``select = "best_exact"``). A step whose loss or gradient is not finite is
skipped (no update) and reported, never returned.
"""

import time
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np
import optax

from . import _checkpoint, _scenarios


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
    return float(ev.objective_of(values)[0])


def exact_objective(ev, theta) -> float:
    return float(ev.objective_of(ev.population_values(np.asarray(theta)[None], 0.0))[0])


def screen(ev, job, tuned):
    """Score ``optimizer.screen`` gain vectors on the exact model in one batched call (the
    initial gains and log-uniform draws within the bounds); ``(best theta, its objective,
    summary)``. The landscape is not convex (at Table I's gains Cases 1-2 improve with a
    larger k1, while the better basin lies at a far smaller one): gradient descent
    refines the best screened point."""
    n = job.optimizer.screen
    lower, upper = tuned.bounds()
    rng = np.random.default_rng([job.train.seed, 0x5C2EE1])
    thetas = np.vstack([tuned.init_theta(), rng.uniform(lower, upper, (n - 1, tuned.size))])
    scores = ev.objective_of(ev.population_values(thetas, 0.0))
    scores = np.where(np.isfinite(scores), scores, np.inf)
    i = int(np.argmin(scores))
    summary = dict(candidates=n, best=float(scores[i]), initial=float(scores[0]),
                   best_gains=tuned.as_dict(tuned.from_theta(thetas[i])))  # fmt: skip
    return thetas[i], float(scores[i]), summary


def run_grad(job, problem, out, resume=False, progress=True, on_step=None) -> Result:
    """Gradient tuning of ``problem``; checkpoints in ``out``; ``on_step(step)`` is called
    after each step (tests use it to interrupt a run)."""
    ev = problem.evaluator("train")
    tuned = problem.tuned
    dtype = problem.dtype
    opt, lr_schedule = make_optimizer(job)
    theta0 = tuned.init_theta()
    saved = _checkpoint.load(out, job, "grad") if resume else None  # before any compile

    exact0 = initial_scores(ev, theta0)
    theta = jnp.asarray(theta0, dtype)
    opt_state = opt.init(theta)
    key = jax.random.key(job.train.seed)
    state = dict(step=0, history=[], skipped=[], best=exact0, best_step=0, elapsed=0.0,
                 variant_steps=0, compile_s=0.0, screen=None, restarts=[])  # fmt: skip
    best_theta = np.asarray(theta0)
    if saved is not None:
        meta, arrays = saved
        state.update({k: meta.get(k, v) for k, v in state.items()})
        theta = jnp.asarray(arrays["theta"], dtype)
        best_theta = arrays["best_theta"]
        opt_state = _checkpoint.restore_tree("opt", opt_state, arrays)
        key = _checkpoint.restore_tree("key", key, arrays)
    ev.variant_steps = state["variant_steps"]
    compile_before = state["compile_s"]  # compile time of the runs before a resume
    clock = Clock(ev, state["elapsed"])
    if saved is None and job.optimizer.screen > 1:
        start, exact, state["screen"] = screen(ev, job, tuned)
        state["screen"]["elapsed_s"] = clock.tick()
        theta, opt_state = jnp.asarray(start, dtype), opt.init(jnp.asarray(start, dtype))
        if exact < state["best"]:
            state["best"], best_theta = exact, np.asarray(start)
    steps = job.optimizer.steps
    bar = _bar(job, steps, state["step"], progress)

    def checkpoint():
        _checkpoint.save(
            out, job, "grad",
            dict(state, elapsed=clock.elapsed, variant_steps=ev.variant_steps,
                 compile_s=compile_before + ev.compile_s),
            theta=np.asarray(theta), best_theta=np.asarray(best_theta),
            **_checkpoint.tree_arrays("opt", opt_state), **_checkpoint.tree_arrays("key", key),
        )  # fmt: skip

    for k in range(state["step"], steps):
        factor = job.smoothing.factor(k, steps)
        last_restart = state["restarts"][-1] if state["restarts"] else 0
        seeds = None
        if job.train.resample_seeds:
            key, sub = jax.random.split(key)
            seeds = _new_seeds(sub, problem.train)
        loss, grad = _value_and_grad(ev, problem.train, theta, factor, seeds)
        grad_norm = float(np.linalg.norm(grad))
        finite = np.isfinite(loss) and np.all(np.isfinite(grad))
        if finite:
            updates, opt_state = opt.update(jnp.asarray(grad, dtype), opt_state, theta)
            theta = tuned.project(optax.apply_updates(theta, updates))
        else:
            state["skipped"].append(k + 1)
        row = dict(step=k + 1, loss=loss, grad_norm=grad_norm, factor=factor,
                   lr=float(lr_schedule(k - last_restart)), skipped=int(not finite),
                   dropped=getattr(ev, "dropped", 0), exact="")  # fmt: skip
        if (k + 1) % job.optimizer.eval_every == 0 or k + 1 == steps:
            exact = exact_objective(ev, theta)
            row["exact"] = exact
            if np.isfinite(exact) and (exact < state["best"] or job.optimizer.select == "last"):
                state["best"], state["best_step"] = exact, k + 1
                best_theta = np.asarray(theta)
            elif job.optimizer.select != "last":
                # Worse than the best exact-model point so far: the smoothed model's
                # gradients are only locally informative (the loop is close to chaotic),
                # so the run goes back there with the optimizer restarted (fresh moments,
                # schedule from the top: a warm restart). Measured on the default job:
                # held-out 1.439 -> 1.354 on one device, 1.826 -> 1.605 on two.
                theta = jnp.asarray(best_theta, dtype)
                opt_state = opt.init(theta)
                state["restarts"].append(k + 1)
        row.update(variant_steps=ev.variant_steps, elapsed_s=clock.tick(),
                   **tuned.as_dict(tuned.from_theta(np.asarray(theta))))  # fmt: skip
        state["history"].append(row)
        state["step"] = k + 1
        if (k + 1) % job.optimizer.checkpoint_every == 0 or k + 1 == steps:
            checkpoint()
        bar.update(1)
        bar.set_postfix(loss=f"{loss:.4g}", grad=f"{grad_norm:.3g}", factor=f"{factor:.2g}",
                        exact=f"{state['best']:.4g}", skipped=len(state["skipped"]))  # fmt: skip
        if on_step is not None:
            on_step(k + 1)
    bar.close()
    return finish("grad", ev, clock, state, best_theta, theta0, exact0, compile_before,
                  screen=state["screen"], restarts=state["restarts"])  # fmt: skip


def _value_and_grad(ev, vset, theta, factor, seeds):
    if seeds is None:
        return ev.value_and_grad(theta, factor)
    original = ev.vset
    try:
        groups = tuple(_scenarios.with_seeds(g, s) for g, s in zip(vset.groups, seeds))
        ev.vset = _replace_groups(vset, groups)
        return ev.value_and_grad(theta, factor)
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
