"""Controllers, observer and numerics on their own, and the paper's claims as comparisons.

Unit tests drive the public pieces (jaxlos.sign/spow, jaxlos.controllers.stw.voltage,
jaxlos.controllers.ftdo.update, the controller registry) against closed-form plants. The
claims of Section IV run all four controllers on Cases 1 and 2 (noise-free and noisy) once
per case, shared through a module-scoped fixture.
"""

import math
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

import jaxlos
from jaxlos import _motor
from jaxlos.controllers import CONTROLLERS, RateMeasurement, ftdo, stw

CONFIGS = jaxlos.shipped_configs()


def fdtype():
    return jnp.zeros(()).dtype


def tol(x64, f64, f32):
    return f64 if x64 else f32


# --- sign and signed power -------------------------------------------------------------


@pytest.mark.parametrize("a", [0.0, 0.5, 2.0 / 3.0])
def test_spow_values(x64, a):
    x = jnp.asarray([-2.5, -0.3, 0.0, 0.04, 1.7], fdtype())
    xn = np.asarray(x, float)
    exact = np.sign(xn) * np.abs(xn) ** a
    np.testing.assert_allclose(jaxlos.spow(x, a), exact, rtol=tol(x64, 1e-12, 1e-6))
    eps = 0.2
    smooth = xn * (xn**2 + eps**2) ** ((a - 1) / 2)
    np.testing.assert_allclose(jaxlos.spow(x, a, eps), smooth, rtol=tol(x64, 1e-12, 1e-6))
    if a == 0.0:
        np.testing.assert_allclose(jaxlos.sign(x), np.sign(xn), rtol=tol(x64, 1e-15, 1e-6))
        np.testing.assert_allclose(jaxlos.sign(x, eps), smooth, rtol=tol(x64, 1e-12, 1e-6))


FUNCS = {
    "sign": lambda x, eps: jaxlos.sign(x, eps),
    "spow_1/2": lambda x, eps: jaxlos.spow(x, 0.5, eps),
    "spow_2/3": lambda x, eps: jaxlos.spow(x, 2.0 / 3.0, eps),
}
POWERS = {"sign": 0.0, "spow_1/2": 0.5, "spow_2/3": 2.0 / 3.0}


@pytest.mark.parametrize("name", list(FUNCS))
@pytest.mark.parametrize("eps", [0.0, 0.05])
def test_gradients_finite_at_zero(x64, name, eps):
    """At s = 0 the exact forms have zero / infinite slopes; the gradients must still be
    finite (no NaN), forward = reverse, and the smooth slope is eps^(a - 1)."""
    f = FUNCS[name]
    zero = jnp.zeros((), fdtype())
    e = jnp.asarray(eps, fdtype())
    g_rev = jax.grad(f, argnums=(0, 1))(zero, e)
    g_fwd = jax.jacfwd(f, argnums=(0, 1))(zero, e)
    hess = jax.hessian(f)(zero, e)
    for g in (*g_rev, *g_fwd, hess):
        assert np.isfinite(float(g))
    np.testing.assert_allclose(np.asarray(g_rev), np.asarray(g_fwd), rtol=1e-6)
    if eps > 0:
        np.testing.assert_allclose(
            float(g_rev[0]), eps ** (POWERS[name] - 1.0), rtol=tol(x64, 1e-10, 1e-5)
        )
    else:
        assert float(g_rev[0]) == 0.0
    # vmapped over a grid through zero, as inside a batch of variants
    xs = jnp.linspace(-1.0, 1.0, 11, dtype=fdtype())
    grads = jax.vmap(jax.grad(f), in_axes=(0, None))(xs, e)
    assert np.all(np.isfinite(np.asarray(grads)))


@pytest.mark.parametrize("name", list(FUNCS))
def test_smooth_gradients_match_finite_differences(x64, name):
    f = FUNCS[name]
    eps = jnp.asarray(0.3, fdtype())
    for x in (-0.7, 0.0, 0.2):
        kw = dict(atol=1e-6, rtol=1e-6, eps=1e-5) if x64 else dict(atol=5e-2, rtol=5e-2, eps=1e-2)
        check_grads(lambda x, e: f(x, e), (jnp.asarray(x, fdtype()), eps), order=2, **kw)


