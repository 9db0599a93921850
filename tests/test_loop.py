"""The simulator as a JAX program: jit = eager, vmap = loop, float32 ~ float64, no
recompilation when only values change, seeds, and divergence flagged per variant.

Compiled functions are shared: one batch (and its stand-alone variants) serves the
vmap, seed and divergence tests; one two-axis step serves the eager and scan tests.
"""

import json
import os
import subprocess
import sys
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxlos
from jaxlos import _anchor as anchor

CONFIGS = jaxlos.shipped_configs()
CASE1, CASE2 = CONFIGS / "case1.toml", CONFIGS / "case2.toml"
SHORT = {"sim.horizon": 0.1, "metrics.steady_start": 0.05}  # 1000 rate-loop samples
TRACE_EVERY = 10


def _leaves_close(a, b, rtol, atol, what=""):
    la, ta = jax.tree_util.tree_flatten(jax.device_get(a))
    lb, tb = jax.tree_util.tree_flatten(jax.device_get(b))
    assert ta == tb, what
    for x, y in zip(la, lb):
        np.testing.assert_allclose(
            np.asarray(x, float), np.asarray(y, float), rtol=rtol, atol=atol, equal_nan=True,
            err_msg=what,
        )  # fmt: skip


def _variant(batched, k):
    return jax.tree_util.tree_map(lambda x: x[k], batched)


def _tol(x64):
    return dict(rtol=1e-9, atol=1e-9) if x64 else dict(rtol=2e-3, atol=2e-4)


# --- one batch, four variants, one of them blowing up ----------------------------------

# 0: Case 2 as given; 1: a motor inductance so small that RK4 at 20 kHz is unstable
# (NaN); 2: other gain, seed, load, inertia; 3: a runaway threshold (30 deg/s) below
# the 60 deg/s reference, so the flag trips while everything stays finite.
VARIANTS = {
    "motor.L": [0.004, 1e-7, 0.004, 0.004],
    "pitch.gains.k1": [120.0, 120.0, 200.0, 120.0],
    "pitch.gains.L": [15.0, 15.0, 40.0, 15.0],
    "sim.seed": [0, 0, 3, 1],
    "pitch.load_torque.const": [0.35, 0.35, 0.5, 0.35],
    "plant.inertia_scale": [1.0, 1.0, 1.2, 1.0],
    "metrics.diverge_rate_deg_s": [3000.0, 3000.0, 3000.0, 30.0],
}
DIVERGED = [False, True, False, True]


@pytest.fixture(scope="module")
def batch_run():
    table = jaxlos.read_toml(CASE2)
    arrays = {k: np.asarray(v) for k, v in VARIANTS.items()}
    params = jaxlos.params_from_dict(jaxlos.merge(table, {**SHORT, **arrays}), CASE2)
    reference = jaxlos.load_config(CASE2, SHORT)
    assert reference.sim.gyro_noise  # the noisy configuration
    batched = jaxlos.batch(params, len(DIVERGED), reference)
    result = jaxlos.simulate_batch(batched, trace_every=TRACE_EVERY)
    singles = [
        jaxlos.simulate(_variant(batched, k), trace_every=TRACE_EVERY) for k in range(len(DIVERGED))
    ]
    return batched, result, singles


def test_vmap_equals_python_loop(batch_run, x64):
    """simulate_batch = simulate of each variant, for metrics, traces and final state."""
    _, result, singles = batch_run
    for k, single in enumerate(singles):
        if k == 1:
            continue  # the NaN run: checked through its flag below
        _leaves_close(_variant(result, k), single, **_tol(x64), what=f"variant {k}")


