"""Gain-tuning benchmark: which tuner does best on a job at equal wall-clock.

    python benchmarks/bench_tuning.py [--job configs/tune_default.toml] [--out runs/bench_tuning]
        [--methods grad,grad_x4,zeroth,cmaes] [--seeds 0,2,3] [--skip-memory]
        [--from-runs DIR ...]

Each method runs the job on each training seed (seed-major, alternating methods), with
the jaxlos command's XLA settings, and is scored on the job's one held-out set on the
exact model. Printed: methods x seeds x (held-out, held-out had the run stopped at the
shortest method's mean optimisation wall-clock, optimisation wall-clock, compile, whole
job, variant-steps), the means, and the method with the lowest mean held-out at equal
wall-clock. A result's held-out cost over time is the held-out objective of its
best-so-far gains by the exact training objective (scored afterwards, in one batched
call). Methods: ``grad`` (the job as shipped), ``grad_point`` / ``grad_mean`` /
``grad_initial`` (``[smoothing] follow``: widths from each new best point, averaged
with the widths before, or the initial gains' throughout), ``grad_xK`` (K Adam chains side by side
from the screen's best), ``grad_full`` (full-horizon tangents), ``homotopy`` and
``homotopy_xK`` (widths from 1x down to 0.03x their RMS over the run), ``zeroth``
(zeroth-order estimates of the exact objective, same Adam), ``alpha`` and ``alpha_xK``
(the alpha-order mix of the two, `tuning._train.alpha_order`), ``cmaes``, ``cmaes_screen``
(from the screen's best), ``cmaes_gN`` (N generations), ``cmaes_grad[N]`` (a candidate
along the smoothed gradient injected every N generations, default 1). Also the peak memory of one
gradient step (``--skip-memory`` leaves it out). Writes results.json and results.md under
--out. Wall-clock is what the comparison is about: run it on an otherwise idle machine.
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
    from jaxlos.tuning._runner import initial_scores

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


def _variant(job, name):
    """The job as method ``name`` runs it: ``(job, tune method)``."""
    o, g = job.optimizer, job.gradient
    if name == "cmaes":
        return job, "cmaes"
    if name == "cmaes_screen":  # CMA-ES from the best of the exact-model screen
        return replace(job, cmaes=replace(job.cmaes, start="screen")), "cmaes"
    if name.startswith("cmaes_grad"):  # a gradient candidate injected every N generations
        every = int(name[10:] or 1)
        return replace(job, cmaes=replace(job.cmaes, gradient_every=every)), "cmaes"
    if name.startswith("cmaes_g"):  # another number of generations
        return replace(job, cmaes=replace(job.cmaes, generations=int(name[7:]))), "cmaes"
    if name == "grad":
        return job, "grad"
    for rule in ("initial", "mean", "point"):  # how the widths follow the gains
        if name == f"grad_{rule}":
            return replace(job, smoothing=replace(job.smoothing, follow=rule)), "grad"
    if name.startswith("homotopy"):  # widths from 1x down to 0.03x their RMS over the run
        job = replace(job, smoothing=replace(job.smoothing, factors=(1.0, 0.03)))
        return _variant(job, "grad" + name[len("homotopy") :])
    if name.startswith("grad_x"):  # several Adam chains side by side
        return replace(job, optimizer=replace(o, starts=int(name[6:]))), "grad"
    if name == "grad_full":  # full-horizon tangents instead of truncated windows
        # each scenario's window was resolved from [gradient] window when the job loaded
        scenarios = tuple(replace(s, window=0) for s in job.scenarios)
        return replace(job, gradient=replace(g, window=0), scenarios=scenarios), "grad"
    if name == "zeroth":  # zeroth-order estimates of the exact objective, same Adam
        return replace(job, gradient=replace(g, estimator="zeroth")), "grad"
    if name.startswith("alpha"):  # Suh et al.'s alpha-order mix of first and zeroth order
        job = replace(job, gradient=replace(g, estimator="alpha"))
        return _variant(job, "grad" + name[len("alpha") :])
    raise SystemExit(f"--methods: unknown method {name!r}")


def _mix(history) -> dict:
    """How much the gradient counted in a run: the alpha-order mix's mean first-order
    share, and the mean rank of CMA-ES's gradient candidates in their generation."""
    out = {}
    alphas = [r["alpha"] for r in history if "alpha" in r]
    ranks = [r["gradient_rank"] for r in history if r.get("gradient_rank", "") != ""]
    if alphas:
        out["mean_alpha"] = float(np.mean(alphas))
    if ranks:
        out["mean_gradient_rank"] = float(np.mean(ranks))
    return out


def at_time(curve, t):
    """The held-out objective of a run's selected result had it stopped at ``t``."""
    held = [h for s, h in curve if s <= t * (1 + 1e-9)]
    return held[-1] if held else float("nan")


