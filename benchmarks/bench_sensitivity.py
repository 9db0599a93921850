"""Sensitivity benchmark: ``jaxlos sensitivity case1.toml --set sim.horizon=1`` (every
numeric parameter of Case 1, about 40; three metrics) in a fresh process, compile
included, ``--repeats`` times; then, with ``--steps``, how the exact model's central
differences and the forward pass agree with the step in ln p and the smoothing width.
Target: at most 60 s on 2 cores.

    python benchmarks/bench_sensitivity.py [--repeats 3] [--steps] [--out DIR]

The cores may be shared with other work: each row gives the load average before it.
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ARGS = ["case1.toml", "--set", "sim.horizon=1"]


def timing(out: Path, repeats: int):
    cmd = [sys.executable, "-m", "jaxlos.cli", "sensitivity", *ARGS, "--out", str(out),
           "--overwrite"]  # fmt: skip
    env = dict(os.environ, PYTHONWARNINGS="ignore")
    rows = []
    for k in range(repeats):
        load = os.getloadavg()[0]
        t0 = time.perf_counter()
        # Not from the source tree's root: a stale jaxlos.egg-info there would shadow the
        # installed entry points for `python -m`.
        subprocess.run(cmd, check=True, cwd=out.parent, env=env, stdout=subprocess.DEVNULL)
        wall = time.perf_counter() - t0
        t = json.loads((out / "sensitivity.json").read_text())["timing"]
        rows.append(dict(
            run=k + 1, load_average=round(load, 2), wall_s=round(wall, 1),
            compile_s=round(t["exact_compile_s"] + t["forward_compile_s"], 1),
            run_s=round(t["exact_run_s"] + t["forward_run_s"], 2),
            parameters=t["forward_lanes"], exact_lanes=t["exact_lanes"], devices=t["devices"],
        ))  # fmt: skip
        print(json.dumps(rows[-1]), flush=True)
    walls = sorted(r["wall_s"] for r in rows)
    print(json.dumps({"median_wall_s": walls[len(walls) // 2], "cores": os.cpu_count()}))


def steps():
    """Flagged (parameter, metric) pairs per step, against the forward pass at the site
    RMS; the forward pass against the smoothed model's own differences; width factors."""
    import jax
    import numpy as np

    import jaxlos
    from jaxlos import _sensitivity as sens

    jaxlos.use_fast_cpu()
    jax.config.update("jax_enable_x64", True)
    cfg, ov = jaxlos.shipped_configs() / "case1.toml", {"sim.horizon": 1.0}

    def summary(r, label):
        top = np.argsort(-np.abs(r.forward), axis=0)[:5]  # per metric
        flagged_top = int(sum(r.disagree[top[:, j], j].sum() for j in range(len(r.metrics))))
        bias = ", ".join(f"{100 * (s / v - 1):+.0f}%" for s, v in zip(r.smoothed, r.value))
        print(json.dumps(dict(
            run=label, flagged=f"{int(r.disagree.sum())} / {r.disagree.size}",
            flagged_of_top5=f"{flagged_top} / {top.size}", smoothing_bias=bias,
        )), flush=True)  # fmt: skip

    base = sens.sensitivity(cfg, overrides=ov)
    for h in (0.01, 0.02, 0.03, 0.1, 0.3):
        summary(sens.sensitivity(cfg, overrides=ov, step=h), f"exact fd, h = {h}")
    summary(sens.sensitivity(cfg, overrides=ov, step=0.01, widths=base.widths[0],
                             check="smoothed"), "smoothed fd, h = 0.01")  # fmt: skip
    for f in (0.3, 0.1):
        summary(sens.sensitivity(cfg, overrides=ov, width_factor=f), f"width factor {f}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--steps", action="store_true", help="also the step / width study")
    ap.add_argument("--out", help="keep the command's output here (default: a temp folder)")
    args = ap.parse_args(argv)
    out = Path(args.out or tempfile.mkdtemp(prefix="bench_sensitivity_")).resolve() / "run"
    out.parent.mkdir(parents=True, exist_ok=True)
    timing(out, args.repeats)
    if args.steps:
        steps()


if __name__ == "__main__":
    main()