# --- rate controllers: the Section IV formulas -------------------------------------------


def _measurement(rng, dtype):
    v = lambda s: jnp.asarray(rng.normal() * s, dtype)  # noqa: E731
    return RateMeasurement(
        rate=v(0.5),
        rate_ref=v(0.5),
        rate_ref_dot=v(1.0),
        b=jnp.asarray(4.47, dtype),
        a=jnp.asarray(5.9e-4, dtype),
        period=jnp.asarray(1e-4, dtype),
        iq_max=jnp.asarray(5.0, dtype),
        smoothing=jaxlos.Smoothing.exact(dtype),
    )


def _gains(name, dtype, **values):
    spec = CONTROLLERS[name]
    return spec.gains(**{k: jnp.asarray(values.get(k, v), dtype) for k, v in spec.defaults.items()})


def test_rate_controllers_follow_the_paper_formulas(x64):
    """Two samples of each controller against the formulas of Section IV and eq. (9)."""
    rng = np.random.default_rng(7)
    dtype = fdtype()
    T, a, b = 1e-4, 5.9e-4, 4.47
    sat = lambda x: min(max(x, -5.0), 5.0)  # noqa: E731
    sp = lambda s: math.copysign(abs(s) ** 0.5, s)  # noqa: E731
    sgn = lambda s: math.copysign(1.0, s) if s else 0.0  # noqa: E731
    feed = lambda m: float(m.rate_ref_dot) + a * float(m.rate)  # noqa: E731
    for _ in range(20):
        m1, m2 = _measurement(rng, dtype), _measurement(rng, dtype)
        s1, s2 = float(m1.error), float(m2.error)
        expected = {
            # PID: iq* = Kp s + Ki int s (the integral includes the current sample)
            "pid": [sat(120 * s1 + 4.5 * T * s1), sat(120 * s2 + 4.5 * T * (s1 + s2))],
            # SMC: (dw_ref - g + (L + eta) sat(s / epsilon)) / b
            "smc": [sat((feed(m) + 121.5 * max(-1.0, min(1.0, s / 0.1))) / b)
                    for m, s in ((m1, s1), (m2, s2))],
            # FTC: (dw_ref - g + k1 |s|^1/2 sign s + k2 s) / b
            "ftc": [sat((feed(m) + 120 * sp(s) + 10 * s) / b) for m, s in ((m1, s1), (m2, s2))],
        }  # fmt: skip
        for name, want in expected.items():
            spec = CONTROLLERS[name]
            g = _gains(name, dtype)
            state = spec.init(g, dtype)
            c1, state = spec.step(g, state, m1)
            c2, state = spec.step(g, state, m2)
            np.testing.assert_allclose(
                [float(c1), float(c2)], want, rtol=tol(x64, 1e-9, 1e-4), atol=1e-6, err_msg=name
            )
        # SOSMC (eq. 9): the first sample has d_hat = 0; the second uses z1 from eq. (10)
        spec = CONTROLLERS["sosmc_ftdo"]
        g = _gains("sosmc_ftdo", dtype)
        state = spec.init(g, dtype)
        c1, state = spec.step(g, state, m1)
        d_hat = float(state.d_hat)
        c2, state = spec.step(g, state, m2)
        want1 = sat((feed(m1) + 120 * sp(s1) + 2.5 * T * sgn(s1)) / b)
        want2 = sat((feed(m2) + 120 * sp(s2) + 2.5 * T * (sgn(s1) + sgn(s2)) - d_hat) / b)
        np.testing.assert_allclose(
            [float(c1), float(c2)], [want1, want2], rtol=tol(x64, 1e-9, 1e-4), atol=1e-6
        )


def test_commands_share_the_saturation(x64):
    dtype = fdtype()
    rng = np.random.default_rng(8)
    m = _measurement(rng, dtype)
    m = RateMeasurement(**{**m.__dict__, "rate_ref": m.rate + 50.0})  # huge error
    for name, spec in CONTROLLERS.items():
        g = _gains(name, dtype)
        cmd, _ = spec.step(g, spec.init(g, dtype), m)
        assert float(cmd) == pytest.approx(5.0), name


