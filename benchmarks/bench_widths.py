"""Which smoothing widths make the tuner's gradient informative: the gradient check
(`jaxlos.tuning._check`: cosine with a central difference of the exact training
objective, smoothing bias) at the points a gradient run passed through, with the widths
of each ``[smoothing] follow`` rule there.

    python benchmarks/bench_widths.py RUN_DIR [--seed 0] [--out runs/bench_widths]

RUN_DIR: the folder of a finished ``jaxlos tune --method grad`` run (its report.json
names the job; ``--seed``: its training seed, where bench_tuning.py changed it).
Points (``--points``): the screened start, the run's mid-run evaluation and its result.
Widths at each: the initial gains' site RMS (``initial``), the point's own (``point``),
and at the start their geometric mean (``mean``'s first move); ``--sites``: also the
point's widths x0.3, and each site's alone x0.1 (which site bends the gradient);
``--window``: another ``[gradient] window``. Writes results.json and results.md under
--out.
"""

import argparse
import csv
import json
from dataclasses import replace
from pathlib import Path

import numpy as np


def _points(run: Path, tuned, mid_step: int) -> dict:
    report = json.loads((run / "report.json").read_text())
    rows = {int(r["step"]): r for r in csv.DictReader((run / "history.csv").open())}
    gains = {"screened": report["cost"]["screen"]["best_gains"]}
    if mid_step in rows:
        gains["mid"] = {n: float(rows[mid_step][n]) for n in tuned.names}
    gains["result"] = report["gains"]["tuned"]
    return {w: tuned.to_theta([g[n] for n in tuned.names]) for w, g in gains.items()}


def measure(run: Path, seed=None, points=("screened", "mid", "result"), sites=False,
            window=None) -> dict:
    from jaxlos.tuning import _check
    from jaxlos.tuning._runner import initial_scores
    from jaxlos.tuning._train import _mid_eval

    from jaxlos import SITES, tuning

    report = json.loads((run / "report.json").read_text())
    job = tuning.load_job(report["job_file"])
    if seed is not None:
        job = replace(job, train=replace(job.train, seed=seed))
    if window is not None:  # the tangents' window (truncated sensitivity; 0: whole horizon)
        job = replace(job, gradient=replace(job.gradient, window=window),
                      scenarios=tuple(replace(s, window=window) for s in job.scenarios))
    problem = tuning.prepare(job)
    ev = problem.evaluator()
    pad = job.optimizer.screen
    initial_scores(ev, problem.tuned.init_theta(), pad)
    initial = ev.widths
    factor = job.smoothing.factor(0, job.optimizer.steps)
    rows = []
    for where, theta in _points(run, problem.tuned, _mid_eval(job)).items():
        if where not in points:
            continue
        _, rms = ev.population(np.repeat(theta[None], pad, axis=0), 0.0)
        point = ev.widths_from([s[0] for s in rms])
        rules = {"initial": initial, "point": point}
        if where == "screened":
            rules["mean"] = [{k: np.sqrt(a[k] * b[k]) for k in a} for a, b in zip(initial, point)]
        if sites:  # which site's smoothing bends the gradient: all narrower, then one
            rules["point x0.3"] = [{k: 0.3 * v for k, v in w.items()} for w in point]
            for site in SITES:
                if all(not np.any(w[site]) for w in point):
                    continue  # a site this job does not have
                rules[f"point, {site} x0.1"] = [dict(w, **{site: 0.1 * w[site]}) for w in point]
        for rule, widths in rules.items():
            ev.widths = widths
            c = _check.check_gradient(ev, theta, factor, where, pad_to=pad)
            rows.append(dict(where=where, rule=rule, cosine=c.as_dict()["cosine"], bias=c.bias,
                             informative=c.informative))  # fmt: skip
            print(where, rule, _check.describe(c), flush=True)
    return dict(job=job.name, run=str(run), factor=factor, window=job.gradient.window, rows=rows)


def markdown(s) -> str:
    steps = list(s["rows"][0]["cosine"])
    lines = [f"{s['job']} (run {s['run']}), factor {s['factor']:g}, window "
             f"{s.get('window')}:", "",
             "| point | widths | " + " | ".join(f"cosine h={h}" for h in steps)
             + " | bias | informative |", "|---|---|" + "---|" * (len(steps) + 2)]  # fmt: skip
    for r in s["rows"]:
        cos = " | ".join(f"{r['cosine'][h]:+.2f}" for h in steps)
        lines.append(f"| {r['where']} | {r['rule']} | {cos} | {100 * r['bias']:+.1f}% | "
                     f"{'yes' if r['informative'] else 'no'} |")  # fmt: skip
    return "\n".join(lines) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--seed", type=int, default=None)
    ap.add_argument("--points", default="screened,mid,result")
    ap.add_argument("--sites", action="store_true", help="also each site's width x0.1 alone")
    ap.add_argument("--window", type=int, default=None, help="[gradient] window for the checks")
    ap.add_argument("--out", type=Path, default=Path("runs/bench_widths"))
    args = ap.parse_args(argv)
    import jaxlos  # noqa: E402  (the command's XLA settings, before JAX starts)

    jaxlos.use_fast_cpu()
    import jax

    jax.config.update("jax_enable_x64", True)  # as the jaxlos command
    summary = measure(args.run.resolve(), args.seed, args.points.split(","), args.sites,
                      args.window)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(json.dumps(summary, indent=2) + "\n")
    (args.out / "results.md").write_text(markdown(summary))
    print(markdown(summary))


if __name__ == "__main__":
    main()
