"""Objective values and gradients over scenario groups, chunked to a memory budget.

The compiled kernels work on the raw objective metrics of each variant, ``(A, T)`` per
variant (axes x terms); scales, weights and the robust aggregate are applied outside
them, so one compile serves every scale and aggregate, and changing the gains, eps or
the noise seeds never recompiles.

- forward mode (default): ``jax.jvp`` with one tangent per tuned gain, the (variant x
  tangent) pairs flattened into one vmapped batch; memory does not grow with the horizon.
- reverse mode: ``jax.grad`` through `jax.checkpoint`-ed blocks of the scan.

Each kernel is compiled once per group and chunk size; the chunk size is the largest
whose compiled footprint (XLA's memory analysis) fits ``memory_budget_mb``.
"""

import time
from dataclasses import dataclass, replace
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from jaxlos import SITE_METRICS, SITES, map_variants, simulate
from jaxlos.internal import chunk_size, split_chunks

from . import _frequency
from ._objective import objective_and_cotangent, objective_batch


def with_widths(params, widths: dict):
    """``params`` (one variant or a batch) with smoothing widths ``site -> width`` (a
    number or one per variant); sites not named keep theirs. 0 everywhere: exact."""
    old = params.smoothing
    dtype = old.sliding.dtype
    values = {k: jnp.broadcast_to(jnp.asarray(v, dtype), jnp.shape(getattr(old, k)))
              for k, v in widths.items()}  # fmt: skip
    return replace(params, smoothing=replace(old, **values))


@jax.jit
def _take_rows(tree, rows):
    return jax.tree_util.tree_map(lambda x: x[rows], tree)


def exact(params):
    """``params`` with every smoothing width 0: the exact model."""
    return with_widths(params, dict.fromkeys(SITES, 0.0))


@dataclass(frozen=True)
class Static:
    """Everything structural a kernel depends on (hashable, static under jit)."""

    tuned: object  # TunedGains
    metrics: tuple  # metric name per term
    axes: tuple
    window: int = 0
    checkpoint: bool = False
    probe: object = None  # a frequency term's `_frequency.ProbeTerm`: its gain, not metrics


def _terms(theta, p1, static: Static):
    """Raw objective metrics ``(A, T)`` of one variant at gains ``theta`` (the variant's
    own smoothing widths, ``p1.smoothing``, apply)."""
    p = static.tuned.apply(p1, theta)
    if static.probe is not None:
        return _frequency.term_values(p, static, theta.dtype)
    sites = any(name in SITE_METRICS for name in static.metrics)
    m = simulate(p, window=static.window, checkpoint=static.checkpoint, sites=sites).metrics
    dtype = theta.dtype
    return jnp.stack(
        [jnp.stack([m[a][name].astype(dtype) for name in static.metrics]) for a in static.axes]
    )


def _forward_rows(thetas, params, static: Static):
    """Values ``(B, A, T)`` and Jacobian ``(B, A, T, d)`` by flattened jvps, one gain vector
    per variant (``thetas`` ``(B, d)``), so that several Adam chains share one batch."""
    B, d = thetas.shape
    rep = jax.tree_util.tree_map(lambda x: jnp.repeat(x, d, axis=0), params)
    tangents = jnp.tile(jnp.eye(d, dtype=thetas.dtype), (B, 1))

    def one(triple):
        th, p1, v = triple
        return jax.jvp(lambda x: _terms(x, p1, static), (th,), (v,))

    values, jac = map_variants(one, (jnp.repeat(thetas, d, axis=0), rep, tangents))
    values = values.reshape((B, d) + values.shape[1:])[:, 0]
    jac = jac.reshape((B, d) + jac.shape[1:])
    return values, jnp.moveaxis(jac, 1, -1)


def _reverse(theta, params, cotangent, static: Static):
    """Values ``(B, A, T)`` and ``d/dtheta sum(cotangent * values)``."""

    def total(th):
        values = map_variants(lambda p1: _terms(th, p1, static), params)
        return jnp.sum(cotangent * values), values

    (_, values), grad = jax.value_and_grad(total, has_aux=True)(theta)
    return values, grad