# --- STW current loop ------------------------------------------------------------------


def _stw_closed_loop(iq_ref, speed, Rs_ctrl, L_ctrl, u_dist, n):
    """STW iq and id loops (id* = 0) at 20 kHz on the PMSM, zero-order hold, circular
    voltage limit, plant by RK4 (4 substeps) with the paper's motor constants.
    ``u_dist`` is a constant voltage disturbance on the q axis."""
    dtype = fdtype()
    motor = jaxlos.Motor(*(jnp.asarray(v, dtype) for v in (1.52, 0.004, 4.0, 0.0931, 200.0, 5.0)))
    gains = jaxlos.controllers.STWGains(*(jnp.asarray(v, dtype) for v in (3000.0, 4.4e6)))
    dt = 5e-5

    def f(i, ud, uq):
        return jnp.stack(_motor.current_derivatives(motor, i[0], i[1], speed, ud, uq))

    def step(carry, _):
        i, vd, vq = carry
        ud, vd = stw.voltage(gains, vd, 0.0, i[0], Rs_ctrl, L_ctrl, dt)
        uq, vq = stw.voltage(gains, vq, iq_ref, i[1], Rs_ctrl, L_ctrl, dt)
        ud, uq = _motor.limit_voltage(motor, ud, uq)
        uq_plant = uq + u_dist
        h = dt / 4
        for _ in range(4):
            k1 = f(i, ud, uq_plant)
            k2 = f(i + h / 2 * k1, ud, uq_plant)
            k3 = f(i + h / 2 * k2, ud, uq_plant)
            k4 = f(i + h * k3, ud, uq_plant)
            i = i + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        return (i, vd, vq), (i, jnp.hypot(ud, uq))

    z = jnp.zeros((), dtype)
    _, (i, u_mag) = jax.lax.scan(step, (jnp.zeros((2,), dtype), z, z), None, length=n)
    return i, u_mag


@pytest.mark.parametrize(
    "iq_ref, speed, Rs_ctrl, L_ctrl, u_dist",
    [
        (2.0, 0.0, 1.52, 0.004, 0.0),  # exact model, locked rotor
        (2.0, 30.0, 1.52, 0.004, 0.0),  # back-EMF 11.2 V and dq cross-coupling
        (2.0, 30.0, 1.0, 0.003, 3.0),  # wrong Rs, L in the controller + 3 V disturbance
        (-3.0, -20.0, 2.0, 0.005, -5.0),
    ],
)
def test_stw_tracks_constant_current_command(iq_ref, speed, Rs_ctrl, L_ctrl, u_dist):
    i, u_mag = jax.device_get(
        jax.jit(_stw_closed_loop, static_argnums=5)(iq_ref, speed, Rs_ctrl, L_ctrl, u_dist, 400)
    )  # 20 ms
    settled = i[100:]  # after 5 ms
    assert np.max(np.abs(settled[:, 1] - iq_ref)) < 0.02 * max(1.0, abs(iq_ref))
    assert np.max(np.abs(settled[:, 0])) < 0.02
    assert abs(np.mean(settled[:, 1]) - iq_ref) < 0.01
    assert np.all(u_mag <= 200.0 / math.sqrt(3.0) * (1 + 1e-6))
    # not trivially there from the start: the command is a step from zero current
    assert abs(i[0, 1] - iq_ref) > 0.1 * abs(iq_ref)


# --- FTDO ------------------------------------------------------------------------------

# Rate dynamics dw/dt = -a w + b u + d(t), u held constant, d(t) = D sin(W t) + c:
# |d''| <= D W^2 = 2.8 pi^2 = 27.6, the size of Case 2's load term (0.35 pi^2 / J).
A_, B_, U_, D_, W_, C_, W0_ = 0.5, 4.47, 0.3, 2.8, math.pi, 1.0, 0.2
D2_BOUND = D_ * W_**2


