"""The pitch loop (paper Case 1/2 mode: yaw prescribed) written independently in numpy.

Same equations as jaxlos (the paper's eq. 1-10 with the choices of docs/model.md), written
from the equations rather than from jaxlos' code, for two uses:

- a speed baseline: the loop vectorized over a batch of variants with numpy
  (``backend=NUMPY``), and the same code on Python floats for one variant
  (``backend=PYTHON``), so the benchmark table shows jaxlos against both;
- a cross-check: `compare_with_jaxlos` runs both on a short horizon; a benchmark that
  timed a different loop would be worthless.

Scope: rate controller SOSMC+FTDO (eq. 9-10), STW current loops on id and iq, surface
PMSM with the physical back-EMF sign and circular voltage limit, full-inertia
Newton-Euler pitch row with base motion and prescribed yaw (its acceleration enters),
RK4 over each current-loop period, zero-order hold, no computation delay, gyro noise
(optional for timing: the generators differ), the paper's integral behaviour (no
anti-windup).
Metrics folded in: steady-window sum of squared rate error and the sample count.
"""

import math
from dataclasses import dataclass

import numpy as np

SITES = ("sliding", "ftdo_0", "ftdo_1", "ftdo_2", "stw_d", "stw_q")  # jaxlos.SITES

DEG = math.pi / 180.0


class _Numpy:
    sqrt, sin, cos, abs = np.sqrt, np.sin, np.cos, np.abs

    @staticmethod
    def where(c, a, b):
        return np.where(c, a, b)

    @staticmethod
    def clip(x, lo, hi):
        return np.clip(x, lo, hi)

    @staticmethod
    def sum(x):
        return np.sum(x, axis=-1)


class _Python:
    sqrt, sin, cos, abs = math.sqrt, math.sin, math.cos, abs

    @staticmethod
    def where(c, a, b):
        return a if c else b

    @staticmethod
    def clip(x, lo, hi):
        return min(max(x, lo), hi)

    @staticmethod
    def sum(x):
        return sum(x)


NUMPY, PYTHON = _Numpy(), _Python()


@dataclass
class Signal:
    """const + sum amp_i sin(2 pi f_i t + phase_i) + sum step_j h((t - t0_j) / rise_j),
    h the C1 smoothstep 3s^2 - 2s^3 (docs/model.md, section 8). Arrays: one row per variant."""

    const: object
    sine_amp: tuple = ()
    sine_freq: tuple = ()
    sine_phase: tuple = ()
    step_amp: tuple = ()
    step_t0: tuple = ()
    step_rise: tuple = ()


def _signal(xp, sig: Signal, t):
    """Value, first and second time derivative at t."""
    v, dv, ddv = sig.const, 0.0, 0.0
    for a, f, ph in zip(sig.sine_amp, sig.sine_freq, sig.sine_phase):
        w = 2.0 * math.pi * f
        v = v + a * xp.sin(w * t + ph)
        dv = dv + a * w * xp.cos(w * t + ph)
        ddv = ddv - a * w * w * xp.sin(w * t + ph)
    for a, t0, rise in zip(sig.step_amp, sig.step_t0, sig.step_rise):
        s = xp.clip((t - t0) / rise, 0.0, 1.0)
        inside = (t > t0) & (t < t0 + rise) if xp is NUMPY else (t0 < t < t0 + rise)
        v = v + a * s * s * (3.0 - 2.0 * s)
        dv = dv + xp.where(inside, a * 6.0 * s * (1.0 - s) / rise, 0.0)
        ddv = ddv + xp.where(inside, a * (6.0 - 12.0 * s) / (rise * rise), 0.0)
    return v, dv, ddv


def _signal_integral(xp, sig: Signal, t):
    """Integral from 0 to t (t0 >= 0)."""
    out = sig.const * t
    for a, f, ph in zip(sig.sine_amp, sig.sine_freq, sig.sine_phase):
        w = 2.0 * math.pi * f
        safe_w = xp.where(w > 0, w, 1.0)
        out = out + xp.where(
            w > 0, a * (xp.cos(ph) - xp.cos(w * t + ph)) / safe_w, a * xp.sin(ph) * t
        )
    for a, t0, rise in zip(sig.step_amp, sig.step_t0, sig.step_rise):
        s = xp.clip((t - t0) / rise, 0.0, 1.0)
        after = t - t0 - rise
        out = out + a * (rise * s**3 * (1.0 - 0.5 * s) + xp.where(after > 0, after, 0.0))
    return out


