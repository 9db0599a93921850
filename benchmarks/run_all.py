"""Run the jaxlos benchmark suite: one table on stdout, everything in JSON.

    python benchmarks/run_all.py [--quick] [--out runs/bench] [--overwrite] [--full]
        [--only TEXT]

- variant-steps/s of `jaxlos.simulate_batch` at batch 1, 64, 1024, 4096, 16384, float64
  and float32, for Case 2 (pitch loop, prescribed yaw), Case 1 (cross-coupling, mass
  unbalance) and the closed-loop 2-DOF mode (Case 1 with both axes driven); with the
  command's settings, the same held to AVX2 (what a CPU without AVX-512 runs), and XLA's
  defaults;
- the same Case 2 loop in numpy (vectorized over the batch) and in plain Python (one
  variant), with the check that the numpy loop gives jaxlos' numbers;
- the cost of a gradient over the six SOSMC+FTDO gains: forward mode and checkpointed
  reverse mode as ratios to the forward simulation, peak memory for 0.5 s and 2 s;
- compile times of each function;
- in a user's own process (`benchmarks/user_process.py`): `simulate_batch` and a user's
  scan of the imported step (``jax.jit(jax.vmap(...))`` and ``jaxlos.map_variants``),
  timed alternately, under XLA's defaults, after `jaxlos.use_fast_cpu()`, and with the
  command's flags set before the process starts.

Each measurement runs in its own process (float32 without x64, memory from a fresh
process). ``--quick`` measures a subset with fewer repeats and shorter calls (about three
minutes; indicative only);
``--full`` also runs the 4096-variant 2 s gradients for their peak memory (long);
``--only TEXT`` runs only the tasks whose label holds TEXT (e.g. ``--only "own process"``).
Timings are wall-clock medians: on a machine shared with other work they are noisy,
so quote numbers from a quiet machine.
"""

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
BATCHES = (1, 64, 1024, 4096, 16384)
SCENARIOS = ("case2", "case1", "two_axis")
# Two settings of XLA, measured side by side: the one the ``jaxlos`` command starts with
# (`jaxlos.use_fast_cpu`: each while loop one kernel, one CPU device per core with
# the batch split over them) and XLA's defaults, which code importing jaxlos gets unless
# it sets XLA_FLAGS itself. "jaxlos AVX2" is the command's settings with the code
# generator held to AVX2 (``--xla_cpu_max_isa``): what a CPU without AVX-512 (most laptops,
# many servers) runs, measured on any x86 machine.
AVX2 = "jaxlos AVX2"
SETTINGS = ("jaxlos", AVX2, "default")
# The command's settings with XLA's multi-output fusion on as well, for the gradient cost
# only: forward mode is much faster with it, reverse mode much slower, and the command
# leaves it off (benchmarks/README.md, "XLA settings").
MOF = "jaxlos+multi-output-fusion"
# A user's own process: it starts with no XLA_FLAGS, and "use_fast_cpu()" calls that
# first; "jaxlos" is the command's process (the flags set before it starts).
USER_SETTINGS = ("default", "use_fast_cpu()", "jaxlos")
CLEAN_START = ("default", "use_fast_cpu()")
REPEAT = "case2 (again, last)"  # the Case 2 float64 run repeated at the end of the suite
TARGETS = dict(
    case2_f64_4096=4.5e7, case2_f32_4096=9e7, others_within=2.0, over_numpy=20.0,
    jacfwd_ratio=4.0, reverse_memory_bytes=2e9, compile_s=10.0,
)  # fmt: skip


def xla_flags(setting: str) -> str:
    """XLA_FLAGS added for a setting ("" for XLA's defaults)."""
    if setting == "default":
        return ""
    from jaxlos._fast_cpu import fast_xla_flags

    flags = fast_xla_flags({})
    if setting == AVX2:
        flags += " --xla_cpu_max_isa=AVX2"
    if setting == MOF:
        one_kernel = "xla_cpu_small_while_loop_byte_threshold=1000000000"
        flags = flags.replace(one_kernel, one_kernel + ",xla_cpu_use_multi_output_fusion=true")
    return flags


