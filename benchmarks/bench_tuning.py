"""Gain-tuning benchmark: the default job by gradient descent and by CMA-ES.

    python benchmarks/bench_tuning.py [--job configs/tune_default.toml] [--out runs/bench_tuning]
                                      [--skip-memory]

Measures, on the job's held-out set and the exact model (eps = 0):
- the held-out objective of the tuned gains against Table I's (target: >= 50% lower) and
  whether tuned SOSMC+FTDO keeps its lead over PID, SMC and FTC at Table I gains;
- tuning wall-clock (target <= 5 min on 2 cores): optimisation, compile apart, report;
- time-to-quality: the held-out objective of each method's result as the run goes
  (its best-so-far gains by the exact training objective, scored afterwards in one
  batched call), and the time the gradient method needs to reach CMA-ES's final held-out
  cost as a fraction of CMA-ES's wall-clock (target <= 1/3), compile time excluded;
- peak memory of one forward-mode gradient step at 0.5 s and 2 s training horizons
  (XLA's compiled footprint and the process' peak RSS, each in a fresh process), with
  checkpointed reverse mode alongside.
Writes results.json and results.md under --out. On a machine shared with other work the
timings are pessimistic; say so when quoting them.
"""

import argparse
import json
import resource
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent


def heldout_curve(problem, result):
    """``[(elapsed_s, held-out objective of the result so far)]`` for one run."""
    from tuning._train import initial_scores

    tuned = problem.tuned
    rows = [r for r in result.history if r.get("exact", "") != ""]
    points = []  # (elapsed, training exact, theta)
    if result.screen:
        s = result.screen
        theta = tuned.to_theta([s["best_gains"][n] for n in tuned.names])
        points.append((s["elapsed_s"], s["best"], theta))
    for r in rows:
        points.append((r["elapsed_s"], r["exact"], tuned.to_theta([r[n] for n in tuned.names])))
    ev = problem.evaluator("heldout")
    initial_scores(ev, tuned.init_theta())
    held = ev.objective_of(ev.population_values(np.array([p[2] for p in points]), 0.0))
    curve, best_train, best_held = [], np.inf, np.nan
    for (t, train, _), h in zip(points, held):
        if train < best_train:  # select = best_exact: the result if stopped here
            best_train, best_held = train, float(h)
        curve.append((float(t), best_held))
    return curve


def first_time_below(curve, level):
    for t, h in curve:
        if h <= level * (1 + 1e-9):
            return t
    return None


def run_methods(job_path, out):
    import tuning
    from tuning._tune import tune

    job = tuning.load_job(job_path)
    runs = {}
    for method in ("grad", "cmaes"):
        t0 = time.perf_counter()
        result, report = tune(job, out / method, method=method, overwrite=True, progress=False)
        runs[method] = dict(result=result, report=report, wall=time.perf_counter() - t0)
    problem = tuning.prepare(job)
    summary = {}
    for method, r in runs.items():
        rep, res = r["report"], r["result"]
        obj = rep["heldout"]["objective"]
        summary[method] = dict(
            heldout_initial=obj["initial"], heldout_tuned=obj["tuned"],
            reduction=rep["verdicts"]["reduction"], keeps_lead=rep["verdicts"]["keeps_lead"],
            others={c: obj[c] for c in job.compare}, gains=rep["gains"]["tuned"],
            optimisation_s=res.elapsed_s, compile_s=res.compile_s,
            tuning_s=rep["timing"]["tuning_s"], report_s=rep["timing"]["report_s"],
            total_s=rep["timing"]["total_s"], variant_steps=res.variant_steps,
            train_exact=[res.exact_initial, res.exact_final],
            curve=heldout_curve(problem, res),
        )  # fmt: skip
    g, c = summary["grad"], summary["cmaes"]
    reach = first_time_below(g["curve"], c["heldout_tuned"])
    back = first_time_below(c["curve"], g["heldout_tuned"])
    summary["comparison"] = dict(
        grad_reaches_cmaes_final_s=reach,
        ratio_to_cmaes_wall_clock=None if reach is None else reach / c["optimisation_s"],
        cmaes_reaches_grad_final_s=back,
        cmaes_ratio_to_grad_wall_clock=None if back is None else back / g["optimisation_s"],
    )
    return summary


def probe_memory(horizon: float, mode: str):
    """One gradient step of the default job at a training horizon (run in a fresh process).

    ``mode`` "forward", "reverse" (checkpointed blocks) or "reverse_plain" (jax.grad
    through the plain scan: compiled only, to read the footprint it would need)."""
    import tuning
    from tuning import _grad
    from tuning._train import initial_scores

    job = tuning.load_job(ROOT / "configs" / "tune_default.toml")
    job = replace(
        job,
        train=replace(job.train, horizon=horizon, steady_start=0.4 * horizon),
        gradient=replace(job.gradient, mode="reverse" if mode == "reverse_plain" else mode),
    )
    problem = tuning.prepare(job)
    ev = problem.evaluator()
    theta = problem.tuned.init_theta()
    initial_scores(ev, theta)
    if mode == "reverse_plain":
        kernels, seconds, finite = {}, float("nan"), True
        for gi, group in enumerate(problem.train.groups):
            static = _grad.Static(problem.tuned, ev.metrics, problem.axes, group.window)
            cot = np.ones((group.size, len(problem.axes), len(ev.metrics)), ev.dtype)
            args = (np.asarray(theta, ev.dtype), ev.smoothed(gi, job.smoothing.factor(0, 1)), cot)
            compiled, _ = _grad._compile(_grad._reverse, static, args)
            kernels[f"reverse_plain[{gi}]"] = _grad._footprint(compiled)
    else:
        ev.value_and_grad(theta, job.smoothing.factor(0, 1))  # compiles
        t0 = time.perf_counter()
        loss, grad = ev.value_and_grad(theta, job.smoothing.factor(0, 1))
        seconds = time.perf_counter() - t0
        finite = bool(np.isfinite(loss) and np.all(np.isfinite(grad)))
        kernels = {f"{k}[{g}]": v for (k, g), v in ev.memory.items() if k == mode}
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    variants = sum(g.size for g in problem.train.groups)
    return dict(horizon_s=horizon, mode=mode, variants=variants, gains=problem.tuned.size,
                kernel_bytes=sum(kernels.values()), kernels=kernels, peak_rss_bytes=rss,
                step_s=seconds, finite=finite)  # fmt: skip


