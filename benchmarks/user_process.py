"""Variant-steps per second in a user's own process: `jaxlos.simulate_batch` and a user's
scan of the imported step, timed alternately in one process (so that a shared machine's
slow and fast phases fall on all of them alike; quote the ratios).

The user's scan is the README's ``my_simulate`` (Python API), run two ways: as most JAX
code would batch it, ``jax.jit(jax.vmap(my_simulate))``, and through
``jaxlos.map_variants(my_simulate, batch)``, which batches it the way `simulate_batch`
batches its own loop (the variants split over the devices, in cache-sized passes where
each loop is one kernel).
"""

import functools
import time

import numpy as np

from . import _harness as h
from .throughput import n_rate_for


def my_simulate(params):
    """The README's scan of the public step (metrics only)."""
    import jax
    import jax.numpy as jnp

    import jaxlos

    def body(carry, index):
        state, accs = carry
        state, out = jaxlos.step(params, state, jaxlos.step_inputs(params, index))
        return (state, jaxlos.update_metrics(params, accs, out)), None

    carry = (jaxlos.init_state(params), jaxlos.init_metrics(params))
    (_, accs), _ = jax.lax.scan(body, carry, jnp.arange(params.sim.n_rate))
    return jaxlos.finalize_metrics(params, accs)


def user_process_throughput(batch=4096, target=4e6, reps=5, fast=False, dtype="float64"):
    """One record per way of running Case 2 at ``batch`` variants. ``fast``: call
    `jaxlos.use_fast_cpu` first, as a user's script would (the process starts with the
    XLA_FLAGS it was given; run_all gives none)."""
    import os

    import jaxlos

    set_flags = jaxlos.use_fast_cpu() if fast else ""
    jax = h.setup_jax(dtype)
    import warnings

    warnings.filterwarnings("ignore", category=jaxlos.SlowSettingsWarning)  # measured here
    params = h.load("case2", n_rate_for(batch, target), dtype)
    pb = h.batched(params, batch)
    ways = {
        "simulate_batch": lambda b: jaxlos.simulate_batch(b).metrics,
        "user scan, jit(vmap)": jax.jit(jax.vmap(my_simulate)),
        "user scan, map_variants": functools.partial(jaxlos.map_variants, my_simulate),
    }
    first, metrics = {}, {}
    for name, fn in ways.items():
        t0 = time.perf_counter()
        metrics[name] = jax.device_get(fn(pb))  # compiles
        first[name] = time.perf_counter() - t0
    seconds = {name: [] for name in ways}
    for _ in range(reps):
        for name, fn in ways.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn(pb))
            seconds[name].append(time.perf_counter() - t0)
    steps = h.variant_steps(params, batch)
    ref = np.asarray(metrics["simulate_batch"]["pitch"]["rms_error_deg_s"])
    base = np.asarray(seconds["simulate_batch"])
    records = []
    for name in ways:
        t = np.asarray(seconds[name])
        rms = np.asarray(metrics[name]["pitch"]["rms_error_deg_s"])
        records.append(
            dict(
                scenario=f"case2 {name}",
                dtype=dtype,
                batch=batch,
                n_rate=params.sim.n_rate,
                variant_steps_per_s=steps / float(np.median(t)),
                best_variant_steps_per_s=steps / float(t.min()),
                # median of the paired ratios to simulate_batch (1 for itself)
                paired_ratio_to_simulate_batch=float(np.median(base / t)),
                compile_s=max(first[name] - float(np.median(t)), 0.0),
                seconds=t.tolist(),
                max_rel_diff_rms_to_simulate_batch=float(
                    np.max(np.abs(rms - ref) / np.maximum(np.abs(ref), 1e-300))
                ),
                devices=len(jax.devices()),
                use_fast_cpu=set_flags if fast else None,
                xla_flags=os.environ.get("XLA_FLAGS", ""),
            )  # fmt: skip
        )
    return records
