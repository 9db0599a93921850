"""Variant-steps per second of `jaxlos.simulate_batch`, and the numpy / Python baselines.

One process per (scenario, dtype): float64 runs with x64 on, float32 with it off, as a
user would run them. The horizon is chosen per batch size so that one call does about
``target`` variant-steps (a multiple of 32 rate periods, between 32 and 20000).
"""

import functools

import numpy as np

from . import _harness as h


def n_rate_for(batch: int, target: float, n_current: int = 2) -> int:
    n = int(round(target / (batch * n_current) / 32.0)) * 32
    return int(min(max(n, 32), 20000))


def jaxlos_throughput(scenario, dtype, batches, target=4e6, reps=5):
    """One record per batch size: variant-steps/s (median, best), compile seconds.

    The batch is built on the default device, as a user would; with several jax devices
    (``--xla_force_host_platform_device_count``) `simulate_batch` splits it over them."""
    jax = h.setup_jax(dtype)
    import jaxlos

    devices = jax.devices()
    records = []
    for batch in batches:
        params = h.load(scenario, n_rate_for(batch, target), dtype)
        pb = h.batched(params, batch)
        compiled, compile_s = h.compile_timed(jaxlos.simulate_batch, pb)
        median, samples = h.time_calls(compiled, pb, reps=reps)
        out = compiled(pb)
        diverged = int(np.sum(np.asarray(out.metrics["pitch"]["diverged"])))
        steps = h.variant_steps(params, batch)
        records.append(
            dict(
                scenario=scenario,
                dtype=dtype,
                batch=batch,
                n_rate=params.sim.n_rate,
                variant_steps_per_s=steps / median,
                best_variant_steps_per_s=steps / min(samples),
                compile_s=compile_s,
                seconds=samples,
                diverged=diverged,
                devices=len(devices),
            )  # fmt: skip
        )
        del compiled, pb
        jax.clear_caches()
    return records


def gain_grid_throughput(dtype, batches, target=4e6, reps=5):
    """Case 2 over a grid of ``batch`` values of k1 through `jaxlos.sweep.run_batch`,
    which passes the leaves no variant changes (disturbances, plant, other gains) once
    for the whole batch: the common case of a sweep or a gain study. The time is the
    whole call (host-side chunk, transfer, metrics back); compile time is the first
    call's excess over the median."""
    jax = h.setup_jax(dtype)
    import time

    import jaxlos
    from jaxlos.sweep import _run

    records = []
    for batch in batches:
        params = h.load("case2", n_rate_for(batch, target), dtype)
        values = {"pitch.gains.k1": np.linspace(60.0, 240.0, batch)}
        grid = jaxlos.batch(jaxlos.with_values(params, values), batch, reference=params)
        grid = jax.tree_util.tree_map(lambda x: np.asarray(x), grid)
        t0 = time.perf_counter()
        out = _run.run_batch(grid, chunk_size=batch, dtype=dtype)
        first = time.perf_counter() - t0
        median, samples = h.time_python(
            lambda g=grid, b=batch: _run.run_batch(g, chunk_size=b, dtype=dtype), reps
        )
        steps = h.variant_steps(params, batch)
        shared = jax.tree_util.tree_leaves(_run.shared_leaves(grid))
        records.append(
            dict(
                scenario="case2 k1 grid (run_batch)",
                dtype=dtype,
                batch=batch,
                n_rate=params.sim.n_rate,
                variant_steps_per_s=steps / median,
                best_variant_steps_per_s=steps / min(samples),
                compile_s=max(first - median, 0.0),
                seconds=samples,
                diverged=int(np.sum(out["pitch.diverged"])),
                shared_leaves=f"{sum(shared)}/{len(shared)}",
                devices=len(jax.devices()),
            )  # fmt: skip
        )
        _run._COMPILED.clear()
        jax.clear_caches()
    return records


def baselines(batches=(1024, 4096), n_rate_numpy=64, n_rate_python=400, reps=3):
    """The same Case 2 loop in numpy (vectorized over ``batches``) and in plain Python
    (one variant), and the check that the numpy loop is jaxlos' loop."""
    h.setup_jax("float64")
    import jaxlos

    from . import numpy_reference as ref

    records = []
    params = h.load("case2", n_rate_numpy, "float64")  # gyro noise on, as in the jaxlos rows
    gyro_std = float(params.sim.gyro_std)
    for batch in batches:
        # every value per variant; and the k1 grid of `gain_grid_throughput`, where numpy
        # broadcasts the unvaried values as scalars, as run_batch shares them
        k1 = np.linspace(60.0, 240.0, batch)
        cases = {
            ("case2", "numpy"): ref.case_from_params(jaxlos.batch(params, batch)),
            ("case2 k1 grid (run_batch)", "numpy k1 grid"): ref.case_from_params(
                jaxlos.with_values(params, {"pitch.gains.k1": k1})
            ),
        }
        for (scenario, implementation), case in cases.items():
            run = functools.partial(
                ref.simulate, case, params.sim.n_rate, ref.NUMPY, np.zeros(batch),
                gyro_std=gyro_std,
            )  # fmt: skip
            median, samples = h.time_python(run, reps)
            records.append(
                dict(
                    scenario=scenario,
                    dtype="float64",
                    batch=batch,
                    implementation=implementation,
                    variant_steps_per_s=h.variant_steps(params, batch) / median,
                    seconds=samples,
                )  # fmt: skip
            )
    one = h.load("case2", n_rate_python, "float64")
    case = ref.case_from_params(jaxlos.batch(one, 1), index=0)
    run = functools.partial(ref.simulate, case, one.sim.n_rate, ref.PYTHON, gyro_std=gyro_std)
    median, samples = h.time_python(run, reps)
    records.append(
        dict(
            scenario="case2",
            dtype="float64",
            batch=1,
            implementation="python",
            variant_steps_per_s=h.variant_steps(one, 1) / median,
            seconds=samples,
        )  # fmt: skip
    )
    check = {
        name: ref.compare_with_jaxlos(h.CONFIGS / h.SCENARIOS[name][0], horizon=0.02)
        for name in ("case2", "case1")
    }
    return records, check