def _spow(xp, x, a, eps):
    """sign(x) |x|^a, smoothed: x (x^2 + eps^2)^((a - 1)/2); 0 at x = eps = 0."""
    r2 = x * x + eps * eps
    safe = xp.where(r2 > 0, r2, 1.0)
    return xp.where(r2 > 0, x * safe ** (0.5 * (a - 1.0)), 0.0)


@dataclass
class Case:
    """Everything the pitch loop needs (floats, or arrays of one value per variant)."""

    J_A: object  # 3x3 nested lists of floats/arrays: the true (perturbed) inertia
    J_AN_yy: object  # the controller's nominal pitch inertia
    friction: object
    Rs: object
    L: object
    n_p: object
    phi: object
    Udc: object
    iq_max: object
    k1: object
    k2: object
    L_obs: object
    lam: tuple
    stw_k1: object
    stw_k2: object
    eps: dict  # site -> smoothing width (jaxlos.SITES)
    reference: Signal
    load: Signal
    base: tuple  # (p, q, r) Signals, rad/s
    yaw_rate: Signal  # prescribed yaw joint rate, rad/s
    dt: float
    n_current: int
    steady_start: float


def _pitch_derivative(xp, c: Case, t, state, u_d, u_q):
    """d/dt of (v2, dv2, i_d, i_q): Newton-Euler pitch row, eq. (1)-(5), and eq. (6)-(8)."""
    v2, w2, i_d, i_q = state
    v1 = _signal_integral(xp, c.yaw_rate, t)
    dv1, ddv1, _ = _signal(xp, c.yaw_rate, t)
    (p, dp, _), (q, dq, _), (r, dr, _) = (_signal(xp, s, t) for s in c.base)
    c1, s1, c2, s2 = xp.cos(v1), xp.sin(v1), xp.cos(v2), xp.sin(v2)
    # Omega_K = R_bk(v1) Omega_B + [0, 0, dv1], and its derivative (product rule).
    wk = (c1 * p + s1 * q, -s1 * p + c1 * q, r + dv1)
    dwk = (
        c1 * dp + s1 * dq + dv1 * (-s1 * p + c1 * q),
        -s1 * dp + c1 * dq - dv1 * (c1 * p + s1 * q),
        dr + ddv1,
    )
    # Omega_A = R_ka(v2) Omega_K + [0, dv2, 0]; dOmega_A without the unknown ddv2.
    wa = (c2 * wk[0] - s2 * wk[2], wk[1] + w2, s2 * wk[0] + c2 * wk[2])
    dwa0 = (
        c2 * dwk[0] - s2 * dwk[2] - w2 * (s2 * wk[0] + c2 * wk[2]),
        dwk[1],
        s2 * dwk[0] + c2 * dwk[2] + w2 * (c2 * wk[0] - s2 * wk[2]),
    )
    J = c.J_A
    h = [J[i][0] * wa[0] + J[i][1] * wa[1] + J[i][2] * wa[2] for i in range(3)]
    # Pitch row of J dOmega + Omega x J Omega = net torque; solve for ddv2.
    rest = J[1][0] * dwa0[0] + J[1][1] * dwa0[1] + J[1][2] * dwa0[2] + (wa[2] * h[0] - wa[0] * h[2])
    load, _, _ = _signal(xp, c.load, t)
    net = 1.5 * c.n_p * c.phi * i_q - c.friction * w2 - load
    ddv2 = (net - rest) / J[1][1]
    we = c.n_p * w2
    did = (u_d - c.Rs * i_d + c.L * we * i_q) / c.L
    diq = (u_q - c.Rs * i_q - c.L * we * i_d - c.n_p * c.phi * w2) / c.L
    return (w2, ddv2, did, diq), wa[1]


def _rk4(xp, c: Case, t, x, h, u_d, u_q):
    def f(tt, xx):
        return _pitch_derivative(xp, c, tt, xx, u_d, u_q)[0]

    k1 = f(t, x)
    k2 = f(t + 0.5 * h, tuple(a + 0.5 * h * b for a, b in zip(x, k1)))
    k3 = f(t + 0.5 * h, tuple(a + 0.5 * h * b for a, b in zip(x, k2)))
    k4 = f(t + h, tuple(a + h * b for a, b in zip(x, k3)))
    return tuple(
        a + h / 6.0 * (b1 + 2.0 * b2 + 2.0 * b3 + b4)
        for a, b1, b2, b3, b4 in zip(x, k1, k2, k3, k4)
    )