def run_methods(job_path, out, methods, seeds, from_runs=()):
    """Each method on each training seed (seed-major, so that the host's slow and fast
    phases fall on every method), scored on the one held-out set. ``from_runs``: folders
    of earlier runs of this script (``<method>_seed<seed>`` in each) to score instead of
    running: the runs of several processes in one table."""
    from jaxlos.tuning._tune import tune

    from jaxlos import tuning

    base = tuning.load_job(job_path)
    runs = {m: [] for m in methods}
    for seed in seeds:
        for m in methods:
            job, method = _variant(replace(base, train=replace(base.train, seed=seed)), m)
            t0 = time.perf_counter()
            if from_runs:
                result, report = _saved_run(from_runs, f"{m}_seed{seed}")
                total = report["timing"]["total_s"]
            else:
                result, report = tune(job, out / f"{m}_seed{seed}", method=method,
                                      overwrite=True, progress=False)  # fmt: skip
                total = time.perf_counter() - t0
            problem = tuning.prepare(job)
            obj = report["heldout"]["objective"]
            runs[m].append(dict(
                seed=seed, heldout_initial=obj["initial"], heldout_tuned=obj["tuned"],
                keeps_lead=report["verdicts"]["keeps_lead"], optimisation_s=result.elapsed_s,
                compile_s=result.compile_s, total_s=total,
                variant_steps=result.variant_steps, curve=heldout_curve(problem, result),
                estimator=getattr(result, "estimator", None), **_mix(result.history),
                train_exact=result.exact_final,
                checks=[dict(where=c["where"], cosine=c["cosine"]) for c in result.checks],
            ))  # fmt: skip
            print(f"{m} seed {seed}: held-out {obj['initial']:.4g} -> {obj['tuned']:.4g}, "
                  f"optimisation {result.elapsed_s:.1f} s, compile {result.compile_s:.1f} s, "
                  f"whole job {total:.1f} s", flush=True)  # fmt: skip
    # Equal optimisation wall-clock: every run scored at the shortest mean budget.
    budget = min(np.mean([r["optimisation_s"] for r in rs]) for rs in runs.values())
    summary = {"methods": {}, "equal_wall_clock_s": float(budget), "seeds": list(seeds)}
    for m, rs in runs.items():
        at_budget = [at_time(r["curve"], budget) for r in rs]
        summary["methods"][m] = dict(
            runs=rs, mean_heldout=float(np.mean([r["heldout_tuned"] for r in rs])),
            mean_heldout_at_budget=float(np.nanmean(at_budget)) if np.isfinite(
                at_budget).any() else float("nan"), heldout_at_budget=at_budget,
            mean_optimisation_s=float(np.mean([r["optimisation_s"] for r in rs])),
            mean_total_s=float(np.mean([r["total_s"] for r in rs])),
        )  # fmt: skip
    best = min(summary["methods"], key=lambda m: summary["methods"][m]["mean_heldout_at_budget"])
    summary["best_at_equal_wall_clock"] = best
    if "cmaes" in runs:  # the gradient target's yardstick: every method at CMA-ES's mean wall-clock
        t = summary["methods"]["cmaes"]["mean_optimisation_s"]
        summary["cmaes_wall_clock_s"] = t
        for m, rs in runs.items():
            held = [at_time(r["curve"], t) for r in rs]
            summary["methods"][m]["mean_heldout_at_cmaes"] = float(np.nanmean(held))
    return summary


def _saved_run(folders, name):
    """``(result, report)`` of a finished run from its folder (report.json, history.csv),
    the first of ``folders`` that holds ``name``: what `run_methods` reads of a result."""
    import csv
    from types import SimpleNamespace

    for folder in folders:
        run = Path(folder) / name
        if (run / "report.json").is_file():
            break
    else:
        raise SystemExit(f"--from-runs: no finished run {name} in {', '.join(map(str, folders))}")
    report = json.loads((run / "report.json").read_text())
    history = [{k: _number(v) for k, v in row.items()}
               for row in csv.DictReader((run / "history.csv").open())]  # fmt: skip
    c, g = report["cost"], report["cost"]["gradient"]
    result = SimpleNamespace(
        history=history, screen=c["screen"], elapsed_s=c["wall_clock_s"],
        compile_s=c["compile_s"], variant_steps=c["variant_steps"],
        estimator=g["estimator"] if report["cost"]["method"] == "grad" else None,
        checks=g["checks"], exact_final=c["train_objective_exact"]["tuned"],
    )  # fmt: skip
    return result, report


def _number(v):
    try:
        return float(v)
    except ValueError:
        return v