def test_diverged_variant_is_flagged_and_the_rest_kept(batch_run):
    _, result, singles = batch_run
    metrics = jax.device_get(result.metrics)["pitch"]
    np.testing.assert_array_equal(np.asarray(metrics["diverged"], bool), DIVERGED)
    assert not np.all(np.isfinite(np.asarray(result.final_state.plant.rate[1])))
    meaningless = ("settling_time_s", "saturated_fraction", "observer_convergence_s")
    for k, diverged in enumerate(DIVERGED):
        for name, value in metrics.items():
            if diverged and name in meaningless:  # NaN: no number that reads as a result
                assert np.isnan(value[k]), (k, name)
            elif not diverged:
                assert np.isfinite(value[k]), (k, name)
    for k, single in enumerate(singles):
        assert bool(single.metrics["pitch"]["diverged"]) == DIVERGED[k]
    # variants differ from each other (the batch is not one run repeated)
    assert metrics["rms_error_deg_s"][0] != metrics["rms_error_deg_s"][2]
    assert metrics["rms_error_deg_s"][0] != metrics["rms_error_deg_s"][3]


SPREAD = """
import json, os, sys
import jax
import numpy as np
jax.config.update("jax_enable_x64", os.environ.get("JAXLOS_TEST_X64", "1") != "0")
import jaxlos
from jaxlos import _devices
case, out, devices = sys.argv[1], sys.argv[4], int(sys.argv[5])
assert jax.device_count() == devices, jax.devices()
if sys.argv[6] != "none":
    assert _devices.loops_are_one_kernel()
    _devices.CHUNK_PER_DEVICE, _devices.MIN_PASSES = int(sys.argv[6]), 1
variants, short = json.loads(sys.argv[2]), json.loads(sys.argv[3])
arrays = {k: np.asarray(v) for k, v in variants.items()}
params = jaxlos.params_from_dict(jaxlos.merge(jaxlos.read_toml(case), {**short, **arrays}), case)
size = len(variants["sim.seed"])
assert _devices.pass_size(size) == int(sys.argv[7]), _devices.pass_size(size)
batched = jaxlos.batch(params, size, jaxlos.load_config(case, short))
result = jaxlos.simulate_batch(batched)
m = result.metrics["pitch"]
assert len(m["rms_error_deg_s"].sharding.device_set) == devices, m["rms_error_deg_s"].sharding
np.savez(out, **{k: np.asarray(v) for k, v in m.items()})
"""


@pytest.mark.slow
@pytest.mark.parametrize(
    "devices, chunk_per_device, chunk",
    [(2, "none", 4), (2, "1", 2), (3, "1", 3)],
    ids=["two-devices", "two-devices-in-passes-of-2", "three-devices-padded-passes-of-3"],
)
def test_batch_spread_and_chunked_equals_one_pass(
    batch_run, x64, tmp_path, devices, chunk_per_device, chunk
):
    """`simulate_batch` splits the variants over the jax devices and, where each loop is
    compiled as one kernel (the command's XLA setting), runs them in passes of
    `_devices.CHUNK_PER_DEVICE` per device, padding the last pass (in a subprocess with
    forced host devices and a small chunk): the metrics are those of one pass on one
    device, and the diverged variant is flagged there too."""
    out = tmp_path / "spread.npz"
    flags = [f"--xla_force_host_platform_device_count={devices}"]
    if chunk_per_device != "none":
        flags.append(
            "--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=1000000000"
        )
    env = dict(os.environ, XLA_FLAGS=" ".join(flags))
    args = [str(CASE2), json.dumps(VARIANTS), json.dumps(SHORT), str(out), str(devices)]
    subprocess.run(
        [sys.executable, "-c", SPREAD, *args, chunk_per_device, str(chunk)],
        env=env,
        check=True,
        timeout=600,
    )
    spread = np.load(out)
    mine = jax.device_get(batch_run[1].metrics)["pitch"]
    assert sorted(spread.files) == sorted(mine)
    np.testing.assert_array_equal(np.asarray(spread["diverged"], bool), DIVERGED)
    # A diverged variant's other metrics depend on the sample where its state overflowed,
    # which the rounding of a pass's vectorized or scalar code can move by one.
    kept = ~np.asarray(DIVERGED)
    for name, value in mine.items():
        np.testing.assert_allclose(
            spread[name][kept], np.asarray(value)[kept], **_tol(x64), err_msg=name
        )


