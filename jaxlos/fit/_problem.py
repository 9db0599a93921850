"""The fit's residual and its Levenberg-Marquardt solve.

Formulation (docs/logs.md, "How the fit works"; benchmarks/README.md has the measurements
that chose it): the logged q-axis current is replayed into the mechanics alone, so the
gimbal sees the logged motor torque and no controller runs. The closed sliding-mode loop
is chaotic at the sampling scale, so its simulated trajectory cannot be matched sample by
sample to a log; open loop, the mechanics are a smooth, nearly linear map from the
parameters to the rate. The simulated gyro rate is compared with the logged one at every
sample. The rate is restarted at the start of each window (multiple shooting: each
window's initial joint rate is fitted with the rest), so errors in the replayed torque
cannot build up over the whole log.

The residual runs the same `_plant.mechanics` as the simulator, on the same `Params`
pytree, so any parameter of the mechanics (inertia, friction, loads, unbalance) is
fitted through its config key without code of its own here.
"""

import dataclasses
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from .. import _plant
from .._config import ConfigError
from .._loop import loop_params
from . import _params
from ._log import DEG, Log


@dataclass(frozen=True)
class Data:
    """The log as the residual reads it (SI units), one row per log sample."""

    t: np.ndarray
    iq: np.ndarray  # A
    gyro: np.ndarray  # deg/s (the residual's unit)
    base: np.ndarray | None  # (n, 3) rad/s, or None: the config's base motion
    starts: np.ndarray  # sample index where each window starts
    substeps: int  # RK4 steps per log sample


REQUIRED = ("gyro_deg_s", "iq_a")


def data_from_log(log: Log, params, decimation: int, window_s: float) -> Data:
    """The residual's inputs (the log checked against the scenario first)."""
    if params.sim.mode != "pitch" or log.axis != "pitch":
        raise ConfigError(
            log.source, "axis",
            "a pitch-axis log fitted to a config in pitch mode (sim.mode = 'pitch'): the fit "
            "replays one axis' current, and the yaw joint follows the config's prescribed rate",
            f"axis {log.axis!r}, mode {params.sim.mode!r}",
        )  # fmt: skip
    n = len(log)
    per = max(1, int(round(window_s / log.dt))) if window_s > 0 else n
    if per < 10:
        raise ConfigError("--window-s", "window_s", f"at least 10 log samples "
                          f"({10 * log.dt:g} s) or 0 (one window)", window_s)  # fmt: skip
    starts = np.arange(0, n - 1, per)
    if len(starts) > 1 and n - 1 - starts[-1] < per // 2:  # a short tail joins the window before
        starts = starts[:-1]
    c = log.columns
    base = None
    if all(k in c for k in ("base_p_deg_s", "base_q_deg_s", "base_r_deg_s")):
        base = np.stack([c[k] for k in ("base_p_deg_s", "base_q_deg_s", "base_r_deg_s")], 1) / DEG
    substeps = decimation  # one RK4 step per rate period: the mechanics alone are smooth
    return Data(log.t, c["iq_a"], c["gyro_deg_s"], base, starts, substeps)


def _exogenous(params, t, base_now, base_slope):
    exo = _plant.exogenous(params, t)
    if base_now is None:
        return exo
    return dataclasses.replace(
        exo, base_rate=tuple(base_now[j] for j in range(3)),
        base_acc=tuple(base_slope[j] for j in range(3)),
    )  # fmt: skip


def inputs(data: Data) -> dict:
    """The arrays `replay` scans over: passed in as arguments, not closed over, so that
    the compiled code holds no copy of the log (constant-folded, a closed-over log made
    each trace slower to compile)."""
    n = len(data.t)
    reset = np.full(n, -1)
    reset[data.starts] = np.arange(len(data.starts))
    base = data.base if data.base is not None else np.zeros((n, 3))
    nxt = lambda a: np.concatenate([a[1:], a[-1:]])  # noqa: E731
    return dict(t=data.t, iq0=data.iq, iq1=nxt(data.iq), b0=base, b1=nxt(base), reset=reset)


