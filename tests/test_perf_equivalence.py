"""The speed-motivated rewrites equal the straightforward forms they replace.

- `_fast.sin_cos` / `_fast.cbrt` (vectorizable) against ``jnp.sin``/``jnp.cos``/
  ``jnp.cbrt`` (libm), values and derivatives;
- the hand-differentiated gimbal kinematics and the closed-form mass matrix against the
  autodiff forms (``jax.jvp`` of eq. 1, ``jax.jacfwd`` of the rows);
- the block-wise gyro noise against one draw per sample;
- the RK4 stages' sin/cos rotated from the current-loop period's start (`_anchor`,
  `_fast.sin_cos_near`, signals given their sines) against evaluating each stage anew;
- `_fast.computed_together` (several values from one fused loop) against its inputs;
- the libm forms are traced once per shape: one call each in the caller's trace.
"""

import dataclasses
import re
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxlos
from jaxlos import _anchor as anchor
from jaxlos import _fast, _gimbal, _loop, _numerics, _params, _plant, _signals

CONFIGS = Path(__file__).resolve().parent.parent / "configs"


def _ulps(x, ref):
    x, ref = np.asarray(x, np.float64), np.asarray(ref)
    spacing = np.spacing(np.maximum(np.abs(ref), np.finfo(ref.dtype).tiny)).astype(np.float64)
    return np.abs(x - ref.astype(np.float64)) / spacing


def _dtype():
    return jnp.zeros(()).dtype


@pytest.mark.parametrize("scale", [1e-6, 1.0, 10.0, 1e3, 1e5])
def test_sin_cos_matches_libm(scale):
    dtype = _dtype()
    x = np.random.default_rng(0).uniform(-scale, scale, 20000).astype(dtype)
    s, c = jax.jit(_fast.sin_cos)(x)
    ref_s, ref_c = np.sin(x.astype(np.float64)).astype(dtype), np.cos(x.astype(np.float64))
    assert _ulps(s, ref_s).max() <= 2
    assert _ulps(c, ref_c.astype(dtype)).max() <= 2


