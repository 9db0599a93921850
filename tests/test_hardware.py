"""Hardware effects (friction with stiction, two-mass resonance, gyro, current sensor)
checked against independent derivations: the two-mass mode's frequencies in closed form,
the breakaway torque and the Stribeck curve, the energy balance, the gyro's transfer
function and its Allan deviation (IEEE Std 952). Short horizons; one compile per loop
structure, shared through module fixtures.
"""

import dataclasses
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxlos
from jaxlos import _hardware, _plant
from jaxlos._config import ConfigError, params_from_dict

CONFIGS = Path(__file__).resolve().parent.parent / "configs"
DEG = math.pi / 180
KT = 1.5 * 4.0 * 0.0931  # the default motor's torque constant, N m / A
JB = 0.125035  # the pitch body's inertia about y (J_AN, no delta)


def _still_pitch(**pitch):
    """A pitch-mode table with a still base and no load: only what ``pitch`` adds moves."""
    return {"sim": {"mode": "pitch"}, "pitch": {"reference_deg_s": {"const": 0.0}, **pitch}}


# --- the config: every new key checked before anything compiles -------------------------

FRICTION = {"coulomb": 0.05, "stiction": 0.08, "stribeck_velocity_deg_s": 0.5}
RESONANCE = {"rotor_inertia": 0.01, "frequency_hz": 200.0, "damping_ratio": 0.03}
GYRO = {"bandwidth_hz": 500.0, "arw_deg_sqrt_h": 0.02, "bias_instability_deg_h": 0.1,
        "bias_correlation_s": 100.0, "lsb_deg_s": 0.001}  # fmt: skip


@pytest.mark.parametrize(
    "table, key, value",
    [
        ("friction", "coulomb", -0.01),
        ("friction", "stiction", 0.01),  # below coulomb
        ("friction", "stribeck_velocity_deg_s", 0.0),
        ("friction", "viscous", -1e-4),
        ("resonance", "rotor_inertia", 0.0),
        ("resonance", "damping_ratio", 0.0),
        ("resonance", "damping_ratio", -0.1),
        ("resonance", "frequency_hz", -10.0),
        ("gyro", "bandwidth_hz", 0.0),
        ("gyro", "damping", 0.0),
        ("gyro", "bias_correlation_s", 0.0),
        ("gyro", "arw_deg_sqrt_h", -0.1),
        ("gyro", "bias_instability_deg_h", -0.1),
        ("gyro", "scale_factor_error", 1.5),
        ("gyro", "lsb_deg_s", 0.0),
        ("current_sensor", "noise_std", -0.01),
        ("current_sensor", "lsb", 0.0),
        ("friction", "no_such_key", 1.0),
    ],
)
def test_out_of_range_keys_are_refused_by_name(table, key, value, no_tuning_compile):
    base = {"friction": FRICTION, "resonance": RESONANCE, "gyro": GYRO,
            "current_sensor": {"noise_std": 0.01, "lsb": 0.005}}  # fmt: skip
    with pytest.raises(ConfigError, match=rf"pitch\.{table}\.{key}"):
        params_from_dict(_still_pitch(**{table: {**base[table], key: value}}), "t.toml")


def test_resonance_by_stiffness_or_frequency_not_both_not_neither(no_tuning_compile):
    both = {"rotor_inertia": 0.01, "stiffness": 1e4, "damping": 1.0, "frequency_hz": 100.0,
            "damping_ratio": 0.02}  # fmt: skip
    for bad in (both, {"rotor_inertia": 0.01}):
        with pytest.raises(ConfigError, match=r"either stiffness and damping"):
            params_from_dict(_still_pitch(resonance=bad))
    with pytest.raises(ConfigError, match=r"pitch\.resonance\.stiffness.*> 0"):
        params_from_dict(_still_pitch(resonance={"rotor_inertia": 0.01, "stiffness": -1.0,
                                                 "damping": 1.0}))  # fmt: skip