def probe_memory(horizon: float, mode: str):
    """One gradient step of the default job at a training horizon (run in a fresh process).

    ``mode`` "forward", "reverse" (checkpointed blocks) or "reverse_plain" (jax.grad
    through the plain scan: compiled only, to read the footprint it would need)."""
    from jaxlos.tuning import _grad
    from jaxlos.tuning._runner import initial_scores

    from jaxlos import tuning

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
    if "methods" not in s:
        return _memory_markdown(s)
    first = next(iter(s["methods"].values()))["runs"][0]
    lines = [
        f"Held-out objective on the exact model (Table I: {first['heldout_initial']:.4g}); "
        f"each method on training seeds {s['seeds']}; equal wall-clock: every run scored "
        f"as if stopped at {s['equal_wall_clock_s']:.1f} s of optimisation (the shortest "
        "method's mean).", "",
        "| method | seed | held-out | at equal wall-clock | optimisation | compile | "
        "whole job | variant-steps |", "|---|---|---|---|---|---|---|---|",
    ]  # fmt: skip
    for m, v in s["methods"].items():
        for r, h in zip(v["runs"], v["heldout_at_budget"]):
            lines.append(f"| {m} | {r['seed']} | {r['heldout_tuned']:.4g} | {h:.4g} | "
                         f"{r['optimisation_s']:.1f} s | {r['compile_s']:.1f} s | "
                         f"{r['total_s']:.1f} s | {r['variant_steps']:.3g} |")  # fmt: skip
    at_cmaes = "cmaes_wall_clock_s" in s
    extra = f" at CMA-ES's {s['cmaes_wall_clock_s']:.1f} s |" if at_cmaes else ""
    lines += ["", "| method | mean held-out | mean at equal wall-clock |" + extra
              + " mean optimisation | mean whole job |",
              "|---|---|---|" + "---|" * (2 + at_cmaes)]  # fmt: skip
    for m, v in s["methods"].items():
        cell = f" {v['mean_heldout_at_cmaes']:.4g} |" if at_cmaes else ""
        times = f" {v['mean_optimisation_s']:.1f} s | {v['mean_total_s']:.1f} s |"
        lines.append(f"| {m} | {v['mean_heldout']:.4g} | {v['mean_heldout_at_budget']:.4g} |"
                     + cell + times)  # fmt: skip
    for key, what in (
        ("mean_alpha", "mean alpha (first-order share of the step)"),
        (
            "mean_gradient_rank",
            "gradient candidates' mean rank in their "
            "generation (1: best; a random sample's is (population + 1) / 2)",
        ),
    ):
        per = {m: [r[key] for r in v["runs"] if key in r] for m, v in s["methods"].items()}
        per = {m: x for m, x in per.items() if x}
        if per:
            cells = "; ".join(f"{m} " + " / ".join(f"{x:.2f}" for x in xs) for m, xs in per.items())
            lines += ["", f"{what[0].upper() + what[1:]}, per seed: {cells}."]
    checked = [(m, r) for m, v in s["methods"].items() for r in v["runs"] if r.get("checks")]
    if checked:  # the gradient check along each run (`tuning._check`)
        lines += ["", "Gradient check along the runs: cosine with the exact model's central "
                  "difference at h = " + " / ".join(checked[0][1]["checks"][0]["cosine"])
                  + " (log-gain units), per checked point:", "",
                  "| method | seed | estimator | " + " | ".join(
                      c["where"] for c in checked[0][1]["checks"]) + " |",
                  "|---|---|---|" + "---|" * len(checked[0][1]["checks"])]  # fmt: skip
        for m, r in checked:
            cells = " | ".join(" / ".join(f"{x:+.2f}" for x in c["cosine"].values())
                               for c in r["checks"])  # fmt: skip
            lines.append(f"| {m} | {r['seed']} | {r['estimator']} | {cells} |")
    lines += ["", f"Lowest mean held-out at equal wall-clock: **{s['best_at_equal_wall_clock']}**."]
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
    ap.add_argument(
        "--methods",
        default="grad,grad_x4,zeroth,cmaes",
        help="comma-separated: grad, grad_xK (K chains), grad_full, zeroth, cmaes",
    )
    ap.add_argument("--seeds", default="0,2,3", help="training seeds (the held-out seed is 1)")
    ap.add_argument("--skip-memory", action="store_true")
    ap.add_argument("--from-runs", nargs="+", default=(), metavar="DIR",
                    help="score the finished runs in these folders instead of running")
    ap.add_argument("--only-memory", action="store_true")
    ap.add_argument("--probe-memory", nargs=2, metavar=("HORIZON", "MODE"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    import jaxlos  # noqa: E402  (the command's XLA settings, before JAX starts)

    jaxlos.use_fast_cpu()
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
        methods = [m.strip() for m in args.methods.split(",") if m.strip()]
        seeds = [int(x) for x in args.seeds.split(",")]
        summary = run_methods(args.job, out, methods, seeds, args.from_runs)
    if not args.skip_memory:
        summary["memory"] = memory_table()
    (out / "results.json").write_text(json.dumps(summary, indent=2, default=float) + "\n")
    table = markdown(summary)
    (out / "results.md").write_text(table)
    print(table)


if __name__ == "__main__":
    main()
