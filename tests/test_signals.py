"""Time signals: the chirp term against its independent formula, and every signal kind
reachable from a config (load torque, base rate, reference)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxlos
from jaxlos import _signals

CONFIGS = jaxlos.shipped_configs()
CHIRP = {"amp": 0.2, "f0_hz": 1.0, "f1_hz": 40.0, "t0": 0.05, "duration": 0.5}


def _chirp_reference(t, amp, f0, f1, t0, duration):
    """Linear sweep written from its definition: phase = 2 pi int f, f(tau) = f0 + (f1 -
    f0) tau / duration on [0, duration], f1 after; zero before t0."""
    tau = t - t0
    k = (f1 - f0) / duration
    sweep = 2 * np.pi * (f0 * tau + 0.5 * k * tau**2)
    end = 2 * np.pi * (f0 * duration + 0.5 * k * duration**2)
    held = end + 2 * np.pi * f1 * (tau - duration)
    phase = np.where(tau <= duration, sweep, held)
    return np.where(tau < 0, 0.0, amp * np.sin(phase))


def _signal(table):
    p = jaxlos.params_from_dict(
        jaxlos.merge(jaxlos.read_toml(CONFIGS / "case2.toml"), {"pitch.load_torque": table})
    )
    return p.pitch.load


def test_chirp_matches_its_definition_and_its_rate_is_exact(x64):
    sig = _signal({"const": 0.1, "sines": [], "steps": [], "chirps": [CHIRP]})
    t = np.linspace(0.0, 0.8, 4001)
    got = jax.vmap(lambda tt: _signals.value(sig, tt))(jnp.asarray(t))
    want = 0.1 + _chirp_reference(t, **{k.replace("_hz", ""): v for k, v in CHIRP.items()})
    np.testing.assert_allclose(got, want, atol=1e-9 if x64 else 2e-5)
    # the frequency sweeps up and holds at f1: half-periods shrink to 1 / (2 f1)
    crossings = t[t > 0.06][np.flatnonzero(np.diff(np.sign(want[t > 0.06] - 0.1)))]
    half_periods = np.diff(crossings)
    assert half_periods[-5:].mean() == pytest.approx(1 / (2 * CHIRP["f1_hz"]), rel=0.02)
    assert half_periods[0] > 2.5 * half_periods[-1]
    # rate by jvp equals a central difference inside the sweep
    h = 1e-6 if x64 else 1e-3
    for tt in (0.1, 0.3, 0.68):  # in the sweep and past it
        _, rate = _signals.value_and_rate(sig, jnp.asarray(tt))
        fd = _signals.value(sig, jnp.asarray(tt + h)) - _signals.value(sig, jnp.asarray(tt - h))
        np.testing.assert_allclose(rate, fd / (2 * h), rtol=1e-5 if x64 else 2e-2)


def test_chirp_config_errors_name_the_key():
    with pytest.raises(jaxlos.ConfigError, match=r"pitch\.load_torque\.chirps\.0\.duration"):
        _signal({"chirps": [dict(CHIRP, duration=0.0)]})
    with pytest.raises(jaxlos.ConfigError, match=r"pitch\.load_torque\.chirps\.0\.f_hz"):
        _signal({"chirps": [dict(CHIRP, f_hz=3.0)]})
    table = jaxlos.merge(
        jaxlos.read_toml(CONFIGS / "case1.toml"),
        {"yaw.prescribed_rate_deg_s": {"chirps": [CHIRP]}},
    )
    with pytest.raises(jaxlos.ConfigError, match=r"yaw\.prescribed_rate_deg_s\.chirps"):
        jaxlos.params_from_dict(table)


@pytest.mark.parametrize("key", ["pitch.load_torque", "base.q_deg_s", "pitch.reference_deg_s"])
def test_chirp_drives_the_loop(key):
    """A chirp in the load, the base rate or the reference changes the run (and it stays
    finite): the term reaches the plant or the controller from each place."""
    over = {"sim.horizon": 0.02, "metrics.steady_start": 0.01, "noise.gyro_std_deg_s": 0.0}
    base = jaxlos.load_config(CONFIGS / "case2.toml", dict(over, **{key: {"const": 0.0}}))
    # const 0 in both runs: Case 2's 60 deg/s reference saturates the motor, hiding the rest
    table = {"const": 0.0, "chirps": [dict(CHIRP, amp=5.0 if "deg_s" in key else 0.5, t0=0.0)]}
    chirped = jaxlos.load_config(CONFIGS / "case2.toml", dict(over, **{key: table}))
    a = np.asarray(jaxlos.simulate(base, trace_every=5).traces.rate)
    b = np.asarray(jaxlos.simulate(chirped, trace_every=5).traces.rate)
    assert np.all(np.isfinite(b)) and np.abs(b - a).max() > 1e-6  # rad/s; rounding is ~1e-16