def test_resonance_by_frequency_gives_its_stiffness_and_damping():
    r = params_from_dict(_still_pitch(resonance=RESONANCE)).pitch.hardware.resonance
    Jm, Jr = 0.01, 0.01 * JB / (0.01 + JB)
    np.testing.assert_allclose(np.sqrt(r.stiffness * (1 / Jm + 1 / JB)), 2 * np.pi * 200.0)
    np.testing.assert_allclose(r.damping / (2 * np.sqrt(r.stiffness * Jr)), 0.03)


def test_scalar_friction_is_the_viscous_only_case():
    old = params_from_dict(_still_pitch(friction=2e-4)).pitch
    new = params_from_dict(_still_pitch(friction={"viscous": 2e-4})).pitch
    assert float(old.friction) == float(new.friction) == 2e-4
    assert not old.hardware.friction.on and new.hardware.friction.on
    assert float(new.hardware.friction.coulomb) == float(new.hardware.friction.stiction) == 0


def test_paper_configs_have_every_effect_off():
    for name in ("case1", "case2", "realistic", "two_axis"):
        p = jaxlos.load_config(CONFIGS / f"{name}.toml")
        for axis in ("pitch", "yaw"):
            hw = p.axis(axis).hardware
            assert not any(e.on for e in (hw.friction, hw.resonance, hw.gyro, hw.current_sensor))
        assert _hardware.noise_per_axis(p) == 0


# --- friction ----------------------------------------------------------------------------


def _friction(dtype):
    f = FRICTION
    return _hardware.Friction(*(jnp.asarray(v, dtype) for v in (
        f["coulomb"], f["stiction"], f["stribeck_velocity_deg_s"] * DEG)), on=True)  # fmt: skip


@pytest.mark.parametrize("eps", [0.0, 1e-4])
def test_friction_opposes_motion_and_follows_its_curve(eps):
    dtype = jnp.zeros(()).dtype
    f = _friction(dtype)
    w = jnp.asarray(
        np.concatenate([-np.geomspace(1e-6, 10, 200), [0.0], np.geomspace(1e-6, 10, 200)]), dtype
    )
    T = _hardware.friction_torque(f, w, eps)
    assert np.all(np.asarray(T * w) >= 0)  # power into friction: never negative
    assert float(_hardware.friction_torque(f, jnp.zeros((), dtype))) == 0.0
    if eps == 0:  # Stribeck curve, an independent evaluation
        ws = FRICTION["stribeck_velocity_deg_s"] * DEG
        x = np.abs(np.asarray(w, np.float64))
        curve = 0.05 + 0.03 * np.exp(-((x / ws) ** 2))
        np.testing.assert_allclose(np.abs(T), np.where(x > 0, curve, 0.0), rtol=1e-6)


def _integrate_mechanics(params, x0, n, dt):
    """Free mechanics (currents held at zero, no voltages): RK4 of the plant's joint (and
    rotor) states at step ``dt``; returns the states after each step."""
    zero = jnp.zeros_like(x0.rate)

    def f(tau, x):
        d = _plant.derivative(params, x, (zero[0],), (zero[0],), _plant.exogenous(params, tau))
        return dataclasses.replace(d, i_d=(zero[0],), i_q=(zero[0],))

    def body(x, i):
        xs = _plant.unstack(x)
        xs = _plant.rk4(lambda tau, y: f(i * dt + tau, y), xs, dt)
        x = _plant.stack(xs)
        return x, x

    return jax.lax.scan(body, x0, jnp.arange(n))[1]


def _energy(params, xs):
    hw = params.pitch.hardware
    E = 0.5 * JB * xs.rate[:, 0] ** 2
    if hw.resonance.on:
        r = hw.resonance
        E = (
            E
            + 0.5 * r.rotor_inertia * xs.rotor_rate[:, 0] ** 2
            + 0.5 * r.stiffness * xs.twist[:, 0] ** 2
        )
    return np.asarray(E)


