"""Is the tuner's gradient informative? Three measures at a point, on the training set:

- the cosine between the gradient the tuner uses (smoothed model, its widths, mode and
  window) and a central finite difference of the *exact* model's training objective, at
  two step sizes in theta (log-gain) units: a gradient worth following points where the
  exact model improves at the scale of a step;
- the chaos test: does a tiny step (``1e-12`` in theta, in float64) move the smoothed loss
  linearly? In a chaotic loop the loss jumps by far more than the slope predicts, and
  gradients of it are noise;
- the smoothing bias: smoothed against exact objective at the same point.
"""

from dataclasses import asdict, dataclass, replace

import jax.numpy as jnp
import numpy as np

STEPS = (0.03, 0.1)  # finite-difference step sizes, theta units
TINY = 1e-12  # the chaos test's step (float64)
MIN_COSINE = 0.3  # below this at either step size the gradient is called uninformative
MAX_NONLINEARITY = 0.1  # |slope over 1e-12 / slope over 1e-9 - 1| of a locally linear loss


@dataclass
class GradientCheck:
    where: str  # "initial", "screened", "result"
    factor: float  # homotopy factor of the widths
    smoothed: float  # the smoothed training objective
    exact: float  # the exact training objective
    bias: float  # (smoothed - exact) / |exact|
    grad: list  # the tuner's gradient
    fd: dict  # step size -> central difference of the exact objective
    cosine: dict  # step size -> cosine(gradient, fd)
    tiny_slope_ratio: float | None  # chaos test: slope over 1e-12 / over 1e-9 (float64)
    linear: bool | None  # the chaos test passed (None: not run)

    @property
    def informative(self) -> bool:
        cos_ok = all(np.isfinite(c) and c >= MIN_COSINE for c in self.cosine.values())
        return cos_ok and self.linear is not False

    def as_dict(self) -> dict:
        """As JSON keeps it (step sizes as strings), so that a check is the same record in
        a run, in its checkpoint and in a resumed run's report."""
        d = dict(asdict(self), informative=self.informative)
        for k in ("fd", "cosine"):
            d[k] = {f"{h:g}": v for h, v in d[k].items()}
        return d


def _cosine(a, b) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    n = np.linalg.norm(a) * np.linalg.norm(b)
    return float(a @ b / n) if n > 0 and np.isfinite(n) else float("nan")


def exact_differences(ev, theta, steps=STEPS, pad_to: int = 0) -> dict:
    """Central differences of the exact training objective along each theta axis, one
    batched exact-model call for all of them (padded to ``pad_to`` candidates, so that it
    reuses the screen's compiled kernel)."""
    theta = np.asarray(theta, float)
    d = theta.size
    rows = [theta + s * h * np.eye(d)[i] for h in steps for s in (1, -1) for i in range(d)]
    thetas = np.asarray(rows)
    n = len(thetas)
    if pad_to > n:
        thetas = np.vstack([thetas, np.repeat(theta[None], pad_to - n, axis=0)])
    obj = ev.objective_of(ev.population_values(thetas, 0.0))[:n]
    out = {}
    for k, h in enumerate(steps):
        plus, minus = obj[2 * d * k : 2 * d * k + d], obj[2 * d * k + d : 2 * d * (k + 1)]
        out[h] = ((plus - minus) / (2 * h)).tolist()
    return out


def chaos_ratio(ev64, theta, factor, grad) -> float:
    """The smoothed loss's slope over a ``TINY`` two-sided step along the gradient,
    divided by its slope over a step a thousand times longer (float64 evaluator
    ``ev64``). About 1 where the loss is locally linear; far from 1 where a tiny change
    of the gains moves the chaotic loop onto another trajectory."""
    g = np.asarray(grad, float)
    norm = np.linalg.norm(g)
    if not np.isfinite(norm) or norm == 0:
        return float("nan")
    u, theta = g / norm, np.asarray(theta, float)
    steps = (TINY, 1e3 * TINY)
    thetas = np.stack([theta + s * h * u for h in steps for s in (1, -1)])
    lo = ev64.objective_of(ev64.population_values(thetas, factor))
    tiny, longer = ((lo[2 * k] - lo[2 * k + 1]) / (2 * h) for k, h in enumerate(steps))
    return float(tiny / longer) if longer != 0 else float("inf")


def float64_twin(problem, ev):
    """An evaluator of the same training set in float64, with ``ev``'s scales and widths
    (for the chaos test: a 1e-12 step is below float32's resolution); ``None`` where JAX
    runs without float64 (the test is then not run)."""
    import jax

    from ._problem import prepare

    if not jax.config.jax_enable_x64:
        return None
    if ev.dtype == jnp.float64:
        return ev
    twin = prepare(replace(problem.job, dtype="float64")).evaluator("train")
    twin.scales = [jnp.asarray(s, jnp.float64) for s in ev.scales]
    twin.widths = ev.widths
    return twin


def check_gradient(ev, theta, factor, where="", ev64=None, pad_to=0) -> GradientCheck:
    """The three measures at ``theta`` (see the module docstring); ``ev64``: a float64
    twin of ``ev`` for the chaos test (`float64_twin`; ``None`` skips it)."""
    smoothed, grad = ev.value_and_grad(theta, factor)
    exact = float(ev.objective_of(ev.population_values(np.asarray(theta)[None], 0.0))[0])
    fd = exact_differences(ev, theta, pad_to=pad_to)
    ratio = None if ev64 is None else chaos_ratio(ev64, theta, factor, grad)
    linear = None if ratio is None else bool(abs(ratio - 1.0) <= MAX_NONLINEARITY)
    return GradientCheck(
        where=where, factor=float(factor), smoothed=float(smoothed), exact=exact,
        bias=float((smoothed - exact) / abs(exact)) if exact else float("nan"),
        grad=np.asarray(grad, float).tolist(), fd={h: v for h, v in fd.items()},
        cosine={h: _cosine(grad, v) for h, v in fd.items()},
        tiny_slope_ratio=ratio, linear=linear,
    )  # fmt: skip


def describe_dict(d: dict) -> str:
    """`describe` of a check stored as a dict (report.json)."""
    c = GradientCheck(**{k: v for k, v in d.items() if k != "informative"})
    c.cosine = {float(h): v for h, v in c.cosine.items()}
    c.fd = {float(h): v for h, v in c.fd.items()}
    return describe(c)


def describe(check: GradientCheck) -> str:
    """One line for the console and the report."""
    cos = ", ".join(f"{c:+.2f} (h={h:g})" for h, c in check.cosine.items())
    chaos = "not run"
    if check.linear is not None:
        word = "linear" if check.linear else "NOT linear"
        chaos = f"{word} (slope ratio {check.tiny_slope_ratio:.3g})"
    verdict = "informative" if check.informative else "UNINFORMATIVE"
    return (
        f"{check.where}: cosine with exact-model FD {cos}; 1e-12 step {chaos}; "
        f"smoothing bias {100 * check.bias:+.1f}% -> {verdict}"
    )