def _w_exact(t):
    """Closed-form solution of the linear ODE above, w(0) = W0_."""
    k = C_ + B_ * U_
    decay = jnp.exp(-A_ * t)
    forced = D_ * (A_ * jnp.sin(W_ * t) - W_ * jnp.cos(W_ * t) + W_ * decay) / (A_**2 + W_**2)
    return k / A_ * (1 - decay) + forced + W0_ * decay


def _disturbance(t):
    return D_ * jnp.sin(W_ * t) + C_


def _run_ftdo(period, L, horizon=3.0):
    dtype = fdtype()
    n = int(round(horizon / period))
    lambdas = tuple(jnp.asarray(v, dtype) for v in (2.0, 1.5, 1.1))
    period = jnp.asarray(period, dtype)
    L = jnp.asarray(L, dtype)

    def step(state, k):
        t = k * period
        w = _w_exact(t)
        out = (t, state.z1, state.z2)
        # drift = g(w) + b u, the known part, with the command actually applied
        state = ftdo.update(state, L, lambdas, w, -A_ * w + B_ * U_, period)
        return state, out

    _, (t, z1, z2) = jax.lax.scan(step, ftdo.init(dtype), jnp.arange(n, dtype=dtype))
    return t, z1, z2


_run_ftdo_jit = jax.jit(_run_ftdo, static_argnums=(0, 2))


def run_ftdo(period, L, horizon=3.0):
    return tuple(np.asarray(x, float) for x in _run_ftdo_jit(period, L, horizon))


def test_ftdo_input_model_is_exact():
    t = jnp.linspace(0.0, 3.0, 13, dtype=fdtype())
    dw = jax.vmap(jax.grad(_w_exact))(t)
    resid = dw - (-A_ * _w_exact(t) + B_ * U_ + _disturbance(t))
    assert np.max(np.abs(np.asarray(resid))) < 1e-4


def test_ftdo_recovers_disturbance_error_shrinks_with_period(x64):
    """With L = 60 >= |d''| (Assumption 1) z1 converges to d(t) and z2 to d'(t); the
    steady error falls with the observer period (first order: the drift is held over
    the Euler step)."""
    errors = []
    for period in (4e-4, 2e-4, 1e-4):
        t, z1, z2 = run_ftdo(period, 60.0)
        steady = t >= 1.5
        d = C_ + D_ * np.sin(W_ * t)
        dd = D_ * W_ * np.cos(W_ * t)
        e1 = z1[steady] - d[steady]
        errors.append(np.sqrt(np.mean(e1**2)))
        assert np.max(np.abs(e1)) < 0.002 * 2 * D_ * (period / 4e-4)  # < 0.2% of its range
        assert np.sqrt(np.mean((z2[steady] - dd[steady]) ** 2)) < 0.05 * D_ * W_
        # converged early: within 0.05 of d from t = 0.5 s on (d(0) = 1 vs z1(0) = 0)
        assert np.max(np.abs(z1[t >= 0.5] - d[t >= 0.5])) < 0.05
    assert errors[0] > 1.6 * errors[1] > 1.6**2 * errors[2], errors


def test_ftdo_fails_when_L_below_second_derivative():
    """Assumption 1 violated (L = 15 < 27.6, Table I's L against Case 2's load): the
    estimate never converges; its error is orders of magnitude above the L = 60 one."""
    t, z1_ok, _ = run_ftdo(2e-4, 60.0)
    _, z1_bad, _ = run_ftdo(2e-4, 15.0)
    steady = t >= 1.5
    d = C_ + D_ * np.sin(W_ * t[steady])
    rms_ok = np.sqrt(np.mean((z1_ok[steady] - d) ** 2))
    rms_bad = np.sqrt(np.mean((z1_bad[steady] - d) ** 2))
    assert 15.0 < D2_BOUND < 60.0
    assert rms_bad > 0.3 * D_  # a sizeable fraction of the disturbance itself
    assert rms_bad > 100 * rms_ok


# --- the paper's claims (Section IV), as comparisons ------------------------------------

HORIZON, STEADY_START = 1.0, 0.5
ALT_L = 60.0  # an FTDO bound above Case 2's |d''| = 0.35 pi^2 / J = 27.6 rad/s^4
CASES = ("case1", "case2")
SIGNALS = [(t, k) for t in ("pitch", "yaw") for k in ("reference_deg_s", "load_torque",
           "prescribed_rate_deg_s")] + [("base", f"{c}_deg_s") for c in "pqr"]  # fmt: skip