def plan(quick: bool, full: bool):
    """The worker tasks: ``(label, function name, kwargs, timeout seconds)``."""
    tasks = []
    reps = 3 if quick else 5
    target = 1e6 if quick else 4e6
    for setting in SETTINGS:
        for scenario in SCENARIOS:
            for dtype in ("float64", "float32"):
                main = (scenario, dtype) == ("case2", "float64")
                if setting != "jaxlos" and not (scenario == "case2" or dtype == "float64"):
                    continue  # XLA's defaults and AVX2: Case 2 and the float64 loops
                if quick:
                    batches = (1024, 4096) if main else (4096,)
                else:
                    batches = BATCHES
                kw = dict(scenario=scenario, dtype=dtype, batches=batches, target=target,
                          reps=reps, xla_flags=xla_flags(setting), setting=setting)  # fmt: skip
                tasks.append((f"throughput {scenario} {dtype} ({setting} XLA settings)",
                              "jaxlos_throughput", kw, 900))  # fmt: skip
        for dtype in ("float64", "float32") if setting != AVX2 else ():
            batches = (4096,) if quick else (1024, 4096, 16384)
            # 4x longer calls: the whole run_batch call is timed, host-side work included
            kw = dict(dtype=dtype, batches=batches, target=4 * target, reps=reps,
                      xla_flags=xla_flags(setting), setting=setting)  # fmt: skip
            tasks.append((f"throughput k1 grid {dtype} ({setting} XLA settings)",
                          "gain_grid_throughput", kw, 900))  # fmt: skip
    tasks.append(("numpy and python baselines", "baselines", dict(reps=2 if quick else 3), 600))
    grad = dict(batch=64, n_rate=256, reps=3) if quick else dict(batch=256, n_rate=1024, reps=5)
    for setting in ("jaxlos",) if quick else ("jaxlos", "default", MOF):
        kw = dict(grad, xla_flags=xla_flags(setting), setting=setting)
        tasks.append((f"gradient cost ({setting} XLA settings)", "gradient_cost", kw, 900))
    # 0.5 s and 2 s at 10 kHz; fewer variants for 2 s to keep the suite near 10 minutes.
    flags = xla_flags("jaxlos")
    sizes = [(256, 5000)] if quick else [(1024, 5000), (512, 20000)]
    for mem_batch, n_rate in sizes:
        for mode in ("jacfwd", "reverse_checkpointed"):
            kw = dict(mode=mode, batch=mem_batch, n_rate=n_rate, run=True, xla_flags=flags)
            tasks.append((f"memory {mode} {mem_batch}x{n_rate}", "gradient_memory", kw, 1200))
    for mode in ("reverse_checkpointed", "reverse_plain", "jacfwd"):
        kw = dict(mode=mode, batch=4096, n_rate=20000, run=full and mode != "reverse_plain",
                  xla_flags=flags)  # fmt: skip
        tasks.append((f"memory {mode} 4096x20000", "gradient_memory", kw, 3600))
    # The headline again, last: a shared machine's speed moves by up to 20% from one
    # minute to the next, and one slow phase in the first run would set every ratio.
    kw = dict(scenario="case2", dtype="float64", batches=(1024, 4096), target=target,
              reps=reps, xla_flags=xla_flags("jaxlos"), setting="jaxlos", label=REPEAT)  # fmt: skip
    tasks.append(("throughput case2 float64 again (jaxlos XLA settings)", "jaxlos_throughput",
                  kw, 900))  # fmt: skip
    for setting in USER_SETTINGS:
        kw = dict(batch=4096, target=target, reps=reps, fast=setting == "use_fast_cpu()",
                  xla_flags=xla_flags(setting) if setting == "jaxlos" else "",
                  setting=setting)  # fmt: skip
        tasks.append((f"user's own process, case2 float64 ({setting})",
                      "user_process_throughput", kw, 900))  # fmt: skip
    return tasks


