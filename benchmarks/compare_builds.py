"""Paired speed comparison of copies of jaxlos in one process.

    python benchmarks/compare_builds.py OLD_DIR NEW_DIR [MORE_DIRS ...] [--scenario case2]
        [--dtype float64] [--batch 4096] [--rounds 10] [--isa AVX2] [--sites]

Each ``DIR`` is a ``jaxlos/`` package folder, e.g. from
``mkdir old && git archive COMMIT jaxlos | tar -x -C old`` (then ``old/jaxlos``). Each is
imported under its own name, compiled once, and all are timed in turn, round after
round, so that the host's slow and fast phases (up to 20% on a shared 2-core machine)
fall on all: the figure to quote is the median of the per-round time ratios to the
first. Runs with the ``jaxlos`` command's XLA settings; ``--isa AVX2`` compiles for
AVX2 only (``--xla_cpu_max_isa``), as on a CPU without AVX-512. ``--sites`` also times
each build that has the option with ``sites=True`` (the sign sites' RMS, as the tuner
runs it), as one more build of the comparison.
"""

import argparse
import importlib
import inspect
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = {"case2": ("case2.toml", {}), "case1": ("case1.toml", {}),
             "two_axis": ("case1.toml", {"sim.mode": "two_axis"})}  # fmt: skip


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("builds", nargs="+", metavar="DIR")
    ap.add_argument("--scenario", default="case2", choices=sorted(SCENARIOS))
    ap.add_argument("--dtype", default="float64", choices=("float64", "float32"))
    ap.add_argument("--batch", type=int, default=4096)
    ap.add_argument("--rounds", type=int, default=10)
    ap.add_argument("--isa", choices=("AVX2", "AVX512"), help="most the code may use")
    ap.add_argument("--sites", action="store_true", help="also each build with sites=True")
    args = ap.parse_args(argv)
    if len(args.builds) < 2:
        ap.error("give two builds or more")

    if args.isa:
        os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} --xla_cpu_max_isa={args.isa}"
    sys.path.insert(0, str(ROOT))
    from jaxlos import use_fast_cpu

    use_fast_cpu()
    tmp = Path(tempfile.mkdtemp())
    names = [f"build_{i}" for i in range(len(args.builds))]
    for name, src in zip(names, args.builds):
        shutil.copytree(src, tmp / name)  # relative imports only: any name works
    sys.path.insert(0, str(tmp))
    import jax
    import jax.numpy as jnp
    import numpy as np

    jax.config.update("jax_enable_x64", args.dtype == "float64")
    path, over = SCENARIOS[args.scenario]
    n_rate = max(32, int(round(4e6 / (2 * args.batch) / 32)) * 32)
    horizon = n_rate / 10000
    calls, labels = {}, dict(zip(names, args.builds))
    for name in names:
        pkg = importlib.import_module(name)
        overrides = {**over, "sim.horizon": horizon, "metrics.steady_start": horizon / 2}
        params = pkg.load_config(ROOT / "configs" / path, overrides)
        params = pkg.cast(params, jnp.dtype(args.dtype))
        batch = jax.tree_util.tree_map(jnp.asarray, pkg.batch(params, args.batch))
        steps = params.sim.n_rate * params.sim.n_current * args.batch
        options = [{}]
        if args.sites and "sites" in inspect.signature(pkg.simulate_batch.__call__).parameters:
            options.append({"sites": True})
        for static in options:
            key = name + ("+sites" if static else "")
            compiled = pkg.simulate_batch.lower(batch, **static).compile()
            jax.block_until_ready(compiled(batch))
            calls[key] = (compiled, batch, steps)
            labels[key] = labels[name] + (" sites=True" if static else "")
    seconds = {name: [] for name in calls}
    for _ in range(args.rounds):
        for name, (compiled, batch, _) in calls.items():
            t0 = time.perf_counter()
            jax.block_until_ready(compiled(batch))
            seconds[name].append(time.perf_counter() - t0)
    first = np.asarray(seconds[names[0]])
    print(f"{args.scenario} {args.dtype} B={args.batch} isa={args.isa or 'native'}, "
          f"median of {args.rounds} paired ratios to {args.builds[0]}:")  # fmt: skip
    for name, (_, _, steps) in calls.items():
        t, src = np.asarray(seconds[name]), labels[name]
        ratio = np.median(first / t)
        print(f"{src}: {steps / np.median(t):.3g} variant-steps/s (best {steps / t.min():.3g}), "
              f"{100 * (ratio - 1):+.1f}% faster")
    shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
