"""`jaxlos.use_fast_cpu`, the warning on XLA's defaults, and a user's scan of the step
batched through `jaxlos.map_variants` (speed is measured in benchmarks, not here)."""

import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxlos
from jaxlos import _fast_cpu

ONE_KERNEL = "--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=1000000000"


def test_fast_xla_flags_merge_into_the_users_own():
    cores = len(os.sched_getaffinity(0))
    flags = _fast_cpu.fast_xla_flags({})
    assert f"--xla_force_host_platform_device_count={cores}" in flags.split()
    assert ONE_KERNEL in flags.split()
    assert "--xla_cpu_prefer_vector_width=512" in flags.split()
    assert "--xla_cpu_use_fusion_emitters=false" in flags.split()
    mine = "--xla_force_host_platform_device_count=1 --xla_cpu_prefer_vector_width=256"
    flags = _fast_cpu.fast_xla_flags({"XLA_FLAGS": mine})
    assert flags.startswith(mine) and flags.count("device_count") == 1
    assert flags.count("vector_width") == 1
    assert ONE_KERNEL in flags.split()
    # the one-kernel option joins the user's own backend options instead of being dropped
    mine = "--xla_backend_extra_options=xla_cpu_use_multi_output_fusion=true"
    flags = _fast_cpu.fast_xla_flags({"XLA_FLAGS": mine})
    extra = [t for t in flags.split() if t.startswith("--xla_backend_extra_options=")]
    assert extra == [mine + ",xla_cpu_small_while_loop_byte_threshold=1000000000"], flags
    assert _fast_cpu.fast_xla_flags({"XLA_FLAGS": flags}) == flags  # nothing twice


SCRIPT = """
import os, sys, warnings
warnings.simplefilter("always")
import jax
import jaxlos

fast = sys.argv[1] == "fast"
with warnings.catch_warnings(record=True) as early:
    warnings.simplefilter("always")
    set_flags = jaxlos.use_fast_cpu() if fast else None
params = jaxlos.load_config(
    jaxlos.shipped_configs() / "case2.toml",
    {"sim.horizon": 0.0008, "metrics.steady_start": 0.0004},
)
batch = jaxlos.batch(params, 4)
flags_before = os.environ.get("XLA_FLAGS", "")
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    jaxlos.simulate_batch(batch)
    jaxlos.simulate_batch(jaxlos.batch(params, 6))  # a new compile: still one warning
    jaxlos.map_variants(lambda p: p.sim.dt * 2, batch)
    late = jaxlos.use_fast_cpu()
slow = [w for w in caught if issubclass(w.category, jaxlos.SlowSettingsWarning)]
print("SET", repr(set_flags))
print("EARLY", len(early))
print("DEVICES", jax.device_count())
print("BATCH_WARNINGS", sum("default settings" in str(w.message) for w in slow))
print("WARNED_AT", ",".join(sorted({os.path.basename(w.filename) for w in slow})))
print("LATE", repr(late), sum("changed nothing" in str(w.message) for w in slow))
print("FLAGS_UNCHANGED", os.environ.get("XLA_FLAGS", "") == flags_before)
"""


def _run(mode):
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    proc = subprocess.run(
        [sys.executable, "-c", SCRIPT, mode],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
        check=True,
    )
    return dict(line.split(" ", 1) for line in proc.stdout.splitlines() if " " in line)


@pytest.mark.slow
def test_defaults_warn_once_and_a_late_call_changes_nothing():
    """Under XLA's defaults the first batch warns, naming the call that fixes it, at the
    user's line; later batches do not; `use_fast_cpu` after the backend started warns
    that it changed nothing, returns "" and leaves XLA_FLAGS as it was."""
    out = _run("default")
    assert out["BATCH_WARNINGS"] == "1"
    assert out["WARNED_AT"] == "<string>"  # the script's own line, not jax's or jaxlos'
    assert out["LATE"] == "'' 1"
    assert out["FLAGS_UNCHANGED"] == "True"
    assert out["DEVICES"] == "1"


@pytest.mark.slow
def test_use_fast_cpu_before_jax_starts_sets_the_flags_and_silences_the_warning():
    out = _run("fast")
    cores = len(os.sched_getaffinity(0))
    assert ONE_KERNEL in out["SET"] and f"device_count={cores}" in out["SET"]
    assert out["EARLY"] == "0"
    assert out["DEVICES"] == str(cores)
    assert out["BATCH_WARNINGS"] == "0"
    assert out["LATE"] == "'' 0"  # already set: nothing to change, nothing to say


def my_simulate(params):
    """The README's scan of the public step (Python API)."""

    def body(carry, index):
        state, accs = carry
        state, out = jaxlos.step(params, state, jaxlos.step_inputs(params, index))
        return (state, jaxlos.update_metrics(params, accs, out)), None

    carry = (jaxlos.init_state(params), jaxlos.init_metrics(params))
    (_, accs), _ = jax.lax.scan(body, carry, jnp.arange(params.sim.n_rate))
    return jaxlos.finalize_metrics(params, accs)


def test_user_scan_through_map_variants_gives_simulate_batch_metrics(x64):
    """The user's scan batched by `map_variants` (outside jit: it compiles itself) gives
    `simulate_batch`'s metrics, variant by variant."""
    values = {"pitch.gains.k1": np.linspace(60.0, 240.0, 6), "sim.seed": np.arange(6),
              "pitch.load_torque.const": np.linspace(0.2, 0.5, 6)}  # fmt: skip
    short = {"sim.horizon": 0.0064, "metrics.steady_start": 0.0032}
    batch = jaxlos.load_batch(jaxlos.shipped_configs() / "case2.toml", values, short)
    mine = jax.device_get(jaxlos.map_variants(my_simulate, batch))["pitch"]
    theirs = jax.device_get(jaxlos.simulate_batch(batch).metrics)["pitch"]
    assert mine.keys() == theirs.keys()
    rms = np.asarray(theirs["rms_error_deg_s"])
    assert np.all(np.isfinite(rms)) and np.ptp(rms) > 0  # the variants differ
    for name, value in theirs.items():
        np.testing.assert_allclose(
            np.asarray(mine[name]), np.asarray(value), rtol=1e-12 if x64 else 1e-5,
            atol=0, err_msg=name,
        )  # fmt: skip