def worker(name: str, kwargs: dict):
    """Run one task in this process and print its JSON result."""
    from benchmarks import gradient, throughput, user_process

    fn = {
        "jaxlos_throughput": throughput.jaxlos_throughput,
        "gain_grid_throughput": throughput.gain_grid_throughput,
        "baselines": throughput.baselines,
        "gradient_cost": gradient.gradient_cost,
        "gradient_memory": gradient.gradient_memory,
        "user_process_throughput": user_process.user_process_throughput,
    }[name]
    setting = kwargs.pop("setting", None)
    label = kwargs.pop("label", None)
    kwargs.pop("xla_flags", None)  # run_task put them in this process' XLA_FLAGS
    result = fn(**kwargs)
    for rec in result if isinstance(result, list) else [result]:
        if setting:
            rec.update(setting=setting, xla_flags=os.environ.get("XLA_FLAGS", ""))
        if label:
            rec.update(scenario=label)
    print("RESULT " + json.dumps(result), flush=True)


def run_task(name, kwargs, timeout):
    cmd = [sys.executable, "-m", "benchmarks.run_all", "--worker", name, json.dumps(kwargs)]
    env = dict(os.environ)
    if kwargs.get("xla_flags"):
        env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " " + kwargs["xla_flags"]).strip()
    if kwargs.get("setting") in CLEAN_START:
        env.pop("XLA_FLAGS", None)
    t0 = time.perf_counter()
    try:
        proc = subprocess.run(
            cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout, env=env
        )
    except subprocess.TimeoutExpired:
        return dict(error=f"timed out after {timeout} s"), time.perf_counter() - t0
    for line in proc.stdout.splitlines():
        if line.startswith("RESULT "):
            return json.loads(line[len("RESULT ") :]), time.perf_counter() - t0
    return dict(error=(proc.stderr or proc.stdout)[-2000:]), time.perf_counter() - t0


def _g(x, digits=3):
    return "-" if x is None else f"{x:.{digits}g}" if isinstance(x, float) else str(x)


def _sci(x):
    return "-" if x is None else f"{x:.2e}"


SETTING_TITLE = {
    "jaxlos": 'as the jaxlos command runs it (XLA_FLAGS="{flags}")',
    AVX2: 'as the jaxlos command runs it, code for AVX2 only (XLA_FLAGS="{flags}")',
    "default": "with XLA's default settings (code importing jaxlos, XLA_FLAGS unset)",
}


def _by_setting(records):
    """setting -> (scenario, dtype) -> batch -> record."""
    out = {}
    for rec in records:
        setting = rec.get("setting", "default")
        out.setdefault(setting, {}).setdefault((rec["scenario"], rec["dtype"]), {})[
            rec["batch"]
        ] = rec
    return out