def test_pass_sizes(monkeypatch):
    """Passes only where loops are one kernel and the batch fills `MIN_PASSES` of them;
    then as few equal passes as fit `CHUNK_PER_DEVICE` per device, each a multiple of
    the device count (padding under one variant per pass and device)."""
    from jaxlos import _devices

    monkeypatch.setattr(_devices, "CHUNK_PER_DEVICE", 128)
    monkeypatch.setattr(_devices, "MIN_PASSES", 4)
    monkeypatch.setattr(_devices, "loops_are_one_kernel", lambda: False)
    assert _devices.pass_size(100_000) == 100_000
    monkeypatch.setattr(_devices, "loops_are_one_kernel", lambda: True)
    n_dev = jax.device_count()
    for size in (1, 511 * n_dev, 512 * n_dev, 1000 * n_dev, 1025 * n_dev + 1, 100_000):
        chunk = _devices.pass_size(size)
        if size < 4 * 128 * n_dev:
            assert chunk == size
            continue
        passes = -(-size // chunk)
        assert chunk % n_dev == 0 and chunk <= 128 * n_dev
        assert passes == -(-size // (128 * n_dev))  # as few passes as fit
        assert passes * chunk - size < passes * n_dev  # padding
    assert _devices.pass_size(1000 * n_dev) == 125 * n_dev


def test_batch_does_not_recompile_for_new_values(batch_run, compile_log):
    batched, _, _ = batch_run
    other = jaxlos.with_values(
        batched,
        {
            "pitch.gains.k2": np.full((4,), 3.0),
            "sim.gyro_std": np.full((4,), 0.002),
            "pitch.current_gains.k1": np.full((4,), 2500.0),
        },
    )
    cache = jaxlos.simulate_batch._cache_size()
    result = jaxlos.simulate_batch(other, trace_every=TRACE_EVERY)
    jax.block_until_ready(result)
    assert jaxlos.simulate_batch._cache_size() == cache
    assert len(compile_log) == 0, compile_log.names()


# --- seeds -----------------------------------------------------------------------------


def test_same_seed_same_run_different_seed_different_noise(batch_run):
    batched, _, singles = batch_run
    p = _variant(batched, 0)
    first = jax.device_get(singles[0].traces)
    again = jax.device_get(jaxlos.simulate(p, trace_every=TRACE_EVERY).traces)
    for x, y in zip(jax.tree_util.tree_leaves(first), jax.tree_util.tree_leaves(again)):
        np.testing.assert_array_equal(x, y)
    other = jax.device_get(
        jaxlos.simulate(jaxlos.with_values(p, {"sim.seed": 7}), trace_every=TRACE_EVERY).traces
    )
    noise_a = first.rate_meas - first.rate
    noise_b = other.rate_meas - other.rate
    assert not np.allclose(noise_a, noise_b)
    assert not np.array_equal(first.rate, other.rate)  # the noise reaches the loop
    # the gyro noise has the configured std (0.01 deg/s, 100 samples)
    std = float(np.asarray(p.sim.gyro_std))
    assert 0.75 * std < np.std(noise_a) < 1.25 * std
    assert abs(np.mean(noise_a)) < 0.4 * std
    # with the noise level at zero the seed changes nothing
    quiet = jaxlos.with_values(p, {"sim.gyro_std": 0.0})
    q0 = jaxlos.simulate(quiet, trace_every=TRACE_EVERY).traces
    q7 = jaxlos.simulate(jaxlos.with_values(quiet, {"sim.seed": 7}), trace_every=TRACE_EVERY).traces
    np.testing.assert_array_equal(np.asarray(q0.rate), np.asarray(q7.rate))
    np.testing.assert_array_equal(np.asarray(q0.rate), np.asarray(q0.rate_meas))


# --- no recompilation when only values change -------------------------------------------


def test_simulate_does_not_recompile_when_only_values_change(batch_run, compile_log):
    """New gains, seeds, noise level, loads, plant and motor values, loaded from the
    config or set with with_values (Python numbers too), reuse the compiled program."""
    batched, _, singles = batch_run
    jax.jit(lambda x: x * 3.7)(np.ones((3, 7)))  # the compile counter does count
    counted = len(compile_log)
    assert counted >= 1
    cache = jaxlos.simulate._cache_size()
    from_config = [
        {"pitch.gains.k1": 150.0, "pitch.gains.k2": 4.0, "pitch.gains.L": 40.0},
        {"pitch.gains.lambda0": 2.5, "pitch.current_gains.k2": 3e6},
        {"sim.seed": 11, "noise.gyro_std_deg_s": 0.002},
        {"plant.inertia_scale": 1.3, "plant.dJ_A": [[0.01, 0, 0], [0, 0.01, 0], [0, 0, 0.01]]},
        {"motor.Rs": 1.7, "pitch.friction": 1e-3, "pitch.load_torque.const": 0.2},
    ]
    params = [jaxlos.load_config(CASE2, {**SHORT, **change}) for change in from_config]
    p0 = _variant(batched, 0)
    params += [
        jaxlos.with_values(p0, {"pitch.gains.k1": 90.0, "sim.seed": 5}),
        jaxlos.with_values(p0, {"sim.gyro_std": 1e-4, "pitch.motor.L": 0.005}),
    ]
    results = [jaxlos.simulate(p, trace_every=TRACE_EVERY).metrics["pitch"] for p in params]
    jax.block_until_ready(results)
    assert len(compile_log) == counted, compile_log.names()[counted:]
    assert jaxlos.simulate._cache_size() == cache
    values = [float(singles[0].metrics["pitch"]["rms_error_deg_s"])]
    values += [float(r["rms_error_deg_s"]) for r in results]
    assert len(set(values)) == len(values)  # every change did change the run


# --- float32 vs float64 -----------------------------------------------------------------


def test_float32_close_to_float64(batch_run):
    batched, _, _ = batch_run
    # no noise (the draws differ between precisions); a steady window past the transient
    p = jaxlos.with_values(_variant(batched, 0), {"sim.gyro_std": 0.0, "sim.steady_start": 0.08})
    with jax.enable_x64(True):
        r64 = jaxlos.simulate(jaxlos.cast(p, jnp.float64), trace_every=TRACE_EVERY)
        r32 = jaxlos.simulate(jaxlos.cast(p, jnp.float32), trace_every=TRACE_EVERY)
        assert r64.traces.rate.dtype == jnp.float64
        assert r32.traces.rate.dtype == jnp.float32
        assert r32.final_state.plant.i_q.dtype == jnp.float32
        m64 = jax.device_get(r64.metrics)["pitch"]
        m32 = jax.device_get(r32.metrics)["pitch"]
        t64, t32 = jax.device_get(r64.traces), jax.device_get(r32.traces)
    deg = 180 / np.pi
    assert np.max(np.abs(t64.rate - t32.rate)) * deg < 1e-3  # deg/s, on a 60 deg/s run
    assert np.max(np.abs(t64.i_q - t32.i_q)) < 1e-2  # A
    for name, rtol in [("iae_deg", 1e-4), ("rms_current_a", 1e-4), ("rms_error_deg_s", 2e-2),
                       ("max_error_deg_s", 2e-2), ("dhat_rms_error", 1e-2)]:  # fmt: skip
        np.testing.assert_allclose(float(m32[name]), float(m64[name]), rtol=rtol, err_msg=name)
    assert not m32["diverged"] and not m64["diverged"]


# --- jit vs eager, and the public step ---------------------------------------------------


@pytest.fixture(scope="module")
def two_axis():
    """Case 1's base motion on the closed-loop 2-DOF gimbal (PID on yaw, SOSMC+FTDO on
    pitch, the paper's dJ_A), 40 rate-loop samples (more than `anchor.REANCHOR`); and the
    jitted public step."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # dJ_A triangle-inequality warning (test_config)
        p = jaxlos.load_config(
            CASE1,
            {"sim.mode": "two_axis", "sim.horizon": 0.004, "metrics.steady_start": 0.002,
             "yaw.controller": "pid", "yaw.load_torque.const": 0.1},
        )  # fmt: skip
    assert p.axes == ("yaw", "pitch") and p.sim.gyro_noise
    return p, jaxlos.make_step()


def _inputs(k, noise):
    dtype = jnp.zeros(()).dtype
    return jaxlos.StepInputs(jnp.asarray(k), jnp.asarray(noise, dtype))


def test_jit_step_equals_eager_step(two_axis, x64):
    """From a non-trivial state (5 steps in), one jitted step = the same step run op by
    op with jax.disable_jit, with gyro noise drawn into the inputs."""
    p, step = two_axis
    state = jaxlos.init_state(p)
    rng = np.random.default_rng(0)
    for k in range(5):
        state, _ = step(p, state, _inputs(k, rng.normal(size=2)))
    inputs = _inputs(5, rng.normal(size=2))
    jitted = step(p, state, inputs)
    with jax.disable_jit():
        eager = jaxlos.step(p, state, inputs)
    assert float(jnp.abs(jitted[0].plant.i_q).min()) > 1e-3  # both motors are driven
    _leaves_close(jitted, eager, **_tol(x64), what="jit vs eager")


def test_scanning_the_public_step_reproduces_simulate_bit_for_bit(two_axis, x64):
    """A user's scan of the public step, with `step_inputs` and the metric updates, gives
    simulate's metrics and final state to the bit, and its traces to rounding (gyro noise
    on, more samples than the anchor's re-anchoring period). As in `simulate`, the params
    are an argument of the jitted function: closed over, XLA would fold them as constants
    and round differently."""
    p, _ = two_axis
    assert p.sim.n_rate > anchor.REANCHOR

    @jax.jit
    def user_loop(p):
        def body(carry, index):
            state, accs = carry
            state, out = jaxlos.step(p, state, jaxlos.step_inputs(p, index))
            return (state, jaxlos.update_metrics(p, accs, out)), out

        carry = (jaxlos.init_state(p), jaxlos.init_metrics(p))
        (state, accs), outs = jax.lax.scan(body, carry, jnp.arange(p.sim.n_rate))
        return jaxlos.finalize_metrics(p, accs), outs, state

    metrics, outs, state = user_loop(p)
    result = jaxlos.simulate(p, trace_every=1)
    for mine, ref in ((metrics, result.metrics), (state, result.final_state)):
        for a, b in zip(jax.tree_util.tree_leaves(mine), jax.tree_util.tree_leaves(ref)):
            np.testing.assert_array_equal(a, b)
    _leaves_close(outs, result.traces, **_tol(x64), what="traces")
    assert set(result.metrics) == {"yaw", "pitch"}


def test_rms_metrics_have_finite_gradients_at_zero_and_keep_nan():
    """A still loop has RMS error exactly 0: its gradient is 0, not NaN (a plain sqrt's
    inf slope times a zero tangent); a diverged run's NaN stays NaN."""
    from jaxlos._metrics import _rms

    assert float(_rms(jnp.asarray(4.0))) == 2.0
    assert float(jax.grad(_rms)(jnp.asarray(0.0))) == 0.0
    assert float(jax.jacfwd(_rms)(jnp.asarray(0.0))) == 0.0
    assert float(jax.grad(_rms)(jnp.asarray(4.0))) == 0.25
    assert np.isnan(float(_rms(jnp.asarray(np.nan))))