def test_sin_cos_special_values_and_derivative():
    dtype = _dtype()
    x = jnp.asarray([0.0, np.pi / 2, -np.pi, np.inf, np.nan], dtype)
    s, c = _fast.sin_cos(x)
    np.testing.assert_allclose(s[:3], [0.0, 1.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(c[:3], [1.0, 0.0, -1.0], atol=1e-6)
    assert np.all(np.isnan(s[3:])) and np.all(np.isnan(c[3:]))
    t = jnp.asarray(0.7, dtype)
    ds = jax.grad(lambda v: _fast.sin_cos(v)[0])(t)
    dc = jax.grad(lambda v: _fast.sin_cos(v)[1])(t)
    np.testing.assert_allclose([ds, dc], [np.cos(0.7), -np.sin(0.7)], rtol=1e-6)


def test_libm_forms_are_one_call_each_in_a_trace():
    """`_fast`'s libm forms are traced once per argument shape and dtype: each call in a
    trace is one call equation, and the calls of one shape share one traced body (the
    loop calls them at every RK4 stage)."""
    x = jnp.linspace(0.1, 1.0, 4)

    def many(v):
        sc = [_fast.sin_cos(v * k) for k in range(1, 6)]
        return sc, _fast.cbrt(v), _fast.log_positive(v), _fast.sin_cos_near(v, v, sc[0])

    eqns = jax.make_jaxpr(many)(x).eqns
    bodies = [e.params["call_jaxpr"].jaxpr.eqns for e in eqns if "call_jaxpr" in e.params]
    bodies += [[e] for e in eqns if e.primitive.name == "jit"]  # log_positive: no jvp rule
    assert len(bodies) == 8
    assert all(len(b) == 1 and b[0].primitive.name == "jit" for b in bodies)
    assert len({id(b[0].params["jaxpr"]) for b in bodies[:5]}) == 1  # sin_cos, traced once


def test_cbrt_matches_libm():
    dtype = _dtype()
    rng = np.random.default_rng(1)
    decades = 300 if dtype == np.float64 else 37
    x = (10.0 ** rng.uniform(-decades, decades, 20000) * rng.choice([-1, 1], 20000)).astype(dtype)
    y = jax.jit(_fast.cbrt)(x)
    assert _ulps(y, np.cbrt(x.astype(np.float64)).astype(dtype)).max() <= 3
    special = jnp.asarray([0.0, -0.0, np.inf, -np.inf, np.nan, -8.0], dtype)
    np.testing.assert_array_equal(_fast.cbrt(special), np.cbrt(np.asarray(special)))
    g = jax.grad(_fast.cbrt)(jnp.asarray(8.0, dtype))
    np.testing.assert_allclose(g, 1.0 / 12.0, rtol=1e-6)


def test_signed_powers_match_their_definition():
    """spow(x, a) = sign(x)|x|^a, including a = 2/3 whose exponent is not exactly 1/6."""
    dtype = _dtype()
    x = jnp.asarray(np.linspace(-3.0, 3.0, 101), dtype)
    for a in (0.5, 2.0 / 3.0):
        want = np.sign(np.asarray(x, np.float64)) * np.abs(np.asarray(x, np.float64)) ** a
        np.testing.assert_allclose(_numerics.spow(x, a), want, rtol=4 * np.finfo(dtype).eps)


def test_unpacked_plant_has_the_inertias_entries():
    """The loop's inertias (`_params.unpacked`, computed once before the loop) are the
    entries of ``inertia_scale * (nominal + delta)``, batched or not; `simulate` against
    the public `step` (which reads the packed matrices) is held equal elsewhere."""
    p = jaxlos.load_config(CONFIGS / "case1.toml", {"plant.inertia_scale": 1.3})
    for params in (p, jaxlos.batch(p, 3)):
        loop = _params.unpacked(params.plant)
        for got, want in ((loop.J_A, params.plant.J_A), (loop.J_K, params.plant.J_K),
                          (loop.J_A_nominal, params.plant.J_A_nominal)):  # fmt: skip
            for i in range(3):
                for j in range(3):
                    np.testing.assert_array_equal(got[i, j], np.asarray(want)[..., i, j])
        assert jax.tree_util.tree_structure(loop.J_A).num_leaves == 9


@pytest.mark.parametrize("eps", [0.0, 0.05])
def test_sign_and_root_is_sign_and_spow(eps):
    """The super-twisting pair from one rsqrt and one sqrt: the two separate functions'
    values (sign exactly, the root to an ulp or two) and slopes, at 0 too."""
    dtype = _dtype()
    x = jnp.asarray(np.concatenate([np.linspace(-3.0, 3.0, 101), [1e-9, -1e-7]]), dtype)
    e = jnp.asarray(eps, dtype)
    sgn, root = _fast.sign_and_root(x, e)
    np.testing.assert_array_equal(sgn, _numerics.sign(x, e))
    want = np.asarray(_numerics.spow(x, 0.5, e))
    assert _ulps(root, want).max() <= 2
    for k, ref in ((0, lambda x: _numerics.sign(x, e)), (1, lambda x: _numerics.spow(x, 0.5, e))):
        grad = jax.vmap(jax.grad(lambda x, k=k: _fast.sign_and_root(x, e)[k]))(x)
        assert np.all(np.isfinite(np.asarray(grad)))
        np.testing.assert_allclose(grad, jax.vmap(jax.grad(ref))(x), rtol=8 * np.finfo(dtype).eps)


def test_computed_together_returns_its_inputs_from_one_loop():
    """The arrays unchanged to the bit (jit, vmap), tangents and cotangents passed
    through, and, compiled, one reduce with both outputs (the point of it)."""
    dtype = _dtype()
    rng = np.random.default_rng(5)
    a, b = (jnp.asarray(rng.normal(size=(3, 7)) * 10.0 ** rng.uniform(-8, 8, (3, 7)), dtype)
            for _ in range(2))  # fmt: skip
    for f in (jax.jit(_fast.computed_together), jax.vmap(_fast.computed_together)):
        u, v = f(a, b)
        np.testing.assert_array_equal(u, a)
        np.testing.assert_array_equal(v, b)
    _, (du, dv) = jax.jvp(_fast.computed_together, (a, b), (2.0 * a, -b))
    np.testing.assert_array_equal(du, 2.0 * a)
    np.testing.assert_array_equal(dv, -b)

    def loss(x, y):
        u, v = _fast.computed_together(x * y, x + y)
        return jnp.sum(3.0 * u - v)

    gx, gy = jax.grad(loss, argnums=(0, 1))(a, b)
    np.testing.assert_allclose(gx, 3.0 * b - 1.0, rtol=4 * np.finfo(dtype).eps)
    np.testing.assert_allclose(gy, 3.0 * a - 1.0, rtol=4 * np.finfo(dtype).eps)
    hlo = jax.jit(lambda x, y: _fast.computed_together(x * y, x + y)).lower(a, b)
    text = hlo.compile().as_text()
    assert re.search(r"\(f(32|64)\[3,7\]\S*, f(32|64)\[3,7\]\S*\) reduce\(", text)


def test_computed_together_leaves_multi_output_fusion_to_xla(monkeypatch):
    """With XLA's multi-output fusion on (which fails on a variadic reduce in its fusions),
    the values go through as they are: no reduce is traced."""
    x = jnp.arange(4.0)
    monkeypatch.setenv(
        "XLA_FLAGS", "--xla_backend_extra_options=xla_cpu_use_multi_output_fusion=true"
    )
    text = jax.jit(lambda a: _fast.computed_together(a * 2.0, a + 1.0)).lower(x).as_text()
    assert "reduce" not in text
    monkeypatch.setenv("XLA_FLAGS", "")
    text = jax.jit(lambda a: _fast.computed_together(a * 2.0, a + 1.0)).lower(x).as_text()
    assert "reduce" in text


def test_sin_cos_near_matches_libm_within_its_range():
    dtype = _dtype()
    rng = np.random.default_rng(4)
    x0 = rng.uniform(-1e3, 1e3, 20000).astype(dtype)
    d = _fast.SMALL_ANGLE
    x = (x0 + rng.uniform(-d, d, 20000)).astype(dtype)
    s, c = jax.jit(_fast.sin_cos_near)(x, x0, _fast.sin_cos(x0))
    # |sin| and |cos| <= 1: the rotation's rounding is absolute, a few eps
    eps = np.finfo(dtype).eps
    np.testing.assert_allclose(s, np.sin(x.astype(np.float64)), rtol=0, atol=2 * eps)
    np.testing.assert_allclose(c, np.cos(x.astype(np.float64)), rtol=0, atol=2 * eps)
    # exact derivatives: d/dx only (the anchor's sin/cos follow its angle)
    x0, x = jnp.asarray(0.3, dtype), jnp.asarray(0.5, dtype)

    def f(a, a0):
        return _fast.sin_cos_near(a, a0, _fast.sin_cos(a0))[0]

    np.testing.assert_allclose(jax.grad(f, argnums=(0, 1))(x, x0), [np.cos(0.5), 0.0], atol=1e-6)


def _signal(dtype):
    arr = lambda v: jnp.asarray(v, dtype)  # noqa: E731
    return _signals.Signal(
        const=arr(0.2), step_amp=arr([1.5]), step_t0=arr([0.01]), step_rise=arr([0.004]),
        sine_amp=arr([0.7, -0.3]), sine_freq=arr([3.0, 450.0]), sine_phase=arr([0.4, -1.0]),
    )  # fmt: skip


@pytest.mark.parametrize("tau", [0.0, 2.5e-5, 5e-5, 1e-4])
def test_signals_given_their_sines_equal_signals_computed_afresh(tau, x64):
    """value, rate and integral at ``t + tau`` with the sines' (sin, cos) and rates given,
    rotated from ``t`` as the loop does (`_anchor`), equal those computed at ``t + tau``
    directly; also across a step's ramp."""
    dtype = _dtype()
    sig = _signal(dtype)
    tol = dict(rtol=1e-12, atol=1e-12) if x64 else dict(rtol=2e-5, atol=2e-5)
    for t in (0.0093, 0.0121, 0.31):
        t_ = jnp.asarray(t, dtype)
        end = jnp.asarray(t + tau, dtype)
        sc, rates = anchor._rotated(sig, _signals.sine_phases(sig, t_), tau)
        v, r = _signals.value_and_rate(sig, end, sc, rates)
        v_ref, r_ref = _signals.value_and_rate(sig, end)
        np.testing.assert_allclose([v, r / 1e3], [v_ref, r_ref / 1e3], **tol)
        np.testing.assert_allclose(
            _signals.integral(sig, end, sc), _signals.integral(sig, end), **tol
        )


@pytest.mark.parametrize("mode", ["pitch", "two_axis"])
def test_anchored_mechanics_equal_fresh_mechanics(mode, x64):
    """The stage form (joint angles and sines rotated from an `Anchor` at the period start)
    gives the accelerations and kinematics of evaluating the stage's time and state from
    scratch: Case 1 (base sines, prescribed yaw ramp) with a 450 Hz load sine, a state
    moved from the anchor's by up to `_fast.SMALL_ANGLE`."""
    dtype = _dtype()
    over = {"sim.mode": mode, "pitch.load_torque": {"sines": [{"amp": 0.3, "freq_hz": 450.0}]}}
    params = jaxlos.cast(jaxlos.load_config(CONFIGS / "case1.toml", over), dtype)
    n = len(params.axes)
    rng = np.random.default_rng(5)
    vec = lambda scale: tuple(jnp.asarray(rng.normal() * scale, dtype) for _ in range(n))  # noqa: E731
    x0 = _plant.PlantState(vec(2.0), vec(3.0), vec(0.5), vec(2.0))
    d = _fast.SMALL_ANGLE
    moved = tuple(a + jnp.asarray(rng.uniform(-d, d), dtype) for a in x0.angle)
    x = _plant.PlantState(moved, vec(3.0), vec(0.5), vec(2.0))
    t = jnp.asarray(1.004, dtype)  # on the yaw ramp
    start = anchor.at(params, t, x0)
    tol = dict(rtol=1e-12, atol=1e-10) if x64 else dict(rtol=1e-4, atol=1e-4)
    for tau in (2.5e-5, 5e-5):
        acc, kin = _plant.mechanics(params, x, *anchor.stage(params, t, tau, x, start))
        exo = _plant.exogenous(params, jnp.asarray(1.004 + tau, dtype))
        acc_ref, kin_ref = _plant.mechanics(params, x, exo)
        np.testing.assert_allclose(acc, acc_ref, **tol)
        for name in ("omega_k", "omega_a", "domega_k", "domega_a"):
            np.testing.assert_allclose(getattr(kin, name), getattr(kin_ref, name), **tol)


@pytest.mark.parametrize("mode", ["pitch", "two_axis"])
def test_anchor_after_a_period_equals_a_fresh_anchor(mode, x64):
    """`anchor.advanced` (the anchor rotated over one current-loop period) equals
    `anchor.at` at the period's end: Case 1's base sines and yaw ramp, a 450 Hz
    load sine, joint angles moved by a fast joint's change over the period."""
    dtype = _dtype()
    over = {"sim.mode": mode, "pitch.load_torque": {"sines": [{"amp": 0.3, "freq_hz": 450.0}]}}
    params = jaxlos.cast(jaxlos.load_config(CONFIGS / "case1.toml", over), dtype)
    n = len(params.axes)
    rng = np.random.default_rng(6)
    angles = tuple(jnp.asarray(rng.uniform(-3.0, 3.0), dtype) for _ in range(n))
    z = tuple(jnp.zeros((), dtype) for _ in range(n))
    x0 = _plant.PlantState(angles, z, z, z)
    dt = params.sim.dt
    x1 = _plant.PlantState(tuple(a + jnp.asarray(40.0 * dt, dtype) for a in angles), z, z, z)
    t = jnp.asarray(1.004, dtype)  # on the yaw ramp
    after = anchor.advanced(params, t, anchor.at(params, t, x0), dt, x1)
    fresh = anchor.at(params, t + dt, x1)
    eps = float(np.finfo(dtype).eps)
    for field in ("angles", "trig"):
        leaves = zip(*(jax.tree_util.tree_leaves(getattr(a, field)) for a in (after, fresh)))
        for mine, ref in leaves:
            np.testing.assert_allclose(mine, ref, rtol=0, atol=4 * eps)
    # a sine's phase 2 pi f t is itself rounded to ~eps |2 pi f t| in `anchor.at`
    for sig, mine, ref in zip(_plant.scenario_signals(params), after.sines, fresh.sines):
        phase = 2 * np.pi * float(np.max(np.asarray(sig.sine_freq), initial=0.0)) * (1.004 + dt)
        for m, r in zip(mine, ref):
            np.testing.assert_allclose(m, r, rtol=0, atol=4 * eps * (1.0 + phase))


def test_step_reanchors_every_reanchor_samples():
    """`step` keeps the carried anchor between re-anchoring samples and computes it from
    scratch on them (a carried anchor deliberately wrong here)."""
    dtype = _dtype()
    params = _loop.loop_params(jaxlos.cast(jaxlos.load_config(CONFIGS / "case2.toml"), dtype))
    state = _loop.init_state(params)
    x = _plant.unstack(state.plant)
    t = lambda i: jnp.asarray(i * float(params.sim.rate_period), dtype)  # noqa: E731
    wrong = jax.tree_util.tree_map(lambda a: a + 0.5, anchor.at(params, t(1), x))
    n = anchor.REANCHOR
    noise = jnp.zeros((1,), dtype)

    def rate_after(index, carried):
        inputs = jaxlos.StepInputs(jnp.asarray(index), noise)
        return jaxlos.step(params, dataclasses.replace(state, anchor=carried), inputs)[0].plant.rate

    # on a re-anchoring sample the carried anchor is not read ...
    np.testing.assert_array_equal(rate_after(n, wrong), rate_after(n, anchor.at(params, t(n), x)))
    # ... between them it is
    good = rate_after(n + 1, anchor.at(params, t(n + 1), x))
    assert float(jnp.abs(rate_after(n + 1, wrong) - good).max()) > 1e-6


def _random_problem(seed):
    rng = np.random.default_rng(seed)
    A, K = rng.normal(size=(3, 3)), rng.normal(size=(3, 3))
    dtype = _dtype()
    amp, freq = rng.normal(size=3), rng.uniform(0.5, 3.0, 3)

    def base_rate(t):
        return jnp.asarray(amp, dtype) * jnp.sin(jnp.asarray(freq, dtype) * t + 0.3)

    return dict(
        J_A=jnp.asarray(A @ A.T + np.eye(3), dtype),
        J_K=jnp.asarray(K @ K.T + np.eye(3), dtype),
        base_rate=base_rate,
        t=jnp.asarray(rng.uniform(0, 2), dtype),
        q=jnp.asarray(rng.uniform(-3, 3, 2), dtype),
        dq=jnp.asarray(rng.normal(size=2), dtype),
        ddq=jnp.asarray(rng.normal(size=2), dtype),
    )


@pytest.mark.parametrize("seed", range(5))
def test_hand_written_kinematics_equal_autodiff(seed, x64):
    pr = _random_problem(seed)
    args = (pr["J_A"], pr["J_K"], pr["base_rate"], pr["t"], pr["q"], pr["dq"], pr["ddq"])
    tau, kin = _gimbal._axis_torques(*args)
    tau_ad, kin_ad = _gimbal._axis_torques_autodiff(*args)
    rtol = 1e-12 if x64 else 2e-5
    np.testing.assert_allclose(tau, tau_ad, rtol=rtol, atol=rtol * float(jnp.abs(tau_ad).max()))
    for mine, ref in zip(kin, kin_ad):
        np.testing.assert_allclose(mine, ref, rtol=rtol, atol=rtol)


@pytest.mark.parametrize("seed", range(5))
def test_closed_form_mass_matrix_equals_jacfwd(seed, x64):
    pr = _random_problem(seed)

    def rows(ddq):
        args = (pr["J_A"], pr["J_K"], pr["base_rate"], pr["t"], pr["q"], pr["dq"], ddq)
        return _gimbal._axis_torques_autodiff(*args)[0]

    m_ad = jax.jacfwd(rows)(jnp.zeros_like(pr["dq"]))
    m = _gimbal.mass_matrix(pr["J_A"], pr["J_K"], pr["q"][1])
    tol = 1e-13 if x64 else 1e-5
    np.testing.assert_allclose(m, m_ad, rtol=tol, atol=tol * float(jnp.abs(m_ad).max()))


def test_block_noise_is_one_draw_per_sample():
    p = jaxlos.load_config(
        CONFIGS / "case2.toml", {"sim.horizon": 0.01, "metrics.steady_start": 0.005}
    )
    block = jax.vmap(lambda i: jaxlos.step_inputs(p, i).gyro_noise)(40 + jnp.arange(8))
    key = jax.random.key(p.sim.seed)
    single = jnp.stack([_loop.gyro_draws(key, i, 1, block.dtype) for i in range(40, 48)])
    np.testing.assert_array_equal(block, single)


def test_gyro_draws_are_standard_normal():
    """Moments and quantiles of 2e5 draws over two axes against N(0, 1), and the axes and
    samples uncorrelated (each is its own counter)."""
    key = jax.random.key(11)
    z = np.asarray(jax.jit(jax.vmap(lambda i: _loop.gyro_draws(key, i, 2, _dtype())))(
        jnp.arange(100_000)), np.float64)  # fmt: skip
    flat = z.ravel()
    assert abs(flat.mean()) < 0.01 and abs(flat.std() - 1.0) < 0.01  # 4-5 standard errors
    assert abs(np.mean(flat**3)) < 0.03 and abs(np.mean(flat**4) - 3.0) < 0.06
    # quantiles: 0.5%, 2.5%, 16%, 50%, 84%, 97.5%, 99.5% of N(0, 1)
    q = np.quantile(flat, [0.005, 0.025, 0.16, 0.5, 0.84, 0.975, 0.995])
    np.testing.assert_allclose(q, [-2.576, -1.960, -0.994, 0.0, 0.994, 1.960, 2.576], atol=0.04)
    assert abs(np.corrcoef(z[:, 0], z[:, 1])[0, 1]) < 0.01
    assert abs(np.corrcoef(z[:-1, 0], z[1:, 0])[0, 1]) < 0.01


def test_log_positive_matches_libm():
    dtype = _dtype()
    rng = np.random.default_rng(2)
    decades = 300 if dtype == np.float64 else 37
    x = np.concatenate(
        [rng.uniform(0.0, 1.0, 20000), 10.0 ** rng.uniform(-decades, decades, 20000)]
    )
    x = x[x > np.finfo(dtype).tiny].astype(dtype)
    y = jax.jit(_fast.log_positive)(x)
    assert _ulps(y, np.log(x.astype(np.float64)).astype(dtype)).max() <= 2
    assert float(_fast.log_positive(jnp.asarray(1.0, dtype))) == 0.0


def test_numpy_benchmark_loop_is_the_jaxlos_loop(x64):
    """benchmarks/numpy_reference.py (written from the spec) gives jaxlos' numbers, so the
    benchmark compares like with like."""
    if not x64:
        pytest.skip("the cross-check is float64")
    import sys

    sys.path.append(str(CONFIGS.parent))  # after the installed jaxlos: benchmarks only
    from benchmarks import numpy_reference

    diff = numpy_reference.compare_with_jaxlos(CONFIGS / "case1.toml", horizon=0.01, batch=2)
    assert max(diff["rate_trace"], diff["final_state"], diff["rms_error"]) < 1e-12


@pytest.mark.slow
def test_checkpointed_simulate_same_values_and_gradients(x64):
    """checkpoint=True only changes what reverse mode stores: same metrics, and its
    gradient equals forward mode's.

    The smoothing width is 2e-3: at 1e-3 the float32 gradient moves by 2% when an
    operation rounds differently (measured between two builds an ulp apart), and forward
    and reverse mode agreed only to 1e-3, which is rounding, not a check; at 2e-3 they
    agree to 3e-7 in float32."""
    p = jaxlos.load_config(
        CONFIGS / "case2.toml",
        {
            "sim.horizon": 0.006,
            "metrics.steady_start": 0.003,
            "smoothing": dict.fromkeys(jaxlos.SITES, 2e-3),
            "pitch.reference_deg_s": {"const": 5.0},
        },
    )

    def loss(k, checkpoint):
        q = jaxlos.with_values(p, {"pitch.gains.k1": k[0], "pitch.gains.L": k[1]})
        return jaxlos.simulate(q, checkpoint=checkpoint).metrics["pitch"]["rms_error_deg_s"]

    k = jnp.asarray([120.0, 15.0], _dtype())
    np.testing.assert_array_equal(loss(k, True), loss(k, False))
    rev = jax.grad(loss)(k, True)
    fwd = jax.jacfwd(loss)(k, False)
    assert np.all(np.abs(np.asarray(fwd)) > 0)
    np.testing.assert_allclose(rev, fwd, rtol=1e-9 if x64 else 1e-5)
