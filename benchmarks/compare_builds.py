"""Paired speed comparison of two copies of jaxlos in one process.

    python benchmarks/compare_builds.py OLD_DIR NEW_DIR [--scenario case2] [--dtype float64]
        [--batch 4096] [--rounds 10]

``OLD_DIR`` and ``NEW_DIR`` are two ``jaxlos/`` package folders (e.g. one from
``git worktree add``). Each is imported under its own name, compiled once, and the two
are timed alternately, so that the host's slow and fast phases (up to 20% on a shared
2-core machine) fall on both: the figure to quote is the median of the paired time
ratios. Runs with the ``jaxlos`` command's XLA settings.
"""

import argparse
import importlib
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
    ap.add_argument("old")
    ap.add_argument("new")
    ap.add_argument("--scenario", default="case2", choices=sorted(SCENARIOS))
    ap.add_argument("--dtype", default="float64", choices=("float64", "float32"))
    ap.add_argument("--batch", type=int, default=4096)
    ap.add_argument("--rounds", type=int, default=10)
    args = ap.parse_args(argv)

    sys.path.insert(0, str(ROOT))
    from jaxlos import use_fast_cpu

    use_fast_cpu()
    tmp = Path(tempfile.mkdtemp())
    for name, src in (("build_old", args.old), ("build_new", args.new)):
        shutil.copytree(src, tmp / name)  # relative imports only: any name works
    sys.path.insert(0, str(tmp))
    import jax
    import jax.numpy as jnp
    import numpy as np

    jax.config.update("jax_enable_x64", args.dtype == "float64")
    path, over = SCENARIOS[args.scenario]
    n_rate = max(32, int(round(4e6 / (2 * args.batch) / 32)) * 32)
    horizon = n_rate / 10000
    calls = {}
    for name in ("build_old", "build_new"):
        pkg = importlib.import_module(name)
        overrides = {**over, "sim.horizon": horizon, "metrics.steady_start": horizon / 2}
        params = pkg.load_config(ROOT / "configs" / path, overrides)
        params = pkg.cast(params, jnp.dtype(args.dtype))
        batch = jax.tree_util.tree_map(jnp.asarray, pkg.batch(params, args.batch))
        compiled = pkg.simulate_batch.lower(batch).compile()
        jax.block_until_ready(compiled(batch))
        steps = params.sim.n_rate * params.sim.n_current * args.batch
        calls[name] = (compiled, batch, steps)
    seconds = {name: [] for name in calls}
    for _ in range(args.rounds):
        for name, (compiled, batch, _) in calls.items():
            t0 = time.perf_counter()
            jax.block_until_ready(compiled(batch))
            seconds[name].append(time.perf_counter() - t0)
    for name, (_, _, steps) in calls.items():
        t = np.asarray(seconds[name])
        print(f"{name}: {steps / np.median(t):.3g} variant-steps/s (best {steps / t.min():.3g})")
    ratio = np.median(np.asarray(seconds["build_old"]) / np.asarray(seconds["build_new"]))
    print(f"{args.scenario} {args.dtype} B={args.batch}: new is {100 * (ratio - 1):+.1f}% "
          f"faster (median of {args.rounds} paired ratios)")  # fmt: skip
    shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