def _stw(xp, c: Case, v, i_ref, i, eps):
    """Super-twisting current loop: u = Rs i + L (k1 |e|^1/2 sign e + v), v' = k2 sign e."""
    e = i_ref - i
    u = c.Rs * i + c.L * (c.stw_k1 * _spow(xp, e, 0.5, eps) + v)
    return u, v + c.dt * c.stw_k2 * _spow(xp, e, 0.0, eps)


def simulate(c: Case, n_rate: int, backend=NUMPY, zeros=0.0, keep_rates=False, gyro_std=0.0):
    """Run ``n_rate`` rate-loop periods. ``zeros``: a zero of the batch's shape.

    ``gyro_std`` (rad/s) adds Gaussian gyro noise from numpy's generator (other draws than
    jaxlos', so only for timing). Returns the final state, the steady-window RMS rate
    error (deg/s) and, with ``keep_rates``, the true pitch rate at every rate sample.
    """
    rng = np.random.default_rng(0)
    shape = np.shape(zeros)
    xp = backend
    Ts = c.dt * c.n_current
    a = c.friction / c.J_AN_yy  # nominal model dw/dt = -a w + b iq + d (eq. 8a)
    b = 1.5 * c.n_p * c.phi / c.J_AN_yy
    z = zeros
    x = (z, z, z, z)  # v2, dv2, i_d, i_q
    v_d = v_q = sign_int = z0 = z1 = z2 = z
    primed = False
    e2, n_steady, rates = z, 0, []
    lam0, lam1, lam2 = c.lam
    for k in range(n_rate):
        t = k * Ts
        _, rate = _pitch_derivative(xp, c, t, x, z, z)  # the gyro's rate at the sample
        ref, ref_dot, _ = _signal(xp, c.reference, t)
        err = ref - rate
        if keep_rates:
            rates.append(rate)
        if t >= c.steady_start:
            e2, n_steady = e2 + err * err, n_steady + 1
        meas = rate
        if gyro_std:
            meas = rate + gyro_std * (
                rng.standard_normal(shape) if shape else rng.standard_normal()
            )
        s = ref - meas
        # eq. (9): SOSMC with the FTDO's estimate z1; the sign integral advances first.
        base = ref_dot + a * meas + c.k1 * _spow(xp, s, 0.5, c.eps["sliding"]) - z1
        sign_int = sign_int + Ts * _spow(xp, s, 0.0, c.eps["sliding"])
        cmd = xp.clip((base + c.k2 * sign_int) / b, -c.iq_max, c.iq_max)
        # eq. (10): Levant's differentiator on the measured rate and the applied command.
        z0 = z0 if primed else meas + z
        primed = True
        w0 = -lam0 * c.L_obs ** (1.0 / 3.0) * _spow(xp, z0 - meas, 2.0 / 3.0, c.eps["ftdo_0"]) + z1
        w1 = -lam1 * xp.sqrt(c.L_obs) * _spow(xp, z1 - w0, 0.5, c.eps["ftdo_1"]) + z2
        w2 = -lam2 * c.L_obs * _spow(xp, z2 - w1, 0.0, c.eps["ftdo_2"])
        z0, z1, z2 = z0 + Ts * (w0 - a * meas + b * cmd), z1 + Ts * w1, z2 + Ts * w2
        for j in range(c.n_current):
            u_d, v_d = _stw(xp, c, v_d, 0.0, x[2], c.eps["stw_d"])
            u_q, v_q = _stw(xp, c, v_q, cmd, x[3], c.eps["stw_q"])
            u_max = c.Udc / math.sqrt(3.0)
            mag2 = u_d * u_d + u_q * u_q
            scale = xp.where(
                mag2 > u_max * u_max, u_max / xp.sqrt(xp.where(mag2 > 0, mag2, 1.0)), 1.0
            )
            x = _rk4(xp, c, t + j * c.dt, x, c.dt, u_d * scale, u_q * scale)
    rms = xp.sqrt(e2 / max(n_steady, 1)) / DEG
    return x, rms, rates