def memory_table():
    rows = []
    for mode in ("forward", "reverse", "reverse_plain"):
        for horizon in (0.5, 2.0):
            cmd = [sys.executable, __file__, "--probe-memory", str(horizon), mode]
            out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout
            rows.append(json.loads(out.strip().splitlines()[-1]))
    return rows


def markdown(s) -> str:
    if "grad" not in s:
        return _memory_markdown(s)
    g, c, cmp = s["grad"], s["cmaes"], s["comparison"]
    lines = [
        "| | gradient (screen + forward mode) | CMA-ES (evosax) |", "|---|---|---|",
        f"| held-out objective, Table I -> tuned | {g['heldout_initial']:.4g} -> "
        f"{g['heldout_tuned']:.4g} ({100 * g['reduction']:.1f}% lower) | "
        f"{c['heldout_initial']:.4g} -> {c['heldout_tuned']:.4g} "
        f"({100 * c['reduction']:.1f}% lower) |",
        f"| keeps its lead over {', '.join(g['others'])} | {g['keeps_lead']} | {c['keeps_lead']} |",
        f"| optimisation wall-clock (compile apart) | {g['optimisation_s']:.1f} s | "
        f"{c['optimisation_s']:.1f} s |",
        f"| compile | {g['compile_s']:.1f} s | {c['compile_s']:.1f} s |",
        f"| tuning incl. setup and compile / whole job with report | {g['tuning_s']:.1f} / "
        f"{g['total_s']:.1f} s | {c['tuning_s']:.1f} / {c['total_s']:.1f} s |",
        f"| variant-steps simulated | {g['variant_steps']:.3g} | {c['variant_steps']:.3g} |",
    ]  # fmt: skip
    r = cmp["ratio_to_cmaes_wall_clock"]
    lines += ["", "Gradient reaches CMA-ES's final held-out cost: "
              + ("never in this run" if r is None else
                 f"after {cmp['grad_reaches_cmaes_final_s']:.1f} s = {r:.2f} x CMA-ES's "
                 "wall-clock")
              + "; CMA-ES reaches the gradient's final held-out cost: "
              + ("never" if cmp["cmaes_reaches_grad_final_s"] is None else
                 f"after {cmp['cmaes_reaches_grad_final_s']:.1f} s = "
                 f"{cmp['cmaes_ratio_to_grad_wall_clock']:.2f} x the gradient run's")
              + "."]  # fmt: skip
    return "\n".join(lines) + "\n" + _memory_markdown(s)


def _memory_markdown(s) -> str:
    lines = []
    if "memory" in s:
        lines += ["", "One gradient step over the training set (compiled footprint: XLA's memory "
                  "analysis, temp + arguments + outputs; peak RSS of the whole process, "
                  "compile included; step: the second call, compile excluded):", "",
                  "| gradient step | horizon | compiled footprint | peak RSS | step |",
                  "|---|---|---|---|---|"]  # fmt: skip
        for m in s["memory"]:
            mib, rss = m["kernel_bytes"] / 2**20, m["peak_rss_bytes"] / 2**20
            lines.append(f"| {m['mode']} | {m['horizon_s']:g} s | {mib:.2f} MiB | {rss:.0f} MiB "
                         f"| {m['step_s']:.1f} s |")  # fmt: skip
    return "\n".join(lines) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--job", default=str(ROOT / "configs" / "tune_default.toml"))
    ap.add_argument("--out", default="runs/bench_tuning")
    ap.add_argument("--skip-memory", action="store_true")
    ap.add_argument("--only-memory", action="store_true")
    ap.add_argument("--probe-memory", nargs=2, metavar=("HORIZON", "MODE"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", True)  # as the jaxlos command: held-out in float64
    if args.probe_memory:
        print(json.dumps(probe_memory(float(args.probe_memory[0]), args.probe_memory[1])))
        return
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.only_memory:
        previous = out / "results.json"
        summary = json.loads(previous.read_text()) if previous.exists() else {}
    else:
        summary = run_methods(args.job, out)
    if not args.skip_memory:
        summary["memory"] = memory_table()
    (out / "results.json").write_text(json.dumps(summary, indent=2, default=float) + "\n")
    table = markdown(summary)
    (out / "results.md").write_text(table)
    print(table)


if __name__ == "__main__":
    main()