def _population(thetas, params, static: Static):
    """Values ``(P, B, A, T)`` for ``P`` gain vectors.

    The (candidate x variant) pairs are one flat vmapped batch: nesting two vmaps (one
    batched only in the gains) made XLA's CPU compile of the 2 kHz loop take 9 minutes and
    7 GB at P = 12 (10 s flat).
    """
    P = thetas.shape[0]
    B = jax.tree_util.tree_leaves(params)[0].shape[0]
    rep = jax.tree_util.tree_map(lambda x: jnp.tile(x, (P,) + (1,) * (x.ndim - 1)), params)
    pairs = (jnp.repeat(thetas, B, axis=0), rep)
    flat = map_variants(lambda pair: _terms(pair[0], pair[1], static), pairs)
    return flat.reshape((P, B) + flat.shape[1:])


class Evaluator:
    """Compiled kernels for one variant set, with the objective assembled per group.

    Smoothing is data: in a call, every variant's widths are its scenario's unit widths
    (``widths``: each site's steady RMS on the exact model, `widths_from`, or the job's
    ``[smoothing] widths``) times the homotopy factor (0 for the exact model). The
    objective's ``scales`` (`scales_from`) and the ``widths`` are what the run gives the
    evaluator (`tuning._runner.initial_scores`); the population kernel returns the site
    RMS metrics with the values (`population`), so one exact-model call gives both.
    ``seeds`` (one array per group) replace the gyro-noise seeds for one call.
    ``compile_s`` accumulates compile time (reported apart); ``variant_steps`` counts
    current-loop periods simulated (each jvp lane, each checkpoint recomputation counts).
    """

    def __init__(self, job, vset, tuned, axes, dtype, scales=None, widths=None):
        self.job, self.vset, self.tuned, self.axes = job, vset, tuned, tuple(axes)
        self.dtype = dtype
        self.metrics = tuple(t.metric for t in job.objective.terms)
        self.weights = jnp.asarray([t.weight for t in job.objective.terms], dtype)
        self.scales = scales  # per group: (B, A, T)
        self.widths = widths  # per group: site -> (B,) unit widths (factor 1)
        self.budget = job.gradient.memory_budget_mb * 2**20
        self.compile_s = 0.0
        self.variant_steps = 0
        self.dropped = 0  # variants left out of the last robust gradient (non-finite)
        self.variances = None  # per chain: variance of the last forward-mode gradients
        self.memory = {}  # (kind, group) -> bytes of the compiled kernel's footprint
        self._cache = {}

    def static(self, kind: str, group) -> Static:
        metrics, axes, probe = self.metrics, self.axes, group.probe
        if probe is not None:  # a frequency term: one value, on the axes its config has
            metrics, axes = (_frequency.METRIC,), group.params.axes
        if kind == "forward":
            return Static(self.tuned, metrics, axes, group.window, probe=probe)
        if kind == "reverse":
            return Static(self.tuned, metrics, axes, group.window, True, probe=probe)
        return Static(self.tuned, metrics + SITE_METRICS, axes, probe=probe)

    def term_weights(self, gi):
        """Group ``gi``'s per-term weights (a frequency term's weight is its group's)."""
        if self.vset.groups[gi].probe is not None:
            return jnp.ones((1,), self.dtype)
        return self.weights

    def _given_scales(self, gi) -> list:
        """Per term of group ``gi``: the job's scale, or None (the initial gains' mean)."""
        group = self.vset.groups[gi]
        if group.probe is not None:
            return [next(f.scale for f in self.job.frequency if f.name == group.members[0])]
        return [t.scale for t in self.job.objective.terms]

    def smoothed(self, gi, factor, seeds=None):
        """Group ``gi``'s batch at homotopy ``factor`` (0: the exact model), with the
        gyro-noise seeds ``seeds[gi]`` where given."""
        params = self.vset.groups[gi].params
        if seeds is not None:
            sim = params.sim
            params = replace(params, sim=replace(sim, seed=jnp.asarray(seeds[gi], sim.seed.dtype)))
        if factor == 0:
            return exact(params)
        if self.widths is None:
            raise RuntimeError("smoothing widths not given: widths_from(the exact sites)")
        return with_widths(params, {k: factor * w for k, w in self.widths[gi].items()})

    def widths_from(self, sites: list) -> list:
        """Unit widths per group from site RMS values ``(B, A, S)`` on the exact model:
        per scenario, the RMS over its variants and the objective's axes, times the site's
        ``[smoothing] scale``; or the job's explicit ``[smoothing] widths``."""
        given, scale = self.job.smoothing.widths, self.job.smoothing.scale
        out = []
        for group, v in zip(self.vset.groups, sites):
            v = np.asarray(v, dtype=float)
            w = {k: np.zeros(group.size) for k in SITES}
            for start, stop in group.slices:
                for j, k in enumerate(SITES):
                    if given is not None:
                        w[k][start:stop] = given[k]
                        continue
                    rows = v[start:stop, :, j]
                    rms = float(np.sqrt(np.mean(rows[np.isfinite(rows)] ** 2))) if np.isfinite(
                        rows).any() else 0.0  # fmt: skip
                    w[k][start:stop] = scale[k] * rms
            out.append(w)
        return out

    def widths_of(self, by_scenario: dict) -> list:
        """Unit widths per group from ``scenario -> site -> width`` (`widths_by_scenario`)."""
        out = []
        for group in self.vset.groups:
            w = {k: np.zeros(group.size) for k in SITES}
            for name, (start, stop) in zip(group.scenarios, group.slices):
                for k in SITES:
                    w[k][start:stop] = by_scenario[name][k]
            out.append(w)
        return out

    def widths_by_scenario(self) -> dict:
        """``scenario -> site -> unit width`` (the widths this evaluator smooths with)."""
        out = {}
        for group, w in zip(self.vset.groups, self.widths or ()):
            for name, (start, _) in zip(group.scenarios, group.slices):
                out[name] = {k: float(w[k][start]) for k in SITES}
        return out

    # -- compiled kernels, chunked ------------------------------------------------------

    def _kernel(self, kind, gi, make_args, n_rows, extra=()):
        """``(compiled, chunk)`` for group ``gi``: the largest balanced chunk
        (`jaxlos.internal.chunk_size`) whose compiled footprint fits the budget."""
        key = (kind, gi, extra)
        if key in self._cache:
            return self._cache[key]
        fn = {"forward": _forward_rows, "reverse": _reverse, "population": _population}[kind]
        static = self.static(kind, self.vset.groups[gi])
        chunk = n_rows
        while True:
            compiled, seconds = _compile(fn, static, make_args(chunk))
            self.compile_s += seconds
            need = _footprint(compiled)
            if need is None or need <= self.budget or chunk == 1:
                break
            chunk = min(chunk - 1, chunk_size(n_rows, max(1, int(chunk * self.budget / need))))
        self.memory[(kind, gi)] = need
        self._cache[key] = (compiled, chunk)
        return compiled, chunk

    def _chunks(self, gi, chunk):
        B = self.vset.groups[gi].size
        for c in split_chunks(B, chunk):
            rows = np.minimum(np.arange(c.lo, c.lo + c.size), B - 1)  # pad with the last row
            yield rows, c.hi - c.lo

    @staticmethod
    def _rows(tree, rows):
        """The rows ``rows`` of every leaf: the tree itself where they are all of them,
        in order, else one jitted gather (a params batch has about 200 leaves, and
        indexing each apart costs more than a generation's simulation)."""
        size = jax.tree_util.tree_leaves(tree)[0].shape[0]
        if len(rows) == size and np.array_equal(rows, np.arange(size)):
            return tree
        return _take_rows(tree, jnp.asarray(rows))

    # -- public ---------------------------------------------------------------------------

    def population(self, thetas, factor=0.0, seeds=None):
        """``(values, sites)`` per group for gain vectors ``thetas`` ``(P, d)``: the raw
        objective values ``(P, B, A, T)`` and the site RMS values ``(P, B, A, S)`` of the
        same runs."""
        thetas = jnp.asarray(thetas, self.dtype)
        out, sites = [], []
        for gi, group in enumerate(self.vset.groups):
            T = 1 if group.probe is not None else len(self.metrics)
            params = self.smoothed(gi, factor, seeds)
            args = lambda c, p=params: (thetas, self._rows(p, np.arange(c)))  # noqa: E731
            compiled, chunk = self._kernel("population", gi, args, group.size, thetas.shape)
            parts = []
            for rows, take in self._chunks(gi, chunk):
                parts.append(compiled(thetas, self._rows(params, rows))[:, :take])
            values = jnp.concatenate(parts, axis=1)
            out.append(values[..., :T])
            sites.append(values[..., T:])
            self.variant_steps += thetas.shape[0] * group.size * group.steps_per_variant
        return out, sites

    def population_values(self, thetas, factor=0.0, seeds=None) -> list:
        """Raw values ``(P, B, A, T)`` per group for gain vectors ``thetas`` ``(P, d)``."""
        return self.population(thetas, factor, seeds)[0]

    def scales_from(self, values: list) -> list:
        """Scales per group from raw values ``(B, A, T)`` at the initial gains: per
        scenario, each term's mean over its variants, or the job's scale."""
        scales = []
        for gi, (group, v) in enumerate(zip(self.vset.groups, values)):
            v = np.asarray(v)
            s = np.ones(v.shape)
            for start, stop in group.slices:
                mean = v[start:stop].mean(axis=0)
                ok = np.isfinite(mean) & (mean > 0)
                s[start:stop] = np.where(ok, mean, 1.0)
            for t, scale in enumerate(self._given_scales(gi)):
                if scale is not None:
                    s[..., t] = scale
            scales.append(jnp.asarray(s, self.dtype))
        return scales

    def objective_of(self, values: list) -> np.ndarray:
        """Objective per candidate from `population_values`' output: ``(P,)``."""
        total = 0.0
        for gi, (group, v, s) in enumerate(zip(self.vset.groups, values, self.scales)):
            total = total + objective_batch(
                v, s, self.term_weights(gi), group.slices, group.weights, self.job.objective
            )
        return np.asarray(total)

    def value_and_grad(self, theta, factor, seeds=None):
        """Smoothed objective and its gradient in theta at homotopy ``factor``.

        Forward mode with ``gradient.robust``: each variant's share of the gradient is
        clipped to ``clip_factor`` times the median share (of the variants that count),
        and a variant whose tangent is not finite is left out (counted in
        ``self.dropped``): one chaotic variant cannot steer the step.
        """
        theta = jnp.asarray(theta, self.dtype)
        if self.job.gradient.mode == "forward":
            losses, grads = self.values_and_grads(theta[None], factor, seeds)
            return float(losses[0]), grads[0]
        loss, grad = 0.0, jnp.zeros_like(theta)
        self.dropped = 0
        for gi in range(len(self.vset.groups)):
            params = self.smoothed(gi, factor, seeds)
            values = self.population_values(theta[None], factor, seeds)[gi][0]
            obj, cot = self._objective_and_cotangent(gi, values)
            loss, grad = loss + obj, grad + self._reverse(gi, theta, params, cot)
        return float(loss), np.asarray(grad)

    def values_and_grads(self, thetas, factor, seeds=None):
        """`value_and_grad` of several gain vectors ``thetas`` ``(K, d)`` (forward mode),
        their lanes in one batch: ``(losses (K,), grads (K, d))``; ``self.dropped``
        counts the variants left out over all of them."""
        if self.job.gradient.mode != "forward":
            raise ValueError("several chains at once need forward mode ([gradient] mode)")
        thetas = jnp.asarray(thetas, self.dtype)
        K, d = thetas.shape
        losses, grads = np.zeros(K), np.zeros((K, d))
        self.dropped = 0
        self.variances = np.zeros(K)
        for gi, group in enumerate(self.vset.groups):
            B = group.size
            params = self.smoothed(gi, factor, seeds)
            tiled = jax.tree_util.tree_map(
                lambda x: jnp.tile(x, (K,) + (1,) * (x.ndim - 1)), params
            )
            rows_theta = jnp.repeat(thetas, B, axis=0)
            args = lambda c, th=rows_theta, p=tiled: (th[:c], self._rows(p, np.arange(c)))  # noqa: E731
            compiled, chunk = self._kernel("forward", gi, args, K * B, (K,))
            vals, jacs = [], []
            for c in split_chunks(K * B, chunk):
                rows = np.minimum(np.arange(c.lo, c.lo + c.size), K * B - 1)
                v, j = compiled(rows_theta[rows], self._rows(tiled, rows))
                vals.append(v[: c.hi - c.lo]), jacs.append(j[: c.hi - c.lo])
            values, jac = jnp.concatenate(vals), jnp.concatenate(jacs)
            self.variant_steps += K * d * B * group.steps_per_variant
            for k in range(K):
                part = slice(k * B, (k + 1) * B)
                obj, g, dropped, shares = self._combine(gi, values[part], jac[part])
                losses[k] += obj
                grads[k] += np.asarray(g)
                self.dropped += dropped
                self.variances[k] += sum_variance(shares)
        return losses, grads

    def _objective_and_cotangent(self, gi, values):
        group = self.vset.groups[gi]
        return objective_and_cotangent(
            values, self.scales[gi], self.term_weights(gi), group.slices, group.weights,
            self.job.objective,
        )  # fmt: skip

    def _combine(self, gi, values, jac):
        """``(objective, gradient, variants dropped, per-variant shares (B, d))`` of group
        ``gi`` from forward-mode values ``(B, A, T)`` and Jacobian ``(B, A, T, d)``."""
        obj, cot = self._objective_and_cotangent(gi, values)
        shares = np.asarray(jnp.einsum("bat,batd->bd", cot, jac), dtype=float)
        if self.job.gradient.robust:
            g, dropped = robust_sum(shares, self.job.gradient.clip_factor)
            return obj, g, dropped, shares
        return obj, shares.sum(axis=0), 0, shares

    def _reverse(self, gi, theta, params, cot):
        group = self.vset.groups[gi]
        args = lambda c: (theta, self._rows(params, np.arange(c)), cot[:c])  # noqa: E731
        compiled, chunk = self._kernel("reverse", gi, args, group.size)
        grad = jnp.zeros_like(theta)
        for rows, take in self._chunks(gi, chunk):
            w = jnp.where((np.arange(chunk) < take)[:, None, None], cot[rows], 0.0)
            # as the kernel was compiled for it (with several devices the cotangent is
            # sharded over them, and an executable refuses another layout)
            w = jax.device_put(w, compiled.input_shardings[0][2])
            grad = grad + compiled(theta, self._rows(params, rows), w)[1]
        self.variant_steps += 2 * group.size * group.steps_per_variant  # forward + recompute
        return grad


