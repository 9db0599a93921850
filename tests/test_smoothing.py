"""Per-site smoothing widths: the [smoothing] config table, each width at its own site,
vmapped in one compile, and the steady RMS of each site's argument in the metrics."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxlos

CONFIGS = jaxlos.shipped_configs()
SHORT = {
    "sim.horizon": 0.004,
    "metrics.steady_start": 0.002,
    "noise.gyro_std_deg_s": 0.0,
    "pitch.reference_deg_s": {"const": 5.0},
}


def _load(tmp_path, text):
    path = tmp_path / "scenario.toml"
    path.write_text(text)
    return jaxlos.load_config(path)


def test_smoothing_table_sets_each_width(tmp_path):
    p = _load(tmp_path, "[smoothing]\nsliding = 1e-3\nftdo_2 = 4.0\nstw_q = 0.5\n")
    got = {s: float(getattr(p.smoothing, s)) for s in jaxlos.SITES}
    assert got == dict(
        sliding=1e-3, ftdo_0=0.0, ftdo_1=0.0, ftdo_2=4.0, stw_d=0.0, stw_q=0.5, friction=0.0
    )
    exact = _load(tmp_path, "")
    assert all(float(getattr(exact.smoothing, s)) == 0.0 for s in jaxlos.SITES)


@pytest.mark.parametrize("site", jaxlos.SITES)
def test_negative_width_is_refused_naming_the_key(tmp_path, compile_log, site):
    with pytest.raises(jaxlos.ConfigError) as info:
        _load(tmp_path, f"[smoothing]\n{site} = -1e-3\n")
    assert info.value.key == f"smoothing.{site}" and "number >= 0" in str(info.value)
    assert len(compile_log) == 0


def test_single_eps_is_refused_naming_the_new_keys(tmp_path, compile_log):
    with pytest.raises(jaxlos.ConfigError) as info:
        _load(tmp_path, "[sim]\nsmoothing_eps = 1e-3\n")
    msg = str(info.value)
    assert info.value.key == "sim.smoothing_eps"
    assert all(f"smoothing.{s}" in msg for s in jaxlos.SITES), msg
    with pytest.raises(jaxlos.ConfigError) as info:
        _load(tmp_path, "[smoothing]\neps = 1e-3\n")
    assert info.value.key == "smoothing.eps" and "stw_q" in str(info.value)
    assert len(compile_log) == 0


def test_each_width_acts_at_its_own_site_in_one_compile(compile_log):
    """One batch: the exact model, then each site alone smoothed. Every site's width
    changes the run (it reaches a sign there), widths are leaves (one compile), and the
    run with every width 0 is the exact model of a plain `simulate`."""
    p = jaxlos.load_config(CONFIGS / "case2.toml", SHORT)
    # Case 2 has no Coulomb friction: its site is checked in tests/test_hardware.py.
    sites = tuple(s for s in jaxlos.SITES if s != "friction")
    n = len(sites)
    widths = {
        s: np.concatenate([[0.0], np.where(np.arange(n) == i, w, 0.0)])
        for i, (s, w) in enumerate(zip(sites, (1e-2, 1e-2, 1.0, 10.0, 0.5, 0.5)))
    }
    batch = jaxlos.batch(p, n + 1)
    batch = jaxlos.with_values(batch, {f"smoothing.{s}": w for s, w in widths.items()})
    before = len(compile_log)
    m = jaxlos.simulate_batch(batch, sites=True).metrics["pitch"]
    assert len(compile_log) - before >= 1
    rms = np.asarray(m["rms_error_deg_s"])
    current = np.asarray(m["rms_current_a"])
    for i, s in enumerate(sites):
        own = np.asarray(m[f"site_rms_{s}"])  # in float32 the d loop moves only its own error
        moved = (rms[i + 1] != rms[0]) or (current[i + 1] != current[0]) or (own[i + 1] != own[0])
        assert moved, f"width of {s} changed nothing"
    exact = jaxlos.simulate(p).metrics["pitch"]
    assert float(exact["rms_error_deg_s"]) == pytest.approx(float(rms[0]), rel=1e-12)
    # another set of widths: no recompile
    again = jaxlos.with_values(batch, {"smoothing.stw_q": np.full((n + 1,), 0.3)})
    count = len(compile_log)
    jaxlos.simulate_batch(again, sites=True)
    assert len(compile_log) == count


def test_site_rms_metrics():
    """The sliding site's steady RMS is the rate error's (no gyro noise: the controller
    sees the true rate); every other site of SOSMC+FTDO and of the STW loops is active
    (the friction sign's only with a friction table);
    PID has none of the rate-loop sites (0) but the same STW ones. They come only when
    asked, and leave every other metric as it is, bit for bit."""
    p = jaxlos.load_config(CONFIGS / "case2.toml", SHORT)
    m = jaxlos.simulate(p, sites=True).metrics["pitch"]
    plain = jaxlos.simulate(p).metrics["pitch"]
    assert set(m) - set(plain) == set(jaxlos.SITE_METRICS)
    for name, value in plain.items():
        assert np.array_equal(np.asarray(value), np.asarray(m[name]), equal_nan=True), name
    deg = 180.0 / np.pi
    assert float(m["site_rms_sliding"]) * deg == pytest.approx(float(m["rms_error_deg_s"]))
    for name in jaxlos.SITE_METRICS:
        if name != "site_rms_friction":  # Case 2 has no Coulomb friction: 0
            assert float(m[name]) > 0, name
    assert float(m["site_rms_friction"]) == 0.0
    q = jaxlos.load_config(CONFIGS / "case2.toml", {**SHORT, "pitch.controller": "pid"})
    mq = jaxlos.simulate(q, sites=True).metrics["pitch"]
    for s in ("sliding", "ftdo_0", "ftdo_1", "ftdo_2"):
        assert float(mq[f"site_rms_{s}"]) == 0.0, s
    assert float(mq["site_rms_stw_d"]) > 0 and float(mq["site_rms_stw_q"]) > 0


def test_gradient_of_an_rms_at_exactly_zero_is_zero_not_nan():
    """PID has no FTDO: its ``site_rms_ftdo_0`` is exactly 0 for every gain. Its tangent
    through the whole loop is 0 (a plain sqrt's would be NaN: inf times a zero tangent)."""
    p = jaxlos.load_config(CONFIGS / "case2.toml", {**SHORT, "pitch.controller": "pid"})

    def f(kp):
        q = jaxlos.with_values(p, {"pitch.gains.kp": kp})
        m = jaxlos.simulate(q, sites=True).metrics["pitch"]
        return jnp.stack([m["site_rms_ftdo_0"], m["rms_error_deg_s"]])

    g = np.asarray(jax.jacfwd(f)(jnp.asarray(120.0, jnp.result_type(p.sim.dt))))
    assert g[0] == 0.0 and np.isfinite(g[1]) and g[1] != 0.0


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_voltage_limit_has_finite_reverse_gradients_at_zero_voltage(dtype):
    """A still start commands exactly 0 V. The limit's unselected branch (the scale to
    the limit) must not poison reverse mode there: its derivative at 1e-30 overflowed
    float32, and reverse mode multiplies it by a zero cotangent (NaN)."""
    from jaxlos._motor import limit_voltage

    if dtype == jnp.float64 and not jax.config.jax_enable_x64:
        pytest.skip("float64 needs jax_enable_x64")
    motor = jaxlos.load_config(CONFIGS / "case2.toml").pitch.motor
    motor = jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), motor)

    def f(u):
        d, q = limit_voltage(motor, u[0], u[1])
        return d + 2 * q

    for u in ([0.0, 0.0], [1.0, -2.0], [300.0, 400.0]):  # off, inside, beyond the limit
        u = jnp.asarray(u, dtype)
        g = np.asarray(jax.grad(f)(u))
        assert np.all(np.isfinite(g)), (u, g)
        np.testing.assert_allclose(g, np.asarray(jax.jacfwd(f)(u)), rtol=1e-5)
    assert np.asarray(jax.grad(f)(jnp.zeros(2, dtype))) == pytest.approx([1.0, 2.0])