@pytest.mark.parametrize("resonance", [False, True])
@pytest.mark.parametrize("eps", [0.0, 2e-4])
def test_friction_never_adds_energy(resonance, eps):
    extra = (
        {"resonance": {"rotor_inertia": 0.02, "stiffness": 2000.0, "damping": 0.2}}
        if resonance
        else {}
    )
    table = _still_pitch(friction=FRICTION, **extra)
    params = params_from_dict({**table, "smoothing": {"friction": eps}})
    params = jaxlos.cast(params, jnp.float64)
    x0 = _plant.initial_state(params, jnp.float64)
    x0 = dataclasses.replace(x0, rate=x0.rate + 0.05)
    if resonance:
        x0 = dataclasses.replace(x0, rotor_rate=x0.rotor_rate + 0.05)
    dt = 5e-5
    xs = _integrate_mechanics(params, x0, 4000, dt)
    E = np.concatenate(
        [_energy(params, jax.tree_util.tree_map(lambda a: a[None], x0)), _energy(params, xs)]
    )
    # Exact sign: once stopped the rate chatters by one step's friction impulse at most.
    slack = 0.5 * JB * (0.08 * dt / JB) ** 2 * 4 if eps == 0 else 1e-15
    assert np.all(np.diff(E) <= slack + 1e-12 * E[0])
    assert E[-1] < 0.05 * E[0]  # and it does stop


def test_breakaway_at_stiction_on_a_slow_torque_ramp():
    """A body at rest under a slowly growing torque T(t) stays put until T reaches the
    stiction level Fs, then breaks away. Past Fs it gains ``w = int (T - Fs) dt / J``
    (the Stribeck drop is negligible while ``w << ws``), so the torque when ``|w|`` first
    passes ``w1`` is ``Fs + sqrt(2 J w1 dT/dt)``: Fs is read back from that."""
    ramp = {"steps": [{"amp": -0.16, "t0": 0.0, "rise": 2.0}]}  # load opposes: -T drives
    params = params_from_dict(_still_pitch(friction=FRICTION, load_torque=ramp))
    params = jaxlos.cast(params, jnp.float64)
    dt, w1 = 5e-5, 1e-3
    xs = _integrate_mechanics(params, _plant.initial_state(params, jnp.float64), 30000, dt)
    w = np.asarray(xs.rate[:, 0])
    moving = np.nonzero(np.abs(w) > w1)[0]
    assert len(moving), "never broke away"
    t = (moving[0] + 1) * dt
    torque = lambda t: -float(_plant.exogenous(params, jnp.asarray(t)).load[0])  # noqa: E731
    slope = (torque(t + 1e-3) - torque(t - 1e-3)) / 2e-3
    breakaway = torque(t) - np.sqrt(2 * JB * w1 * slope)
    np.testing.assert_allclose(breakaway, FRICTION["stiction"], rtol=0.01)
    stuck = np.abs(w[: int(0.9 * moving[0])])
    assert stuck.max() < FRICTION["stiction"] * dt / JB  # stuck before: one step's impulse


@pytest.fixture(scope="module")
def sliding():
    """PID holding constant joint rates against friction: the motor torque at steady
    sliding, one variant per rate."""
    rates = np.array([0.1, 0.3, 0.5, 1.0, 2.0, 6.0])  # deg/s, around ws = 0.5
    table = _still_pitch(friction=FRICTION, controller="pid")
    table["sim"].update(horizon=0.3)
    p = jaxlos.load_batch(table, {"pitch.reference_deg_s.const": rates})
    r = jaxlos.simulate_batch(p, trace_every=1)  # every sample: i_q chatters sample to sample
    return rates, r.traces


