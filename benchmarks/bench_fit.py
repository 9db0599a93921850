"""Calibration benchmark: six config values from a 2 s log (``jaxlos simulate --log`` of
configs/calibration.toml with J +20% and viscous friction x3, gyro noise on), fitted by
``jaxlos fit`` in a fresh process from the nominal values, compile included. Target: at
most 60 s on 2 cores. Also the measurements that chose the formulation.

    python benchmarks/bench_fit.py [budget] [chaos] [windows] [sampling] [eiv] [--out DIR]

- budget: the command's wall time from start to written files, --starts 1 and 4.
- chaos: how far a relative change of 1e-6 in the inertia moves the rate, closed loop
  (the whole simulator) against the open-loop current replay the fit uses.
- sampling: the friction bias of a log whose current loop runs faster than its samples.
- windows: the fitted values and standard errors for one window (single shooting) and
  multiple-shooting windows of 0.5 s and 0.1 s.
- eiv: the measured current's noise as an input error (configs/calibration_hardware.toml,
  every hardware effect on, 20 noise seeds): 2-sigma coverage of the measured current's
  replay with and without the Kalman gain, and of the current command's replay.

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


HW_CONFIG = ROOT / "configs" / "calibration_hardware.toml"
HW_TRUTH = {"plant.inertia_scale": 1.2, "pitch.friction.viscous": 3 * 7.403e-5,
            "pitch.friction.coulomb": 0.0875, "pitch.resonance.stiffness": 0.8 * 9564.0,
            "pitch.resonance.damping": 1.5 * 0.3653}  # fmt: skip
HW_PARAMS = [
    "plant.inertia_scale=0.5:2", "pitch.friction.viscous=0:1e-2:lin",
    "pitch.friction.coulomb=0.01:0.1", "pitch.load_torque.const=0:1:lin",
    "pitch.resonance.stiffness=1000:50000", "pitch.resonance.damping=0.01:10",
]  # fmt: skip
HW_HORIZON = 0.5


def hardware_logs(tmp: Path, seeds, truth=HW_TRUTH, config=HW_CONFIG, horizon=HW_HORIZON):
    """Logs of `config` at the true values over noise seeds, in this process (one compile)."""
    from jaxlos import cli

    logs = []
    for seed in seeds:
        path = tmp / f"hw_{seed}.npz"
        argv = ["simulate", str(config), "--out", str(tmp / f"sim_{seed}"), "--overwrite",
                "--log", str(path), "--set", f"sim.seed={seed}", "--set",
                f"sim.horizon={horizon}", "--set", "metrics.steady_start=0.1"]  # fmt: skip
        for k, v in truth.items():
            argv += ["--set", f"{k}={v!r}"]
        with open("/dev/null", "w") as null:
            import contextlib

            with contextlib.redirect_stdout(null):
                assert cli.run(argv) == 0
        logs.append(path)
    return logs


def seed_fits(logs, specs, config=HW_CONFIG, horizon=HW_HORIZON, window_s=0.25, **kw):
    """All logs' fits from the config's values in one vmapped call: per log
    ``(values, se, undetermined, ok)``, and the fitted keys."""
    from jaxlos.fit import _params, _run

    overrides = {"sim.horizon": horizon, "metrics.steady_start": 0.1}
    specs = [_params.parse_param(s) for s in specs]
    setups = [_run.prepare(log, config, specs, overrides=overrides, window_s=window_s, **kw)
              for log in logs]  # fmt: skip
    return [p.key for p in setups[0].problem.fitted], _run.run_logs(setups)


def coverage(keys, fits, truth):
    import numpy as np

    z = np.array([[(v[k] - truth[key]) / se[k] for k, key in enumerate(keys)]
                  for v, se, _, _ in fits])  # fmt: skip
    rel = np.array([[v[k] / truth[key] - 1 for k, key in enumerate(keys)] for v, _, _, _ in fits])
    return z, rel


def eiv(out: Path, n_seeds=20):
    """The measured current's noise as an input error: 20 noise seeds of the hardware
    identification run, fitted replaying the measured current with and without the
    Kalman correction, and replaying the rate loop's current command."""
    import jax
    import numpy as np

    jax.config.update("jax_enable_x64", True)
    truth = dict(HW_TRUTH, **{"pitch.load_torque.const": 0.35})
    logs = hardware_logs(out, range(n_seeds))
    print("| replayed current | 2-sigma coverage | mean z^2 | per key: coverage; mean rel. "
          "error | wall s |")  # fmt: skip
    print("|---|---|---|---|---|")
    for label, kw in (("iq_a, Kalman gain", {}), ("iq_a, pure replay", dict(kalman=False)),
                      ("iq_cmd_a", dict(current="iq_cmd_a"))):  # fmt: skip
        t0 = time.perf_counter()
        keys, fits = seed_fits(logs, HW_PARAMS, **kw)
        wall = time.perf_counter() - t0
        z, rel = coverage(keys, fits, truth)
        if not np.all(np.isfinite(z)):
            print(f"| {label} | diverged in {np.sum(~np.isfinite(z[:, 0]))} of {n_seeds} "
                  f"logs (non-finite residuals) | | | {wall:.0f} |", flush=True)  # fmt: skip
            continue
        per = "; ".join(f"{k.split('.')[-1]} {np.mean(np.abs(z[:, i]) <= 2):.2f}, "
                        f"{np.mean(rel[:, i]):+.2%}" for i, k in enumerate(keys))  # fmt: skip
        print(f"| {label} | {np.mean(np.abs(z) <= 2):.3f} | {np.mean(z**2):.3g} | {per} | "
              f"{wall:.0f} |", flush=True)  # fmt: skip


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
                   "windows": lambda: windows(out, log), "sampling": lambda: sampling(out),
                   "eiv": lambda: eiv(out)}
            run[what]()


if __name__ == "__main__":
    main()
