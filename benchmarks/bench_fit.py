"""Calibration benchmark: six config values from a 2 s log (``jaxlos simulate --log`` of
configs/calibration.toml with J +20% and viscous friction x3, gyro noise on), fitted by
``jaxlos fit`` in a fresh process from the nominal values, compile included. Target: at
most 60 s on 2 cores. Also the measurements that chose the formulation.

    python benchmarks/bench_fit.py [budget] [chaos] [windows] [sampling] [--out DIR]

- budget: the command's wall time from start to written files, --starts 1 and 4.
- chaos: how far a relative change of 1e-6 in the inertia moves the rate, closed loop
  (the whole simulator) against the open-loop current replay the fit uses.
- sampling: the friction bias of a log whose current loop runs faster than its samples.
- windows: the fitted values and standard errors for one window (single shooting) and
  multiple-shooting windows of 0.5 s and 0.1 s.

The cores may be shared with other work: run it on an idle machine for numbers to quote.
"""

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "configs" / "calibration.toml"
TRUTH = {"plant.inertia_scale": 1.2, "pitch.friction": 3 * 7.403e-5}
PARAMS = [
    "plant.inertia_scale=0.5:2", "pitch.friction=1e-5:1e-2", "pitch.load_torque.const=0:1:lin",
    "pitch.load_torque.sines.0.amp=0.05:1", "pitch.load_torque.sines.0.freq_hz=0.2:2",
    "pitch.load_torque.sines.0.phase_deg=-90:90",
]  # fmt: skip


def jaxlos(*args):
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "jaxlos.cli", *args], check=True,
                   stdout=subprocess.DEVNULL)  # fmt: skip
    return time.perf_counter() - t0


def make_log(out: Path) -> Path:
    log = out / "log.csv"
    sets = [a for k, v in TRUTH.items() for a in ("--set", f"{k}={v!r}")]
    jaxlos("simulate", str(CONFIG), "--out", str(out / "sim"), "--overwrite", "--log",
           str(log), *sets)  # fmt: skip
    return log


def fit(log, out, *extra, params=PARAMS):
    args = ["fit", str(log), str(CONFIG), "--out", str(out), "--overwrite", *extra]
    for p in params:
        args += ["--param", p]
    wall = jaxlos(*args)
    return wall, json.loads((out / "report.json").read_text())


def budget(out: Path, log: Path):
    print("| starts | wall s (command) | LM call s (compile + run) | steps | fitted (rel. err) |")
    print("|---|---|---|---|---|")
    for starts in (1, 4):
        wall, d = fit(log, out / f"fit_{starts}", "--starts", str(starts))
        best = d["starts"][d["best_start"]]
        errs = ", ".join(
            f"{p['key'].split('.')[-1]} {p['value']:.4g}" for p in d["params"]
        )
        print(f"| {starts} | {wall:.1f} | {d['timing']['solve_s']:.1f} | {best['steps']} | "
              f"{errs} |")  # fmt: skip


def chaos():
    """Finite differences of the traces in the inertia at steps h: a smooth map gives the
    same slope at every small h; the closed loop's slopes scatter over decades."""
    import jax

    jax.config.update("jax_enable_x64", True)
    import numpy as np

    import jaxlos as jl
    from jaxlos.fit import _params, _run

    overrides = dict(TRUTH, **{"noise.gyro_std_deg_s": 0.0, "sim.horizon": 1.0})
    steps = (1e-2, 1e-4, 1e-6, 1e-8)

    def closed(scale):
        p = jl.load_config(CONFIG, dict(overrides, **{"plant.inertia_scale": scale}))
        tr = jl.simulate(p, trace_every=1).traces
        return np.asarray(tr.rate[:, 0]) * 180 / np.pi, np.asarray(tr.i_q[:, 0])

    base_rate, base_iq = closed(1.2)
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "log.csv"
        sets = [a for k, v in overrides.items() for a in ("--set", f"{k}={v!r}")]
        jaxlos("simulate", str(CONFIG), "--out", f"{tmp}/sim", "--log", str(log), *sets)
        setup = _run.prepare(log, CONFIG, [_params.parse_param(PARAMS[0])],
                             overrides={"sim.horizon": 1.0}, window_s=0, n_starts=1)  # fmt: skip
    prob = setup.problem
    xs = jax.tree_util.tree_map(jax.numpy.asarray, prob.arrays())
    sim = jax.jit(prob.simulate)
    y = np.array(setup.starts[0])
    y[0] = np.log(1.2)
    open0 = np.asarray(sim(y, xs))
    rms = lambda x: float(np.sqrt(np.mean(x * x)))  # noqa: E731
    print("RMS over 1 s of d(trace) / h, h the relative change of the inertia:\n")
    print("| h | closed loop: gyro (deg/s) | closed loop: iq (A) | replay: gyro (deg/s) |")
    print("|---|---|---|---|")
    for h in steps:
        rate, iq = closed(1.2 * (1 + h))
        y[0] = np.log(1.2 * (1 + h))
        d_open = np.asarray(sim(y, xs)) - open0
        print(f"| {h:g} | {rms(rate - base_rate) / h:.4g} | {rms(iq - base_iq) / h:.4g} | "
              f"{rms(d_open) / h:.4g} |")  # fmt: skip


def windows(out: Path, log: Path):
    print("| window | " + " | ".join(p.split("=")[0].split(".")[-1] for p in PARAMS[:3])
          + " | wall s |")  # fmt: skip
    print("|---|---|---|---|---|")
    for w in ("0", "0.5", "0.1"):
        wall, d = fit(log, out / f"win_{w}", "--starts", "1", "--window-s", w, params=PARAMS[:3])
        cells = [f"{p['value']:.5g} +- {p['se'] or float('nan'):.2g}" for p in d["params"]]
        print(f"| {w} s ({d['windows']}) | " + " | ".join(cells) + f" | {wall:.1f} |")


def sampling(out: Path):
    """The bias a current loop faster than the log leaves: noise-free logs of a 20 kHz
    and a 10 kHz current loop (rate loop 10 kHz both), inertia and friction fitted."""
    print("| current loop | inertia_scale (true 1.2) | friction (true 2.2209e-4) | bias |")
    print("|---|---|---|---|")
    for hz in (20000, 10000):
        sets = [a for k, v in TRUTH.items() for a in ("--set", f"{k}={v!r}")]
        sets += ["--set", "noise.gyro_std_deg_s=0", "--set", f"sim.current_loop_hz={hz}"]
        log = out / f"log_{hz}.csv"
        jaxlos("simulate", str(CONFIG), "--out", str(out / f"sim_{hz}"), "--overwrite",
               "--log", str(log), *sets)  # fmt: skip
        _, d = fit(log, out / f"fit_{hz}", "--set", f"sim.current_loop_hz={hz}",
                   params=PARAMS[:2])  # fmt: skip
        j, b = (p["value"] for p in d["params"])
        bias = 100 * (b / TRUTH["pitch.friction"] - 1)
        print(f"| {hz / 1000:g} kHz | {j:.6g} | {b:.5g} | {bias:+.1f}% |")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("what", nargs="*", default=["budget"])
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(args.out or tmp)
        log = make_log(out) if {"budget", "windows"} & set(args.what) else None
        print(f"truth: {TRUTH}; log {log}")
        for what in args.what:
            print(f"\n## {what}\n")
            run = {"budget": lambda: budget(out, log), "chaos": chaos,
                   "windows": lambda: windows(out, log), "sampling": lambda: sampling(out)}
            run[what]()


if __name__ == "__main__":
    main()