def sum_variance(shares: np.ndarray) -> float:
    """Variance (trace) of a gradient that sums per-variant shares ``(B, d)``, the variants
    taken as independent draws: ``B tr Cov(shares)``; non-finite rows left out."""
    rows = shares[np.all(np.isfinite(shares), axis=1)]
    if len(rows) < 2:
        return float("inf")
    return float(len(rows) * np.sum(np.var(rows, axis=0, ddof=1)))


def robust_sum(shares: np.ndarray, clip_factor: float):
    """``(sum, n_dropped)`` of per-variant gradient shares ``(B, d)``: non-finite rows
    dropped, each row's norm clipped to ``clip_factor`` x the median non-zero norm (rows
    the aggregate gives no weight, e.g. outside a CVaR's worst fraction, are zero)."""
    finite = np.all(np.isfinite(shares), axis=1)
    if not finite.any():
        return np.full(shares.shape[1], np.nan), int(shares.shape[0])
    rows = shares[finite]
    norms = np.linalg.norm(rows, axis=1)
    active = norms > 0
    if not active.any():
        return rows.sum(axis=0), int((~finite).sum())
    cap = clip_factor * np.median(norms[active])
    scale = np.minimum(1.0, cap / np.where(active, norms, 1.0))
    return (rows * scale[:, None]).sum(axis=0), int((~finite).sum())


_COMPILED = {}  # (kernel, static, argument signature) -> executable, shared by evaluators


def _compile(fn, static, args):
    """Ahead-of-time compile (to read its memory footprint); ``(executable, seconds)``."""
    leaves, treedef = jax.tree_util.tree_flatten(args)
    signature = (treedef, tuple((jnp.shape(x), jnp.result_type(x)) for x in leaves))
    key = (fn.__name__, static, signature)
    if key in _COMPILED:
        return _COMPILED[key], 0.0
    t0 = time.perf_counter()
    compiled = jax.jit(partial(fn, static=static)).lower(*args).compile()
    _COMPILED[key] = compiled
    return compiled, time.perf_counter() - t0


def _footprint(compiled) -> int | None:
    try:
        m = compiled.memory_analysis()
    except Exception:  # some backends have no memory analysis
        return None
    if m is None:
        return None
    return int(m.temp_size_in_bytes + m.argument_size_in_bytes + m.output_size_in_bytes)