def test_steady_sliding_reproduces_the_stribeck_curve(sliding):
    _, tr = sliding
    late = slice(tr.time.shape[1] // 2, None)
    w = np.asarray(tr.rate[:, late, 0]).mean(axis=1)
    torque = KT * np.asarray(tr.i_q[:, late, 0]).mean(axis=1)
    ws = FRICTION["stribeck_velocity_deg_s"] * DEG
    curve = 0.05 + 0.03 * np.exp(-((w / ws) ** 2)) + 7.403e-5 * w
    np.testing.assert_allclose(torque, curve, rtol=1e-3)
    assert np.all(np.asarray(tr.rate[:, late, 0]).std(axis=1) < 0.02 * np.abs(w))  # steady


# --- two-mass resonance ------------------------------------------------------------------

JM, K, C = 0.05, 5000.0, 0.5  # separated resonance and anti-resonance; light damping


def test_two_mass_seen_from_the_motor_torque():
    """Torque -> rotor rate of the plant's linearization (body free): resonance at
    sqrt(k (1/Jm + 1/Jb)), anti-resonance at sqrt(k / Jb)."""
    table = _still_pitch(resonance={"rotor_inertia": JM, "stiffness": K, "damping": C})
    table["pitch"]["friction"] = 0.0
    params = jaxlos.cast(params_from_dict(table), jnp.float64)
    x0 = _plant.initial_state(params, jnp.float64)
    exo = _plant.exogenous(params, jnp.zeros(()))
    z = (jnp.zeros(()),)

    def f(v, iq):  # v = (body rate, twist, rotor rate)
        x = dataclasses.replace(x0, rate=v[:1], twist=v[1:2], rotor_rate=v[2:], i_q=iq[None])
        d = _plant.derivative(params, _plant.unstack(x), z, z, exo)
        return jnp.stack([d.rate[0], d.twist[0], d.rotor_rate[0]])

    v0 = jnp.zeros(3)
    A = np.asarray(jax.jacfwd(f, 0)(v0, jnp.zeros(())))
    B = np.asarray(jax.jacfwd(f, 1)(v0, jnp.zeros(()))) / KT  # per N m
    w = 2 * np.pi * np.geomspace(10, 200, 20001)
    H = np.array([np.linalg.solve(1j * wi * np.eye(3) - A, B)[2] for wi in w])
    g = np.abs(H)
    peak, notch = w[np.argmax(g)], w[np.argmin(g)]
    np.testing.assert_allclose(peak, np.sqrt(K * (1 / JM + 1 / JB)), rtol=0.005)
    np.testing.assert_allclose(notch, np.sqrt(K / JB), rtol=0.005)


def test_two_mass_freqresp_finds_resonance_and_anti_resonance(tmp_path):
    """`jaxlos freqresp` (PID at small gains, small amplitude) measures the body's rate
    (the gyro is on the body), so from a load torque on the body: the resonance at
    sqrt(k (1/Jm + 1/Jb)) and the anti-resonance at sqrt(k / Jm), the zero of
    ``(Jm s^2 + c s + k) / (s (Jm Jb s^2 + (Jm + Jb)(c s + k)))`` (the body-side dual of
    the motor side's sqrt(k / Jb))."""
    from jaxlos import freqresp

    cfg = tmp_path / "two_mass.toml"
    cfg.write_text(
        '[sim]\nmode = "pitch"\ncurrent_loop_hz = 20000\nrate_loop_hz = 2000\n'
        '[pitch]\ncontroller = "pid"\ngains = { kp = 0.5, ki = 0.5, kd = 0.0 }\n'
        f"[pitch.resonance]\nrotor_inertia = {JM}\nstiffness = {K}\ndamping = {C}\n"
    )
    r = freqresp.run_freqresp(cfg, input="load", controllers=["pid"], freqs="46:66:36",
                              amps=[0.01], still=True, plots=False, settle_s=0.6,
                              measure_s=0.1)  # fmt: skip
    f, g = np.asarray(r.table["freq_hz"]), np.asarray(r.table["gain_db"])
    assert np.all(np.isfinite(g))
    resonance = np.sqrt(K * (1 / JM + 1 / JB)) / (2 * np.pi)
    anti = np.sqrt(K / JM) / (2 * np.pi)
    np.testing.assert_allclose(f[np.argmax(g)], resonance, rtol=0.02)
    np.testing.assert_allclose(f[np.argmin(g)], anti, rtol=0.02)
    assert g.max() - g.min() > 30  # a sharp mode, not a flat curve


# --- gyro ----------------------------------------------------------------------------------

BW, ZETA, SCALE = 300.0, 0.6, 0.01


@pytest.fixture(scope="module")
def gyro_bode():
    freqs = np.array([30.0, 150.0, 300.0, 600.0, 900.0])
    table = _still_pitch(controller="pid", gyro={"bandwidth_hz": BW, "damping": ZETA,
                                                 "scale_factor_error": SCALE})  # fmt: skip
    table["sim"].update(horizon=0.06)
    # A load torque moves the body's inertial rate (a base rate would not: the gimbal
    # isolates the body from it).
    table["pitch"]["load_torque"] = {"sines": [{"amp": 0.5, "freq_hz": 1.0}]}
    p = jaxlos.load_batch(table, {"pitch.load_torque.sines.0.freq_hz": freqs})
    return freqs, jaxlos.simulate_batch(p, trace_every=1).traces


def _phasor(t, y, f):
    X = np.stack([np.ones_like(t), t, np.cos(2 * np.pi * f * t), np.sin(2 * np.pi * f * t)], 1)
    c = np.linalg.lstsq(X, y, rcond=None)[0]
    return c[2] - 1j * c[3]


def test_gyro_bode_matches_its_transfer_function(gyro_bode):
    freqs, tr = gyro_bode
    wn = 2 * np.pi * BW
    for i, f in enumerate(freqs):
        t = np.asarray(tr.time[i])
        keep = t > 0.02
        H = _phasor(t[keep], np.asarray(tr.rate_meas[i, keep, 0]), f) / _phasor(
            t[keep], np.asarray(tr.rate[i, keep, 0]), f
        )
        s = 2j * np.pi * f
        expected = (1 + SCALE) * wn**2 / (s * s + 2 * ZETA * wn * s + wn**2)
        np.testing.assert_allclose(abs(H), abs(expected), rtol=0.005)
        assert abs(np.angle(H / expected, deg=True)) < 0.5


def test_allan_deviation_of_a_still_gyro():
    """ARW: slope -1/2 with sigma(1 s) = N / 60 deg/s; bias instability: the plateau near
    tau ~ 2 Tc at 0.664 B (IEEE Std 952); each within 10%."""
    N, B, Tc, Ts = 0.06, 36.0, 1.0, 2e-3  # deg/sqrt(h), deg/h, s, s
    table = _still_pitch(gyro={"arw_deg_sqrt_h": N, "bias_instability_deg_h": B,
                               "bias_correlation_s": Tc})  # fmt: skip
    g = jaxlos.cast(params_from_dict(table), jnp.float64).pitch.hardware.gyro
    out = np.asarray(_hardware.still_gyro(g, Ts, 500_000, seed=3, dtype=jnp.float64)) / DEG
    taus, sig = _hardware.allan_deviation(out, Ts, np.geomspace(Ts, 150.0, 60))
    short = taus <= 0.02
    slope = np.polyfit(np.log(taus[short]), np.log(sig[short]), 1)[0]
    assert abs(slope + 0.5) < 0.05
    arw = np.median(sig[short] * np.sqrt(taus[short]))
    np.testing.assert_allclose(arw, N / 60, rtol=0.10)
    near = (taus > 0.8 * Tc) & (taus < 5 * Tc)
    np.testing.assert_allclose(sig[near].max(), 0.664 * B / 3600, rtol=0.10)


def test_allan_deviation_of_white_noise_is_its_formula():
    """The estimator itself: white noise of std s per sample gives s sqrt(Ts / tau)."""
    Ts, s = 0.01, 2.0
    x = np.random.default_rng(0).normal(0, s, 200_000)
    taus, sig = _hardware.allan_deviation(x, Ts, [0.01, 0.1, 1.0])
    np.testing.assert_allclose(sig, s * np.sqrt(Ts / taus), rtol=0.05)


# --- every effect on: the shipped scenario, batched and differentiated -------------------


@pytest.fixture(scope="module")
def hardware_batch():
    values = {"pitch.friction.coulomb": np.array([0.05, 0.07]),
              "pitch.resonance.frequency_hz": np.array([200.0, 250.0]),
              "pitch.gyro.arw_deg_sqrt_h": np.array([0.02, 0.1]),
              "pitch.current_sensor.noise_std": np.array([0.01, 0.05])}  # fmt: skip
    p = jaxlos.load_batch(
        CONFIGS / "hardware.toml", values, {"sim.horizon": 0.01, "metrics.steady_start": 0.005}
    )
    return p, jaxlos.simulate_batch(p, trace_every=1, sites=True)


def test_hardware_scenario_runs_batched_with_every_effect(hardware_batch):
    p, r = hardware_batch
    assert np.asarray(p.pitch.hardware.friction.coulomb).tolist() == [0.05, 0.07]
    m = r.metrics["pitch"]
    assert np.all(np.asarray(m["diverged"]) == 0)
    assert np.all(np.asarray(m["site_rms_friction"]) > 0)  # the new smoothing site
    meas = np.asarray(r.traces.rate_meas[..., 0])
    lsb = 0.001 * DEG
    np.testing.assert_allclose(meas / lsb, np.round(meas / lsb), atol=1e-6)  # quantized
    assert not np.allclose(meas[0], meas[1])  # the variants differ
    # the friction sign's smoothing width is a leaf that reaches the loop: no recompile
    wide = jaxlos.with_values(p, {"smoothing.friction": np.full((2,), 1e-2)})
    m2 = jaxlos.simulate_batch(wide, trace_every=1).metrics["pitch"]
    assert not np.allclose(np.asarray(m2["rms_current_a"]), np.asarray(m["rms_current_a"]))


def test_hardware_leaves_are_differentiable():
    p = jaxlos.load_config(
        CONFIGS / "hardware.toml",
        {"sim.horizon": 0.004, "metrics.steady_start": 0.002, "pitch.gyro.lsb_deg_s": 1e-9},
    )
    k0 = p.pitch.hardware.resonance.stiffness

    def rms(scale):
        q = jaxlos.with_values(
            p,
            {
                "pitch.hardware.resonance.stiffness": k0 * scale,
                "pitch.hardware.friction.coulomb": 0.07 * scale,
            },
        )
        return jaxlos.simulate(q).metrics["pitch"]["rms_current_a"]

    d = jax.jacfwd(rms)(jnp.asarray(1.0))
    assert np.isfinite(float(d)) and float(d) != 0.0


def test_sensed_current_noise_and_quantization():
    c = _hardware.CurrentSensor(jnp.asarray(0.02), jnp.asarray(0.005), on=True, noisy=True,
                                quantized=True)  # fmt: skip
    draws = jnp.asarray(np.random.default_rng(1).normal(size=100_000))
    seen = np.asarray(_hardware.sensed_current(c, jnp.asarray(1.2345), draws))
    np.testing.assert_allclose(seen / 0.005, np.round(seen / 0.005), atol=1e-9)
    np.testing.assert_allclose(seen.mean(), 1.2345, atol=5e-4)
    np.testing.assert_allclose(seen.std(), np.sqrt(0.02**2 + 0.005**2 / 12), rtol=0.03)


def test_two_axis_mode_runs_every_effect_on_yaw():
    """The yaw axis' path (its stator is the base; the pitch axis without effects keeps
    its rotor states at rest) compiles and runs; a yaw mode far above the loop's bandwidth
    leaves the yaw rate error near the rigid gimbal's."""
    hw = jaxlos.read_toml(CONFIGS / "hardware.toml")["pitch"]
    over = {"sim.horizon": 0.02, "metrics.steady_start": 0.01, "noise.gyro_std_deg_s": 0.0}
    yaw = {f"yaw.{t}": hw[t] for t in ("friction", "gyro", "current_sensor")}
    yaw["yaw.resonance"] = {"rotor_inertia": 0.004, "frequency_hz": 2000.0, "damping_ratio": 0.3}
    rigid = jaxlos.simulate(jaxlos.load_config(CONFIGS / "two_axis.toml", over)).metrics
    built = jaxlos.load_config(CONFIGS / "two_axis.toml", {**over, **yaw})
    built = jaxlos.simulate(built, sites=True).metrics
    assert int(built["yaw"]["diverged"]) == 0 and int(built["pitch"]["diverged"]) == 0
    assert (
        float(built["yaw"]["site_rms_friction"]) > 0
        and float(built["pitch"]["site_rms_friction"]) == 0
    )
    assert (
        float(built["yaw"]["rms_error_deg_s"]) < 3 * float(rigid["yaw"]["rms_error_deg_s"]) + 0.05
    )