def tables(results) -> str:
    """The markdown tables of a results dict."""
    lines = []
    rows = _by_setting(results["throughput"])
    for setting, table in rows.items():
        flags = next(iter(next(iter(table.values())).values())).get("xla_flags", "")
        batches = sorted({b for r in table.values() for b in r})
        title = SETTING_TITLE[setting].format(flags=flags)
        lines += [f"Variant-steps/s of simulate_batch, {title}; median, compile time of the "
                  "largest batch:", ""]  # fmt: skip
        lines.append("| loop | dtype | " + " | ".join(f"B={b}" for b in batches) + " | compile s |")
        lines.append("|---|---|" + "---|" * (len(batches) + 1))
        for (scenario, dtype), recs in table.items():
            cells = [_sci(recs[b]["variant_steps_per_s"]) if b in recs else "-" for b in batches]
            c = recs[max(recs)]["compile_s"]
            lines.append(f"| {scenario} | {dtype} | " + " | ".join(cells) + f" | {c:.1f} |")
        lines.append("")
    base = results.get("baselines")
    if base:
        lines += ["Same Case 2 loop, float64, side by side (this run):", ""]
        lines.append("| implementation | batch | variant-steps/s | jaxlos / it |")
        lines.append("|---|---|---|---|")
        ours = rows.get("jaxlos", rows.get("default", {}))
        for rec in base["records"]:
            b = rec["batch"]
            jl = ours.get((rec.get("scenario", "case2"), "float64"), {})
            ratio = jl[b]["variant_steps_per_s"] / rec["variant_steps_per_s"] if b in jl else None
            lines.append(
                f"| {rec['implementation']} | {b} | {_sci(rec['variant_steps_per_s'])} | "
                f"{_g(ratio)} |"
            )
        for setting, table in rows.items():
            for scenario in ("case2", REPEAT, "case2 k1 grid (run_batch)"):
                for b, rec in sorted(table.get((scenario, "float64"), {}).items()):
                    if b in (1, 1024, 4096):
                        v = _sci(rec["variant_steps_per_s"])
                        lines.append(f"| jaxlos {scenario} ({setting}) | {b} | {v} | |")
        chk = base["check"]
        lines.append("")
        lines.append(
            "numpy loop vs jaxlos (max relative difference, "
            + ", ".join(
                f"{k}: rate trace {v['rate_trace']:.1e}, final state {v['final_state']:.1e}, "
                f"RMS error {v['rms_error']:.1e}"
                for k, v in chk.items()
            )
            + ")"
        )
        lines.append("")
    for grad in results.get("gradient", []):
        if "functions" not in grad:
            continue
        lines += [
            f"Gradient over 6 gains, Case 2, {grad['batch']} variants x {grad['horizon_s']} s, "
            f"{grad.get('setting', 'default')} XLA settings (forward = the objective alone; "
            "forward vs reverse gradients agree to "
            f"{grad['forward_vs_reverse_max_rel_diff']:.1e}):",
            "",
            "| function | seconds | ratio to forward | compile s |",
            "|---|---|---|---|",
        ]  # fmt: skip
        for name, rec in grad["functions"].items():
            lines.append(
                f"| {name} | {rec['seconds']:.3g} | {rec['ratio_to_forward']:.2f} | "
                f"{rec['compile_s']:.1f} |"
            )
        lines.append("")
    mem = results.get("memory")
    if mem:
        lines += [
            "Memory of a gradient (jaxlos XLA settings), each in a fresh process: peak resident",
            "memory while it runs, resident memory just before (jax, code, inputs), XLA's",
            "planned temporaries:",
            "",
            "| mode | variants x horizon | run peak RSS GB | RSS before GB | XLA temp GB | run s |",
            "|---|---|---|---|---|---|",
        ]
        for rec in mem:
            if "error" in rec:
                lines.append(f"| {rec.get('label', '?')} | error | | | | |")
                continue
            rss = rec.get("run_peak_rss_bytes")
            lines.append(
                f"| {rec['mode']} | {rec['batch']} x {rec['horizon_s']:g} s | "
                f"{_g(rss / 1e9) if rss else 'not run'} | {rec['rss_ready_bytes'] / 1e9:.3g} | "
                f"{rec['xla_temp_bytes'] / 1e9:.3g} | {_g(rec.get('run_s'))} |"
            )
        lines.append("")
    lines += user_process_table(results.get("user_process", []))
    if not results["throughput"] and not results.get("gradient"):
        return "\n".join(lines)  # --only ran none of the targets' measurements
    lines += ["Targets:", ""]
    if results.get("quick"):
        lines += [
            "(`--quick`: calls of 1e6 variant-steps, a few milliseconds each, so the cost of a "
            "call weighs in, and a 64-variant x 0.026 s gradient; indicative only, the full "
            "run is what the targets are judged on)",
            "",
        ]
    lines += [f"- {t}" for t in targets(results)]
    return "\n".join(lines)


