"""The tuning report's cost, paired in one process: `jaxlos.tuning._report.evaluate` (every
held-out and stress run of a job, at the initial gains) with the report's two compile
levers on, against each lever off and both off, in alternating rounds with every cache
cleared between.

    python benchmarks/bench_report.py [--job configs/tune_default.toml] [--rounds 2]

The levers: the loop's carry batched from the start (`jaxlos._loop._batched_like`: vmap's
scan rule then traces the loop body once) and small kernels compiled without XLA's
backend optimisations (`_report.UNOPTIMIZED_BELOW`). Prints the median seconds of each
setting and the largest relative difference of any metric from the all-off run.
"""

import argparse
import time


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--job", default=None, help="a tuning job (default: the main job)")
    ap.add_argument("--rounds", type=int, default=2)
    args = ap.parse_args(argv)

    import jaxlos

    jaxlos.use_fast_cpu()  # the command's XLA settings, before JAX starts
    import jax
    import numpy as np

    jax.config.update("jax_enable_x64", True)  # the report's dtype
    from jaxlos.tuning import _report, load_job, prepare

    from jaxlos import _loop

    batched, below = _loop._batched_like, _report.UNOPTIMIZED_BELOW
    settings = {
        "both off": (lambda ref, tree: tree, 0.0),
        "carry batched": (batched, 0.0),
        "unoptimized small kernels": (lambda ref, tree: tree, below),
        "both on (shipped)": (batched, below),
    }
    problem = prepare(load_job(args.job))
    theta = problem.tuned.init_theta()
    seconds, metrics = {k: [] for k in settings}, {}
    for r in range(args.rounds):
        for label, (carry, level) in settings.items():
            jax.clear_caches()
            _report._EXECUTABLES.clear()
            _loop._batched_like, _report.UNOPTIMIZED_BELOW = carry, level
            t0 = time.perf_counter()
            runs = _report.evaluate(problem, theta)
            seconds[label].append(time.perf_counter() - t0)
            print(f"round {r}: {label}: {seconds[label][-1]:.1f} s", flush=True)
            metrics[label] = [m for per in _flat(runs) for m in _leaves(per)]
    _loop._batched_like, _report.UNOPTIMIZED_BELOW = batched, below
    base = metrics["both off"]
    print(f"\n| setting | report s (median of {args.rounds}) | largest relative metric change |")
    print("|---|---|---|")
    for label in settings:
        worst = max(_relative(a, b) for a, b in zip(base, metrics[label]))
        print(f"| {label} | {np.median(seconds[label]):.1f} | {worst:.1e} |")


def _flat(runs):
    for per_group in runs.values():
        yield from (_flat(per_group) if isinstance(per_group, dict) else per_group)


def _leaves(run):
    import jax
    import numpy as np

    metrics, _ = run
    return [np.asarray(x, float) for x in jax.tree_util.tree_leaves(metrics)]


def _relative(a, b) -> float:
    import numpy as np

    ok = np.isfinite(a) & np.isfinite(b)
    if not ok.any():
        return 0.0
    return float(np.max(np.abs(a[ok] - b[ok]) / np.maximum(np.abs(a[ok]), 1e-300)))


if __name__ == "__main__":
    main()
