"""Frequency-response benchmark: 64 frequencies x 4 amplitudes x 4 controllers (1024
variants) of Case 1's plant, base-rate probe on the yaw base axis (r) measured at the
pitch LOS, through the ``jaxlos freqresp`` command in a fresh process (its XLA settings),
compile included. Target: at most 60 s on 2 cores.

    python benchmarks/bench_freqresp.py [--freqs 0.1:1000:64] [--amps 0.5,2,8,25]
                                        [--out DIR] [--figures docs/img]

The wall time is the command's, from start to the written files (plots included); the
command's own split (compile, run) is printed from its freqresp.json. The lowest
frequency sets the shared horizon (one settling period and one cycle: 20 s at 0.1 Hz).
The cores may be shared with other work: run it on an idle machine for numbers to quote.
``--figures DIR`` copies the isolation Bode plots there (the README's pictures).
"""

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--freqs", default="0.1:1000:64")
    ap.add_argument("--amps", default="0.5,2,8,25")
    ap.add_argument("--out", help="keep the command's output here (default: a temp folder)")
    ap.add_argument("--figures", help="copy the Bode plots of the isolation here")
    args = ap.parse_args(argv)
    out = Path(args.out or tempfile.mkdtemp(prefix="bench_freqresp_")).resolve() / "run"
    out.parent.mkdir(parents=True, exist_ok=True)
    cmd = [
        sys.executable, "-m", "jaxlos.cli", "freqresp", "case1.toml", "--still",
        "--set", "noise.gyro_std_deg_s=0", "--input", "base", "--base-axis", "r",
        "--controller", "all", "--freqs", args.freqs, "--amps", args.amps,
        "--out", str(out), "--overwrite",
    ]  # fmt: skip
    env = dict(os.environ, PYTHONWARNINGS="ignore")
    t0 = time.perf_counter()
    # Not from the source tree's root: a stale jaxlos.egg-info there would shadow the
    # installed entry points (the command list) for `python -m`.
    subprocess.run(cmd, check=True, cwd=out.parent, env=env, stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    s = json.loads((out / "freqresp.json").read_text())["summary"]
    row = dict(
        variants=s["variants"], horizon_s=s["horizon_s"], wall_s=round(wall, 1),
        command_compile_s=round(s["compile_s"], 1), command_run_s=round(s["run_s"], 1),
        variant_steps_per_s=f"{s['variant_steps'] / s['run_s']:.3g}", cores=os.cpu_count(),
        devices=s["devices"],
    )  # fmt: skip
    print(json.dumps(row))
    if args.figures:
        fig = Path(args.figures).resolve()
        fig.mkdir(parents=True, exist_ok=True)
        shutil.copy(out / "bode_base_amp0.png", fig / "freqresp_isolation.png")
        shutil.copy(out / "bode_base.png", fig / "freqresp_isolation_amps.png")
    return row


if __name__ == "__main__":
    main()