def user_process_table(records) -> list:
    """The lines of the "user's own process" table (none without records)."""
    if not records:
        return []
    lines = [
        "Case 2 float64, 4096 variants, in a user's own process: each setting one process, "
        "its three ways timed alternately (paired ratio: median of the per-round time "
        "ratios to simulate_batch in that process):",
        "",
        "| setting | how it is run | devices | variant-steps/s | paired ratio | compile s |",
        "|---|---|---|---|---|---|",
    ]
    for rec in records:
        lines.append(
            f"| {rec['setting']} | {rec['scenario'].removeprefix('case2 ')} | {rec['devices']} | "
            f"{_sci(rec['variant_steps_per_s'])} | {rec['paired_ratio_to_simulate_batch']:.2f} | "
            f"{rec['compile_s']:.1f} |"
        )
    worst = max(rec["max_rel_diff_rms_to_simulate_batch"] for rec in records)
    return lines + [
        "",
        f"(RMS error against simulate_batch's: max relative difference {worst:.1e})",
        "",
    ]


def targets(results):
    """One line per target and XLA setting: measured, target, met or not."""
    out = []

    def line(what, value, goal, ok):
        return f"{what}: {value} (target {goal}) -> {'met' if ok else 'NOT met'}"

    rows = _by_setting(results["throughput"])
    for setting, table in rows.items():
        tp = {k: {b: r["variant_steps_per_s"] for b, r in v.items()} for k, v in table.items()}
        # Case 2's two runs: the ratios take the faster (stricter for "within 2x"; both
        # are shown against numpy, met only if both are)
        c2_runs = [tp.get((sc, "float64"), {}).get(4096) for sc in ("case2", REPEAT)]
        c2_runs = [v for v in c2_runs if v]
        c2 = max(c2_runs, default=None)
        for (scenario, dtype), goal in (
            (("case2", "float64"), "case2_f64_4096"),
            ((REPEAT, "float64"), "case2_f64_4096"),
            (("case2", "float32"), "case2_f32_4096"),
            (("case2 k1 grid (run_batch)", "float64"), "case2_f64_4096"),
            (("case2 k1 grid (run_batch)", "float32"), "case2_f32_4096"),
        ):
            v = tp.get((scenario, dtype), {}).get(4096)
            if v:
                ok = v >= TARGETS[goal]
                what = f"[{setting}] {scenario} {dtype} B=4096"
                out.append(line(what, _sci(v), _sci(TARGETS[goal]), ok))
        for sc in ("case1", "two_axis"):
            v = tp.get((sc, "float64"), {}).get(4096)
            if v and c2:
                ok = c2 / v <= TARGETS["others_within"]
                runs = f" (the faster of its {len(c2_runs)} runs)" if len(c2_runs) > 1 else ""
                out.append(line(f"[{setting}] {sc} float64 B=4096 within 2x of Case 2{runs}",
                                f"{c2 / v:.2f}x slower", "<= 2x", ok))  # fmt: skip
        base = results.get("baselines")
        for rec in base["records"] if base else []:
            scenario = rec.get("scenario", "case2")
            runs = [tp.get((scenario, "float64"), {}).get(4096)]
            if scenario == "case2":
                runs = c2_runs
            runs = [v for v in runs if v]
            if rec["implementation"].startswith("numpy") and rec["batch"] == 4096 and runs:
                rs = [v / rec["variant_steps_per_s"] for v in runs]
                what = f"[{setting}] jaxlos / {rec['implementation']} at B=4096"
                ok = min(rs) >= TARGETS["over_numpy"]
                out.append(line(what, " and ".join(f"{r:.1f}x" for r in rs), ">= 20x", ok))
        worst = max(r[max(r)]["compile_s"] for r in table.values())
        out.append(line(f"[{setting}] simulate compile (slowest loop)", f"{worst:.1f} s", "< 10 s",
                        worst < TARGETS["compile_s"]))  # fmt: skip
    for grad in results.get("gradient", []):
        if "functions" not in grad:
            continue
        setting = grad.get("setting", "default")
        r = grad["functions"]["jacfwd"]["ratio_to_forward"]
        ok = r <= TARGETS["jacfwd_ratio"]
        size = f"{grad['batch']} variants x {grad['horizon_s']:g} s"
        out.append(line(f"[{setting}] forward-mode gradient (6 gains, {size}) / forward",
                        f"{r:.2f}", "<= 4", ok))  # fmt: skip
        worst = max(rec["compile_s"] for rec in grad["functions"].values())
        out.append(line(f"[{setting}] gradient compile (slowest)", f"{worst:.1f} s", "< 10 s",
                        worst < TARGETS["compile_s"]))  # fmt: skip
    for rec in results.get("memory", []):
        if rec.get("mode") == "reverse_checkpointed" and rec.get("batch") == 4096:
            v = rec.get("run_peak_rss_bytes") or rec["xla_temp_bytes"]
            src = "run peak RSS" if rec.get("run_peak_rss_bytes") else "XLA plan"
            out.append(line(f"checkpointed reverse 4096 x 2 s ({src})", f"{v / 1e9:.2f} GB",
                            "< 2 GB", v < TARGETS["reverse_memory_bytes"]))  # fmt: skip
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="a subset, fewer repeats")
    ap.add_argument("--full", action="store_true", help="also run the 4096 x 2 s gradients")
    ap.add_argument("--out", default="runs/bench", help="output folder (default runs/bench)")
    ap.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    ap.add_argument("--only", metavar="TEXT", help="only the tasks whose label holds TEXT")
    ap.add_argument("--worker", nargs=2, metavar=("TASK", "JSON"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        return worker(args.worker[0], json.loads(args.worker[1]))

    sys.path.insert(0, str(ROOT))
    from jaxlos._io import atomic_write, prepare_out_dir, write_json

    out = prepare_out_dir(args.out, overwrite=args.overwrite)
    from benchmarks._harness import cpu_info

    results = dict(
        command=" ".join(["python", "benchmarks/run_all.py"] + (argv or sys.argv[1:])),
        machine=dict(cpu=cpu_info(), python=platform.python_version()),
        started=time.strftime("%Y-%m-%d %H:%M:%S"), quick=args.quick, throughput=[],
        gradient=[], memory=[], user_process=[], errors={},
    )  # fmt: skip
    t_start = time.perf_counter()
    for label, name, kwargs, timeout in plan(args.quick, args.full):
        if args.only and args.only not in label:
            continue
        print(f"[{time.perf_counter() - t_start:6.0f} s] {label} ...", flush=True)
        res, seconds = run_task(name, kwargs, timeout)
        if isinstance(res, dict) and "error" in res:
            print(f"    failed: {res['error'][-500:]}", flush=True)
            results["errors"][label] = res["error"]
            if name == "gradient_memory":
                results["memory"].append(dict(label=label, **res))
            continue
        if name in ("jaxlos_throughput", "gain_grid_throughput"):
            results["throughput"] += res
        elif name == "baselines":
            results["baselines"] = dict(records=res[0], check=res[1])
        elif name == "user_process_throughput":
            results["user_process"] += res
        elif name == "gradient_cost":
            results["gradient"].append(res)
        else:
            results["memory"].append(res)
        write_json(out / "results.json", results)
    results["total_s"] = time.perf_counter() - t_start
    text = tables(results)
    write_json(out / "results.json", results)
    atomic_write(
        out / "results.md", f"`{results['command']}` on {results['machine']['cpu']}\n\n{text}\n"
    )
    print()
    print(text)
    print(f"\n(total {results['total_s']:.0f} s; {out / 'results.json'}, {out / 'results.md'})")


if __name__ == "__main__":
    main()
