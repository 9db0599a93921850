"""Sweep benchmarks.

1. Overhead: sweep (a) (configs/sweep_load.toml: 64 x 64 load amplitude x frequency =
   4096 variants x 4 controllers) at Case 2's horizon (2 s), against the bare compiled
   call the sweep makes for each chunk (its chunk function, compiled ahead, inputs
   already on the devices), and against `jaxlos.simulate_batch` on the same variants
   (every leaf per variant, where the sweep passes unvaried leaves once). All exclude
   compilation; the sweep's time includes building the variants, chunking, the device
   transfer, saving chunks and writing the table (not the pictures).
2. Memory: a 1e6-variant sweep at a short horizon in a fresh process, its peak RSS
   against the memory budget.

    python benchmarks/bench_sweep.py [overhead|memory|all] [--horizon 2.0] [--budget 0.25]

It runs with the XLA settings of the ``jaxlos`` command (`jaxlos.use_fast_cpu`).
The machine's cores may be shared with other work: timings are noisy; run it on an idle
machine for numbers to quote.
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def overhead(horizon):
    import jax
    import numpy as np

    import jaxlos
    from jaxlos import sweep

    spec = sweep.load_spec(
        ROOT / "configs" / "sweep_load.toml",
        {"overrides": {"sim.horizon": horizon, "metrics.steady_start": 0.5}},
    )
    variants = sweep.build_variants(spec)
    dtype = np.dtype(spec.dtype)
    print(f"{variants.n} variants in {len(variants.groups)} groups, horizon {horizon} s, {dtype}")

    from jaxlos.sweep import _run

    steps = sum(len(g.rows) * g.steps for g in variants.groups)
    devices = jax.devices()
    sharding = _run.variant_sharding(devices)

    def timed(calls):
        total = 0.0
        for fn, arg in calls:
            jax.block_until_ready(fn(arg))  # warm
            t0 = time.perf_counter()
            jax.block_until_ready(fn(arg))
            total += time.perf_counter() - t0
        return total

    # bare: the sweep's own chunk function per controller, whole group as one chunk
    calls = []
    for g in variants.groups:
        shared = _run.shared_leaves(g.params)
        n = len(g.rows)
        host = _run._chunk_host(g.params, 0, n, n, dtype, shared)
        calls.append((_run._compile(host, sharding, devices, shared),
                      _run._to_devices(host, sharding, shared)))  # fmt: skip
    bare_s = timed(calls)
    print(f"bare chunk calls: {bare_s:.2f} s, {steps / bare_s:.3g} variant-steps/s")
    calls = []
    for g in variants.groups:
        p = jaxlos.cast(g.params, dtype)
        calls.append((jaxlos.simulate_batch.lower(p).compile(), p))
    batch_s = timed(calls)
    print(f"simulate_batch (every leaf per variant): {batch_s:.2f} s, "
          f"{steps / batch_s:.3g} variant-steps/s")  # fmt: skip

    with tempfile.TemporaryDirectory() as tmp:
        res = sweep.run_sweep(spec, out=Path(tmp) / "a", progress=False, plots=False)
    s = res.summary
    work = s["wall_s"] - s["compile_s"]
    print(
        f"sweep: wall {s['wall_s']:.2f} s, compile {s['compile_s']:.2f} s, chunks "
        f"{s['run_s']:.2f} s, everything but compile {work:.2f} s, "
        f"{s['variant_steps_per_s']:.3g} variant-steps/s over {s['chunks']} chunks"
    )
    print(
        f"overhead vs bare: chunks {100 * (s['run_s'] / bare_s - 1):+.1f}%, "
        f"everything but compile {100 * (work / bare_s - 1):+.1f}%"
    )
    return dict(bare_s=bare_s, simulate_batch_s=batch_s, sweep=s,
                overhead_pct=100 * (work / bare_s - 1))  # fmt: skip


def _rss_gb():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1e9


def memory_child(n_side, budget, horizon):
    import numpy as np

    from jaxlos import sweep

    spec_table = dict(
        config=str(ROOT / "configs" / "case2.toml"),
        controllers=["sosmc_ftdo"],
        dtype="float32",
        memory_budget_gb=budget,
        chunk_size=10**7,  # the budget alone sizes the chunks
        overrides={"sim.horizon": horizon, "metrics.steady_start": horizon / 2},
        grid=[
            dict(key="plant.inertia_scale", start=0.5, stop=2.0, num=n_side),
            dict(key="pitch.load_torque.const", start=0.0, stop=1.0, num=n_side),
        ],
    )
    spec = sweep.spec_from_dict(spec_table, source="bench_memory")
    sweep.run_sweep(  # a tiny sweep first: the runtime is up and warm before measuring
        sweep.spec_from_dict(dict(spec_table, grid=[dict(key="plant.inertia_scale",
                                                         values=[1.0, 2.0])])),
        progress=False,
    )  # fmt: skip
    rss0 = _rss_gb()
    peak = [rss0]
    stop = threading.Event()

    def sample():
        while not stop.wait(0.005):
            peak[0] = max(peak[0], _rss_gb())

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    with tempfile.TemporaryDirectory() as tmp:
        res = sweep.run_sweep(spec, out=Path(tmp) / "m", progress=False, plots=False)
    stop.set()
    sampler.join()
    peak = max(peak[0], _rss_gb())
    s = res.summary
    table_gb = sum(np.asarray(v).nbytes for v in res.table.values()) / 1e9
    print(
        json.dumps(
            dict(
                variants=s["variants"], chunks=s["chunks"], budget_gb=budget,
                rss_before_gb=rss0, peak_rss_gb=peak, peak_minus_before_gb=peak - rss0,
                table_gb=table_gb, compiled_bytes_per_device=s["groups"][0][
                    "compiled_bytes_per_device"],
                estimate_bytes_per_variant=s["groups"][0]["bytes_per_variant_estimate"],
                wall_s=s["wall_s"], compile_s=s["compile_s"], run_s=s["run_s"],
                variant_steps_per_s=s["variant_steps_per_s"], diverged=s["diverged"],
            )
        )
    )  # fmt: skip


def memory(n_side, budget, horizon):
    cmd = [sys.executable, __file__, "memory-child", "--side", str(n_side),
           "--budget", str(budget), "--horizon", str(horizon)]  # fmt: skip
    out = subprocess.run(cmd, check=True, capture_output=True, text=True, env=dict(os.environ))
    result = json.loads(out.stdout.strip().splitlines()[-1])
    r = result
    per_variant = r["compiled_bytes_per_device"] / (r["variants"] / r["chunks"])
    print(
        f"{r['variants']} variants in {r['chunks']} chunks, budget {budget} GB: peak RSS "
        f"{r['peak_rss_gb']:.3f} GB ({r['rss_before_gb']:.3f} GB with the runtime warm "
        f"before the sweep, +{r['peak_minus_before_gb']:.3f} GB; the results table is "
        f"{r['table_gb']:.3f} GB of it); compiled chunk "
        f"{r['compiled_bytes_per_device'] / 1e9:.3f} GB ({per_variant:.0f} B/variant "
        f"measured, {r['estimate_bytes_per_variant']} B estimated); {r['wall_s']:.1f} s wall"
    )
    return result


def main():
    sys.path.insert(0, str(ROOT))
    from jaxlos import use_fast_cpu

    use_fast_cpu()  # before jax starts; children inherit XLA_FLAGS too
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("what", nargs="?", default="all",
                    choices=["overhead", "memory", "all", "memory-child"])  # fmt: skip
    ap.add_argument("--horizon", type=float, default=None)
    ap.add_argument("--budget", type=float, default=0.25, help="GB, memory sweep")
    ap.add_argument("--side", type=int, default=1000, help="memory sweep: side^2 variants")
    args = ap.parse_args()
    if args.what == "memory-child":
        return memory_child(args.side, args.budget, args.horizon)
    if args.what in ("overhead", "all"):
        overhead(args.horizon or 2.0)
    if args.what in ("memory", "all"):
        memory(args.side, args.budget, args.horizon or 0.002)


if __name__ == "__main__":
    main()