def case_from_params(params, index=None):
    """A `Case` from a jaxlos ``Params`` (pitch mode); ``index`` picks one variant of a
    batch (None: the leaves as they are, one value or one per variant)."""
    leaf = (lambda v: np.asarray(v)) if index is None else (lambda v: np.asarray(v)[index])
    scalar = (lambda v: float(leaf(v))) if index is not None else leaf

    def signal(s):
        def cols(x):
            x = leaf(x)
            return tuple(x[..., i] if index is None else float(x[i]) for i in range(x.shape[-1]))

        return Signal(
            scalar(s.const), cols(s.sine_amp), cols(s.sine_freq), cols(s.sine_phase),
            cols(s.step_amp), cols(s.step_t0), cols(s.step_rise),
        )  # fmt: skip

    pl, ax, sim = params.plant, params.pitch, params.sim
    J = leaf(pl.inertia_scale)[..., None, None] * (leaf(pl.J_A_nominal) + leaf(pl.dJ_A))
    J_A = [[J[..., i, j] if index is None else float(J[i, j]) for j in range(3)] for i in range(3)]
    m, g = ax.motor, ax.gains
    return Case(
        J_A=J_A, J_AN_yy=scalar(pl.J_A_nominal[..., 1, 1]), friction=scalar(ax.friction),
        Rs=scalar(m.Rs), L=scalar(m.L), n_p=scalar(m.n_p), phi=scalar(m.phi),
        Udc=scalar(m.Udc), iq_max=scalar(m.iq_max), k1=scalar(g.k1), k2=scalar(g.k2),
        L_obs=scalar(g.L), lam=(scalar(g.lambda0), scalar(g.lambda1), scalar(g.lambda2)),
        stw_k1=scalar(ax.current_gains.k1), stw_k2=scalar(ax.current_gains.k2),
        eps={k: scalar(getattr(params.smoothing, k)) for k in SITES},
        reference=signal(ax.reference), load=signal(ax.load),
        base=tuple(signal(s) for s in (params.base.p, params.base.q, params.base.r)),
        yaw_rate=signal(params.yaw.prescribed_rate), dt=float(np.ravel(sim.dt)[0]),
        n_current=sim.n_current, steady_start=float(np.ravel(sim.steady_start)[0]),
    )  # fmt: skip


def compare_with_jaxlos(config, horizon=0.05, batch=4, overrides=None):
    """Max relative difference between this loop and jaxlos (float64) on ``batch``
    variants with spread gains and load: rate traces, final state and RMS error."""
    import jax

    import jaxlos

    if not jax.config.jax_enable_x64:
        raise RuntimeError("compare_with_jaxlos needs float64 (jax_enable_x64)")
    ov = {"sim.horizon": horizon, "metrics.steady_start": horizon / 2, "noise.gyro_std_deg_s": 0.0}
    ov.update(overrides or {})
    ov.update({"pitch.controller": "sosmc_ftdo", "sim.delay_samples": 0, "sim.substeps": 1})
    reference = jaxlos.load_config(config, ov)
    spread = {
        "pitch.gains.k1": np.linspace(80.0, 160.0, batch),
        "pitch.gains.L": np.linspace(10.0, 40.0, batch),
        "pitch.load_torque.const": np.linspace(0.2, 0.5, batch),
    }
    table = jaxlos.merge(jaxlos.read_toml(config), {**ov, **spread})
    params = jaxlos.batch(jaxlos.params_from_dict(table, str(config)), batch, reference)
    result = jaxlos.simulate_batch(params, trace_every=1)
    case = case_from_params(params)
    x, rms, rates = simulate(case, params.sim.n_rate, NUMPY, np.zeros(batch), keep_rates=True)
    theirs = np.asarray(result.traces.rate)[..., 0]  # (batch, n_rate)
    final = result.final_state.plant
    mine_final = np.stack(x, axis=-1)
    their_final = np.stack(
        [np.asarray(f)[:, 0] for f in (final.angle, final.rate, final.i_d, final.i_q)], -1
    )

    def rel(a, b):
        return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300))

    return dict(
        rate_trace=rel(np.stack(rates, axis=-1), theirs),
        final_state=rel(mine_final, their_final),
        rms_error=rel(np.asarray(rms), np.asarray(result.metrics["pitch"]["rms_error_deg_s"])),
        samples=int(params.sim.n_rate),
    )
