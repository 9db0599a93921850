"""LOS pointing metrics: the in-scan accumulators against numpy on the traces."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxlos
from jaxlos import _metrics

CASE1 = jaxlos.shipped_configs() / "case1.toml"
SHORT = {"sim.horizon": 0.12, "metrics.steady_start": 0.04}


def _numpy_los(time, error, Ts, steady_start):
    """LOS error = running integral (sum of Ts e) from the steady window's start; jitter =
    RMS about its least-squares line, peak = half its peak-to-peak (both in urad)."""
    steady = time >= steady_start
    theta = np.cumsum(Ts * error[steady])
    tau = time[steady] - steady_start
    residual = theta - np.polyval(np.polyfit(tau, theta, 1), tau)
    return 1e6 * np.sqrt(np.mean(residual**2)), 1e6 * 0.5 * (theta.max() - theta.min())


@pytest.mark.parametrize("controller", ["pid", "sosmc_ftdo"])
def test_los_metrics_match_numpy_on_traces(controller, x64):
    """Case 1 (base motion, noise, mass unbalance): the scan's LOS metrics are numpy's
    detrended RMS and half peak-to-peak of the integrated true rate error."""
    params = jaxlos.load_config(CASE1, {**SHORT, "pitch.controller": controller})
    result = jaxlos.simulate(params, trace_every=1)
    tr = jax.device_get(result.traces)
    error = np.asarray(tr.rate_ref[:, 0] - tr.rate[:, 0], float)
    Ts = float(params.sim.rate_period)
    jitter, peak = _numpy_los(np.asarray(tr.time, float), error, Ts, float(params.sim.steady_start))
    m = result.metrics["pitch"]
    # float32: the detrended variance comes from running sums, which cancel (about 1%)
    rtol = 1e-9 if x64 else 2e-2
    assert jitter > 0.01 and peak > jitter  # something to measure
    np.testing.assert_allclose(float(m["los_jitter_urad"]), jitter, rtol=rtol)
    np.testing.assert_allclose(float(m["los_peak_urad"]), peak, rtol=rtol)
    assert "los_jitter_urad" in jaxlos.METRICS and "los_peak_urad" in jaxlos.METRICS


def test_jitter_survives_a_drift_a_million_times_larger(x64):
    """A drift of 1 rad/s under 1 urad of jitter: the recursive residuals keep the
    jitter (the textbook S_yy - S_xy^2 / S_xx of the same sums would lose it)."""
    if not x64:
        pytest.skip("float64 check")
    Ts, n = 1e-4, 5000
    t = Ts * np.arange(n)
    rng = np.random.default_rng(1)
    theta_true = 1.0 * t + 1e-6 * np.sin(2 * np.pi * 37 * t) + 2e-7 * rng.standard_normal(n)
    increments = np.diff(theta_true, prepend=0.0)  # theta = cumsum of the increments
    los = _metrics.init(jnp.zeros(()).dtype).los

    def body(acc, x):
        return _metrics._update_los(acc, jnp.asarray(True), *x), None

    los, _ = jax.lax.scan(body, los, (jnp.asarray(t), jnp.asarray(increments)))
    residual = theta_true - np.polyval(np.polyfit(t, theta_true, 1), t)
    expected = np.sqrt(np.mean(residual**2))
    np.testing.assert_allclose(float(np.sqrt(los.sse / los.n)), expected, rtol=1e-6)
    assert expected > 5e-7  # the jitter is there to find


def test_los_jitter_has_a_finite_gradient():
    """d jitter / d k1 through the scan: finite (the guarded divisions at n < 3) and not
    zero (a zero reference: no saturated start, whose clip has a zero derivative)."""
    params = jaxlos.load_config(
        CASE1,
        {"sim.horizon": 0.02, "metrics.steady_start": 0.01, "pitch.reference_deg_s.const": 0.0},
    )

    def jitter(k1):
        p = jaxlos.with_values(params, {"pitch.gains.k1": k1})
        return jaxlos.simulate(p).metrics["pitch"]["los_jitter_urad"]

    g = jax.grad(jitter)(jnp.asarray(120.0))
    assert np.isfinite(float(g)) and float(g) != 0.0


def test_los_metrics_reach_the_table_and_the_objective_terms():
    """The reproduce / simulate table and the tuning job's metric terms take them from
    jaxlos.METRICS."""
    from jaxlos.tuning._job import OBJECTIVE_METRICS

    from jaxlos.commands import metrics_table

    row = {k: 1.0 for k in jaxlos.METRICS}
    header = metrics_table({"pid": {"pitch": row}}).splitlines()[0]
    assert "los_jitter_urad" in header and "los_peak_urad" in header
    assert {"los_jitter_urad", "los_peak_urad"} <= set(OBJECTIVE_METRICS)