PADDING = {"steps": {"amp": 0.0}, "sines": {"amp": 0.0, "freq_hz": 1.0}}


def _aligned_tables():
    """Both cases' tables with zero-amplitude steps / sines added so that their signals
    have the same number of terms: the two cases then share one compiled program per
    controller (adding 0 changes no number of the run)."""
    tables = {case: jaxlos.read_toml(CONFIGS / f"{case}.toml") for case in CASES}
    for section, key in SIGNALS:
        for kind, pad in PADDING.items():
            sigs = [t.get(section, {}).get(key, {}) for t in tables.values()]
            n = max(len(sig.get(kind, [])) for sig in sigs)
            for t in tables.values():
                sig = t.setdefault(section, {}).setdefault(key, {})
                sig[kind] = sig.get(kind, []) + [dict(pad)] * (n - len(sig.get(kind, [])))
    return tables


def _run_claims():
    """All four controllers on Cases 1 and 2, each controller compiled once, over the
    variants (case) x (noise-free, noisy) and, for SOSMC+FTDO, x (Table I L, L = 60).
    Returns case -> controller -> list of variant rows."""
    tables = _aligned_tables()
    noise = {case: t["noise"]["gyro_std_deg_s"] for case, t in tables.items()}
    assert all(v > 0 for v in noise.values())
    out = {case: {} for case in CASES}
    for name, spec in CONTROLLERS.items():
        common = {
            "pitch.controller": name,
            "sim.horizon": HORIZON,
            "metrics.steady_start": STEADY_START,
        }
        Ls = [spec.defaults["L"], ALT_L] if spec.has_observer else [None]
        batches, variants = [], []
        for case in CASES:
            vs = [dict(case=case, noise=n, L=L) for L in Ls for n in (0.0, noise[case])]
            over = dict(common, **{"noise.gyro_std_deg_s": np.array([v["noise"] for v in vs])})
            if spec.has_observer:
                over["pitch.gains.L"] = np.array([v["L"] for v in vs])
            path = CONFIGS / f"{case}.toml"
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # Case 1's dJ_A warning: tested in test_config
                params = jaxlos.params_from_dict(jaxlos.merge(tables[case], over), path)
                reference = jaxlos.params_from_dict(
                    jaxlos.merge(
                        tables[case], dict(common, **{"noise.gyro_std_deg_s": noise[case]})
                    ),
                    path,
                )
            batches.append(jaxlos.batch(params, len(vs), reference))
            variants += vs
        both = jax.tree_util.tree_map(lambda *x: np.concatenate(x), *batches)
        result = jaxlos.simulate_batch(both, trace_every=10)
        metrics = jax.device_get(result.metrics)["pitch"]
        traces = jax.device_get(result.traces)
        for k, v in enumerate(variants):
            steady = traces.time[k] >= STEADY_START
            row = dict(
                v,
                metrics={key: float(val[k]) for key, val in metrics.items()},
                d_true_ptp=float(np.ptp(traces.d_true[k, steady, 0])),
            )
            out[v["case"]].setdefault(name, []).append(row)
    return out


@pytest.fixture(scope="module")
def paper_runs():
    return _run_claims()


@pytest.fixture(params=CASES)
def paper_case(request, paper_runs):
    return request.param, paper_runs[request.param]


def _pick(rows, noise_free, L=None):
    (row,) = [r for r in rows if (r["noise"] == 0.0) == noise_free and (L is None or r["L"] == L)]
    return row["metrics"]


@pytest.mark.slow
@pytest.mark.parametrize("noise_free", [True, False], ids=["noise-free", "noisy"])
def test_sosmc_ftdo_has_lowest_steady_rms_error(paper_case, noise_free):
    """Paper Figs. 3 and 6: SOSMC+FTDO (Table I gains) tracks best of the four."""
    case, runs = paper_case
    table_L = CONTROLLERS["sosmc_ftdo"].defaults["L"]
    rms = {
        name: _pick(rows, noise_free, table_L if name == "sosmc_ftdo" else None)["rms_error_deg_s"]
        for name, rows in runs.items()
    }
    for name, rows in runs.items():
        for r in rows:
            assert not r["metrics"]["diverged"], (case, name, r)
    others = min(v for k, v in rms.items() if k != "sosmc_ftdo")
    assert rms["sosmc_ftdo"] < others, (case, rms)