def replay(params, data: Data, rate0, xs: dict):
    """Simulated gyro rate (deg/s) at every log sample: the mechanics driven by the logged
    current (linear between samples), the rate set to ``rate0[w]`` (joint rate, deg/s) at
    window ``w``'s first sample. The rate is sampled before the step, as the loop's gyro.
    ``xs``: `inputs` of ``data``."""
    params = loop_params(params)
    h = float(data.t[1] - data.t[0]) / data.substeps
    has_base = data.base is not None
    xs = (xs["t"], xs["iq0"], xs["iq1"], xs["b0"], xs["b1"], xs["reset"])
    rate0 = rate0 / DEG

    def sample(carry, x):
        angle, rate = carry
        t, iq0, iq1, b0, b1, r = x
        rate = jnp.where(r >= 0, rate0[jnp.maximum(r, 0)], rate)
        diq, db = (iq1 - iq0) / (h * data.substeps), (b1 - b0) / (h * data.substeps)

        def f(tau, s):
            iq = iq0 + diq * tau
            xx = _plant.PlantState((s[0],), (s[1],), (0.0,), (iq,))
            exo = _exogenous(params, t + tau, (b0 + db * tau) if has_base else None, db)
            acc, kin = _plant.mechanics(params, xx, exo)
            return jnp.stack([s[1], acc[0]]), kin

        # RK4 written as one loop over its stages, so the mechanics appear once in the
        # compiled body (four inlined stages quadrupled the fit's compile time).
        def stage(j, c):
            s0, k, total, measured = c
            n, i = j // 4, j % 4
            frac = jnp.where(i == 0, 0.0, jnp.where(i == 3, 1.0, 0.5))
            k, kin = f(n * h + frac * h, s0 + (frac * h) * k)
            measured = jnp.where(j == 0, kin.rate("pitch") * DEG, measured)
            total = total + jnp.where((i == 0) | (i == 3), 1.0, 2.0) * k
            last = i == 3
            s0 = jnp.where(last, s0 + (h / 6.0) * total, s0)
            total = jnp.where(last, jnp.zeros_like(total), total)
            k = jnp.where(last, jnp.zeros_like(k), k)
            return s0, k, total, measured

        s = jnp.stack([angle, rate])
        z2 = jnp.zeros_like(s)
        s, _, _, measured = jax.lax.fori_loop(
            0, 4 * data.substeps, stage, (s, z2, z2, jnp.zeros_like(rate))
        )
        return (s[0], s[1]), measured

    dtype = jnp.result_type(params.sim.dt)
    z = jnp.zeros((), dtype)
    _, out = jax.lax.scan(sample, (z, z), xs)
    return out


@dataclass(frozen=True)
class Problem:
    params: object  # the config's Params
    fitted: tuple  # FitParam
    maps: tuple  # LeafMap
    data: Data

    @property
    def n_windows(self):
        return len(self.data.starts)

    def split(self, y):
        p = len(self.fitted)
        return _params.to_values(self.fitted, y[:p]), y[p:]

    def arrays(self) -> dict:
        """The log's arrays, the argument ``xs`` of `simulate` and `residual`."""
        return dict(inputs(self.data), gyro=self.data.gyro)

    def simulate(self, y, xs):
        values, rate0 = self.split(y)
        p = _params.apply(self.params, self.fitted, self.maps, values)
        return replay(p, self.data, rate0, xs)

    def residual(self, y, xs):
        return self.simulate(y, xs) - xs["gyro"]

    def residual_jac(self, y, xs):
        """The residual and its Jacobian, one forward pass with all tangents vmapped."""
        f = lambda u: self.residual(u, xs)  # noqa: E731
        r, cols = jax.vmap(lambda e: jax.jvp(f, (y,), (e,)), out_axes=(None, 1))(
            jnp.eye(y.shape[0], dtype=y.dtype)
        )
        return r, cols

    def solver_residual(self):
        """`residual` as the solver sees it: its linearization is the stored Jacobian of
        `residual_jac`. Measured: the solver's own linearization of the scan (jvps
        through its stored intermediates) took 2.3 s per Levenberg-Marquardt step against
        0.2 s for this Jacobian."""

        @jax.custom_jvp
        def res(y, xs):
            return self.residual(y, xs)

        @res.defjvp
        def _(primals, tangents):
            y, xs = primals
            r, jac = self.residual_jac(y, xs)
            return r, jac @ tangents[0]

        return res

    def start(self, values):
        """The coordinates of ``values`` with each window's rate at its logged gyro rate."""
        z = _params.to_coords(self.fitted, values)
        return np.concatenate([z, self.data.gyro[self.data.starts]])


def solve(problem: Problem, starts, max_steps=100, rtol=None, atol=None, logs=None):
    """Levenberg-Marquardt (optimistix) from each row of ``starts`` (coordinates), all in
    one vmapped call, the Jacobian by forward mode; the Jacobian at each solution comes
    out of the same compiled call. ``logs``: `Problem.arrays` of one log per start
    (leading axis; logs of the same length, times and windows), else the problem's own
    log for every start. Tolerances: 1e-8 in float64, 1e-5 in float32. Returns ``(y,
    residual, steps, ok, jac)`` per start."""
    import optimistix as optx

    # Tolerances the precision can reach (float32 stops short of 1e-8 and would report
    # every start unconverged).
    tol = 1e-8 if jnp.result_type(float) == jnp.float64 else 1e-5
    solver = optx.LevenbergMarquardt(rtol=rtol or tol, atol=atol or tol)
    fn = problem.solver_residual()

    def one(y0, xs):
        sol = optx.least_squares(
            fn, solver, y0, args=xs, max_steps=max_steps, throw=False, options={"jac": "fwd"}
        )
        r, jac = problem.residual_jac(sol.value, xs)
        ok = sol.result == optx.RESULTS.successful
        return sol.value, r, sol.stats["num_steps"], ok, jac

    xs = problem.arrays() if logs is None else logs
    run = jax.jit(jax.vmap(one, in_axes=(0, None if logs is None else 0)))
    return run(jnp.asarray(starts), jax.tree_util.tree_map(jnp.asarray, xs))