def _case2_observer(runs, noise_free):
    rows = runs["sosmc_ftdo"]
    table_L = CONTROLLERS["sosmc_ftdo"].defaults["L"]
    (ok,) = [r for r in rows if (r["noise"] == 0.0) == noise_free and r["L"] == ALT_L]
    (bad,) = [r for r in rows if (r["noise"] == 0.0) == noise_free and r["L"] == table_L]
    return ok, bad


def _case2_load_second_derivative_bound():
    """max |d''| of Case 2's smooth load term, in rad/s^4: amp (2 pi f)^2 / J_ay."""
    p = jaxlos.load_config(CONFIGS / "case2.toml")
    load = p.pitch.load
    J = float(np.asarray(p.plant.J_A)[1, 1])
    return float(np.sum(np.abs(load.sine_amp) * (2 * np.pi * load.sine_freq) ** 2)) / J


@pytest.mark.slow
@pytest.mark.parametrize("noise_free", [True, False], ids=["noise-free", "noisy"])
def test_observer_converges_when_L_bounds_the_disturbance(paper_runs, noise_free):
    """Case 2 with L = 60 >= |d''| (Assumption 1 holds): d_hat converges to the smooth
    part of the lumped disturbance; the steady error is small against its variation.
    (Case 2: there the smooth disturbance's bound is known in closed form.)"""
    runs = paper_runs["case2"]
    assert _case2_load_second_derivative_bound() < ALT_L
    ok, _ = _case2_observer(runs, noise_free)
    m = ok["metrics"]
    assert m["dhat_rms_error"] < 0.1 * ok["d_true_ptp"], ok
    assert m["observer_convergence_s"] < 0.75 * HORIZON, ok


@pytest.mark.slow
@pytest.mark.parametrize("noise_free", [True, False], ids=["noise-free", "noisy"])
def test_table_I_L_breaks_assumption_1_in_case2(paper_runs, noise_free):
    """Claim vs result: Table I's L = 15 is below Case 2's |d''| = 0.35 pi^2 / J (about
    27.6), so Assumption 1 fails; measured, the estimate then does not converge and its
    error is several times the L = 60 one (numbers in the README's claims section)."""
    runs = paper_runs["case2"]
    table_L = CONTROLLERS["sosmc_ftdo"].defaults["L"]
    bound = _case2_load_second_derivative_bound()
    assert table_L < bound  # ~27.6 > 15
    ok, bad = _case2_observer(runs, noise_free)
    assert bad["metrics"]["dhat_rms_error"] > 5 * ok["metrics"]["dhat_rms_error"], (ok, bad)
    assert bad["metrics"]["dhat_rms_error"] > 0.5 * bad["d_true_ptp"], bad
    # never inside the observer band for good within the horizon
    assert bad["metrics"]["observer_convergence_s"] > 0.9 * HORIZON, bad


@pytest.mark.slow
@pytest.mark.xfail(
    strict=True,
    reason="claim vs result: the paper says SMC ripples most and SOSMC+FTDO does not "
    "chatter; measured by the total variation of the current command per second, "
    "SOSMC+FTDO (Table I gains) has the largest index of the four in both cases, "
    "noise-free and noisy",
)
@pytest.mark.parametrize("noise_free", [True, False], ids=["noise-free", "noisy"])
def test_paper_chattering_ordering_smc_highest(paper_case, noise_free):
    case, runs = paper_case
    table_L = CONTROLLERS["sosmc_ftdo"].defaults["L"]
    chat = {
        name: _pick(rows, noise_free, table_L if name == "sosmc_ftdo" else None)["chattering"]
        for name, rows in runs.items()
    }
    assert max(chat, key=chat.get) == "smc", (case, chat)
