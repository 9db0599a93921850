"""Held-out evaluation on the exact model, and the run's files.

The held-out numbers come from `jaxlos.simulate_batch` itself (not the tuner's rollout),
with every smoothing width set to 0: the exact, discontinuous model a user simulates.
Initial and tuned gains, and the other controllers at their default gains, run on the
same held-out variants; the objective is normalised by the initial gains' held-out means.
"""

import copy
import csv
import io
import math
import os
import threading
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import tomli_w

from jaxlos import METRICS, SITE_METRICS, SITES, read_toml, simulate_batch
from jaxlos.controllers import CONTROLLERS
from jaxlos.freqresp import AMP_UNIT
from jaxlos.internal import atomic_write, write_json

from . import _frequency, _scenarios
from ._aggregate import aggregate, cvar
from ._grad import exact

INITIAL, TUNED = "initial", "tuned"
STRESS = "stress"  # key of the stress scenarios' runs beside the held-out labels
HELDOUT = "heldout"


def exact_params(params, tuned=None, theta=None):
    """A batch with the exact model (every width 0) and, if given, the tuned gains."""

    def one(p):
        if tuned is not None:
            p = tuned.apply(p, jnp.asarray(theta, jnp.result_type(p.sim.dt)))
        return exact(p)

    return jax.vmap(one)(params)


def simulate_set(vset, tuned=None, theta=None, traces=False):
    """``(metrics, traces)`` per group of a held-out set on the exact model (traces of
    about 2000 samples per variant when asked for, else None)."""
    return run_planned([_plan_set(vset, tuned, theta, traces)])[0]


def _plan_set(vset, tuned, theta, traces) -> list:
    """Per group of ``vset``: what `run_planned` runs, ``(params, trace_every)`` or, for a
    frequency term, ``(params, (probe, axis))``, the gains applied and every width 0."""
    plan = []
    for group in vset.groups:
        gains = tuned.mirrored(group.gains_on) if tuned is not None and group.gains_on else tuned
        params = exact_params(group.params, gains, theta)
        if group.probe is not None:  # a frequency term: its gain, from freqresp's scan
            plan.append((params, (group.probe, group.params.axes[group.probe.k])))
            continue
        every = _trace_every(group.params.sim.n_rate) if traces else None
        plan.append((params, every))
    return plan


def run_planned(plans: list, beside=None) -> list:
    """Run plans of `_plan_set` through `jaxlos.simulate_batch`; ``[(metrics, traces) per
    group] per plan``. Each distinct structure compiles once (gains and every other
    value are arguments, so initial, tuned and re-scored gains share a kernel), and the
    distinct ones compile side by side: XLA compiles on one core, lowering holds
    Python, so while one is lowered the others compile. ``beside``: a
    ``threading.Event`` set while a tuner runs beside this call (one compile at a time)."""
    runs = [run for plan in plans for run in plan if not _is_probe(run)]
    compiled = _compile_all(runs, beside)
    out = []
    for plan in plans:
        per_group = []
        for params, how in plan:
            if _is_probe((params, how)):
                probe, axis = how
                per_group.append((_frequency.heldout_metrics(params, probe, axis), None))
                continue
            res = compiled[_signature(params, how)](params)
            metrics = jax.tree_util.tree_map(np.asarray, res.metrics)
            traces = None if how is None else jax.tree_util.tree_map(np.asarray, res.traces)
            per_group.append((metrics, traces))
        out.append(per_group)
    return out


def _is_probe(run) -> bool:
    return isinstance(run[1], tuple)


_EXECUTABLES = {}  # (argument structure, trace_every) -> simulate_batch compiled for it


def _signature(params, every):
    leaves, treedef = jax.tree_util.tree_flatten(params)
    return treedef, tuple((jnp.shape(x), jnp.result_type(x)) for x in leaves), every


def _compile_all(runs, beside=None) -> dict:
    """`_signature` -> executable for every run, each distinct one lowered in turn while
    earlier ones compile, one per core this process may use (one while ``beside`` is
    set)."""
    todo = {}
    for params, every in runs:
        key = _signature(params, every)
        if key not in _EXECUTABLES and key not in todo:
            todo[key] = (params, every)
    cores = len(os.sched_getaffinity(0))
    compiling = []  # (key, Background) in flight
    for key, (params, every) in todo.items():
        lowered = simulate_batch.lower(params, trace_every=every)
        while len(compiling) >= (1 if beside is not None and beside.is_set() else cores):
            _finish(*compiling.pop(0))
        compiling.append((key, Background(lowered.compile, _compiler_options(params))))
    for job in compiling:
        _finish(*job)
    return {key: _EXECUTABLES[key] for key in map(lambda r: _signature(*r), runs)}


def _finish(key, compiling):
    _EXECUTABLES[key] = compiling.wait()


class Ahead:
    """The report's runs that do not depend on the tuned gains (the initial gains', the
    compared controllers'), started beside the tuner, which leaves part of the cores
    idle; they compile every kernel the tuned gains' runs need too. `evaluate` waits."""

    def __init__(self, problem):
        plans = {k: p for k, p in _plans(problem, None).items() if k[1] != TUNED}
        self.beside = threading.Event()
        self.beside.set()
        self._runs = Background(
            lambda: dict(zip(plans, run_planned(list(plans.values()), self.beside)))
        )

    def wait(self) -> dict:
        """``(set, label) -> runs``, the compiles left sped up (the tuner is done)."""
        self.beside.clear()
        return self._runs.wait()


class Background:
    """``fn(*args, **kwargs)`` in a daemon thread (an interrupted job does not wait for
    it); `wait` returns its value or raises what it raised."""

    def __init__(self, fn, *args, **kwargs):
        self._value, self._error = None, None

        def run():
            try:
                self._value = fn(*args, **kwargs)
            except BaseException as e:  # handed to wait()
                self._error = e

        self._thread = threading.Thread(target=run, daemon=True)
        self._thread.start()

    def wait(self):
        self._thread.join()
        if self._error is not None:
            raise self._error
        return self._value


# A report kernel runs once, and the held-out and stress sets are small: below this many
# variant-steps (current-loop periods) XLA's backend optimisations cost more compile time
# than they save run time (benchmarks/README.md, Tuning), so such kernels skip them.
UNOPTIMIZED_BELOW = 1e7


def _compiler_options(params) -> dict | None:
    sim = params.sim
    steps = sim.dt.shape[0] * sim.n_rate * sim.n_current * sim.substeps
    return {"xla_backend_optimization_level": 0} if steps < UNOPTIMIZED_BELOW else None


def _trace_every(n_rate: int, points: int = 2000) -> int:
    every = max(1, n_rate // points)
    while n_rate % every:
        every -= 1
    return every


def evaluate(problem, theta, ahead: Ahead | None = None) -> dict:
    """Every run of the report on the exact model: ``label -> [(metrics, traces) per
    group]`` on the held-out set, and under `STRESS` the same (no traces) on the stress
    scenarios (empty when the job has none). All of them are planned first, so that
    every distinct structure compiles once (`run_planned`); those ``ahead`` ran
    (`Ahead`) are taken from it."""
    labels = [INITIAL, TUNED, *problem.job.compare]
    plans = _plans(problem, theta)
    done = dict(ahead.wait()) if ahead is not None else {}
    rest = {k: p for k, p in plans.items() if k not in done}
    done.update(zip(rest, run_planned(list(rest.values()))))
    runs = {label: done[(HELDOUT, label)] for label in labels}
    runs[STRESS] = {label: done[(STRESS, label)] for label in labels if (STRESS, label) in done}
    return runs


def _plans(problem, theta) -> dict:
    """``(set, label) -> plan`` for the held-out set (with traces), then the stress set:
    the initial gains, the tuned gains ``theta`` (none for None), each compared
    controller."""
    job, tuned = problem.job, problem.tuned
    plans = {}
    for name, sets, traces in ((HELDOUT, problem.heldout, True), (STRESS, problem.stress, False)):
        if not sets:
            continue
        plans[name, INITIAL] = _plan_set(sets[job.controller], tuned, tuned.init_theta(), traces)
        if theta is not None:
            plans[name, TUNED] = _plan_set(sets[job.controller], tuned, theta, traces)
        for c in job.compare:
            plans[name, c] = _plan_set(sets[c], None, None, False)
    return plans


def summarize(problem, runs) -> dict:
    """Per held-out scenario and label: each metric's mean, CVaR and worst; the objective."""
    job = problem.job
    vset = problem.heldout[job.controller]
    held = {k: v for k, v in runs.items() if k != STRESS}
    return summarize_set(job, vset, [problem.axes] * len(vset.groups), held)


def summarize_stress(problem, runs) -> dict | None:
    """`summarize` of the stress scenarios (``None`` without any)."""
    job = problem.job
    if not problem.stress or not runs.get(STRESS):
        return None
    vset = problem.stress[job.controller]
    return summarize_set(job, vset, problem.stress_axes, runs[STRESS])


def summarize_set(job, vset, axes_of, runs) -> dict:
    """Per scenario and label of one set: each metric's mean, CVaR and worst; the
    objective over the axes ``axes_of[group]``, each term scaled by the initial gains'
    mean on the scenario (as in training)."""
    terms = job.objective.terms
    level = job.objective.cvar_level
    scales = {}
    for gi, group in enumerate(vset.groups):
        m = runs[INITIAL][gi][0]
        axes = axes_of[gi]
        if group.probe is not None:
            fr = _term(job, group)
            v = fr.scale or float(np.mean(_gain(m)))
            scales[fr.name] = v if np.isfinite(v) and v > 0 else 1.0
            continue
        for name, (a, b) in zip(group.scenarios, group.slices):
            s = np.ones((len(axes), len(terms)))
            for i, axis in enumerate(axes):
                for t, term in enumerate(terms):
                    v = term.scale or float(np.mean(m[axis][term.metric][a:b]))
                    s[i, t] = v if np.isfinite(v) and v > 0 else 1.0
            scales[name] = s
    scenarios, objective, frequency = {}, {}, {}
    for label, per_group in runs.items():
        total = 0.0
        for group, axes, (metrics, _) in zip(vset.groups, axes_of, per_group):
            if group.probe is not None:  # one term, weighted like a scenario
                name, w = group.scenarios[0], group.weights[0]
                stats = {k: _stats(np.asarray(v, float), level)
                         for k, v in next(iter(metrics.values())).items()}  # fmt: skip
                costs = _gain(metrics) / scales[name]
                agg = float(aggregate(jnp.asarray(costs), job.objective))
                stats["objective"] = {"aggregate": agg, **_stats(costs, level)}
                frequency.setdefault(name, {})[label] = stats
                total += w * agg
                continue
            for name, (a, b), w in zip(group.scenarios, group.slices, group.weights):
                stats = {}
                for axis in metrics:
                    for metric, values in metrics[axis].items():
                        if metric in SITE_METRICS:
                            continue
                        v = np.asarray(values[a:b], dtype=float)
                        key = metric if len(metrics) == 1 else f"{axis}.{metric}"
                        stats[key] = _stats(v, level)
                costs = sum(
                    term.weight * np.asarray(metrics[axis][term.metric][a:b], float)
                    / scales[name][i, t]
                    for i, axis in enumerate(axes)
                    for t, term in enumerate(terms)
                )  # fmt: skip
                agg = float(aggregate(jnp.asarray(costs), job.objective))
                stats["objective"] = {"aggregate": agg, **_stats(costs, level)}
                scenarios.setdefault(name, {})[label] = stats
                total += w * agg
        objective[label] = total
    out = {"scenarios": scenarios, "objective": objective}
    if frequency:
        out["frequency"] = frequency
    return out


def _term(job, group):
    """The `Frequency` of a frequency term's group."""
    return next(f for f in job.frequency if f.name == group.scenarios[0])


def _gain(metrics) -> np.ndarray:
    """A frequency term's per-variant gain from its metrics (`_frequency.heldout_metrics`)."""
    return np.asarray(next(iter(metrics.values()))["gain"], float)


def _stats(v, level) -> dict:
    finite = np.isfinite(v)
    if not finite.all():
        return {"mean": float("nan"), "cvar": float("nan"), "worst": float("nan"),
                "non_finite": int((~finite).sum())}  # fmt: skip
    return {"mean": float(v.mean()), "cvar": float(cvar(jnp.asarray(v), level)),
            "worst": float(v.max())}  # fmt: skip


def verdicts(job, summary) -> dict:
    obj = summary["objective"]
    reduction = 1.0 - obj[TUNED] / obj[INITIAL] if obj[INITIAL] > 0 else float("nan")
    lead = {c: bool(obj[TUNED] < obj[c]) for c in job.compare}
    per_scn = {
        name: {c: bool(s[TUNED]["objective"]["aggregate"] < s[c]["objective"]["aggregate"])
               for c in job.compare}
        for name, s in summary["scenarios"].items()
    }  # fmt: skip
    return {
        "reduction": reduction,
        "halved": bool(reduction >= 0.5),
        "keeps_lead": bool(all(lead.values())),
        "lead": lead,
        "lead_per_scenario": per_scn,
    }


# -- files ------------------------------------------------------------------------------


def write_history(out: Path, history: list, widths: list = ()):
    """history.csv: one row per step; ``widths`` (`Result.widths_history`) adds a column
    per scenario and site, ``w.<scenario>.<site>``, on the rows of steps that set them."""
    if not history:
        return
    at = {r["step"]: r["widths"] for r in widths if r["step"] > 0}
    history = [dict(row, **{f"w.{n}.{k}": v for n, w in at.get(row["step"], {}).items()
                            for k, v in w.items()}) for row in history]  # fmt: skip
    keys = list(dict.fromkeys(k for row in history for k in row))
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=keys)
    w.writeheader()
    for row in history:
        w.writerow({k: _cell(row.get(k, "")) for k in keys})
    atomic_write(out / "history.csv", buf.getvalue())


def _cell(v):
    if isinstance(v, float):
        return "" if math.isnan(v) else repr(v)
    return v


def tuned_configs(problem, theta, out: Path) -> list:
    """One scenario config per scenario with the tuned gains: ``jaxlos simulate`` runs it."""
    job = problem.job
    values = problem.tuned.as_dict(problem.tuned.from_theta(np.asarray(theta)))
    paths = []
    for scn in job.scenarios:
        table = copy.deepcopy(read_toml(scn.config))
        for key, value in scn.overrides.items():
            _scenarios.set_path(table, key, copy.deepcopy(value), str(job.source))
        for axis_name in job.tuned_axes:
            axis = table.setdefault(axis_name, {})
            if axis.get("controller", job.controller) != job.controller:
                axis.pop("gains", None)
            axis["controller"] = job.controller
            gains = dict(CONTROLLERS[job.controller].defaults, **axis.get("gains", {}))
            current = dict(axis.get("current_gains", {}))
            for spec in problem.tuned.specs:
                if problem.tuned.axis_of(spec) == axis_name:
                    target = gains if spec.group == "gains" else current
                    target[spec.name] = values[spec.key]
            axis["gains"] = gains
            if current:
                axis["current_gains"] = current
        table["name"] = f"{table.get('name', scn.name)}_tuned"
        note = f"Gains tuned by `jaxlos tune` (job '{job.name}', {job.source.name})."
        table["description"] = (str(table.get("description", "")).rstrip() + "\n" + note).strip()
        path = out / f"tuned_{scn.name}.toml"
        atomic_write(path, tomli_w.dumps(table))
        paths.append(path)
    return paths


def write_report(problem, result, runs, out: Path, extra: dict | None = None) -> dict:
    """The report (`build_report`, with ``extra`` keys), its plots (`write_plots`), then
    report.json and report.md, each written once; returns the report."""
    report = {**build_report(problem, result, runs), **(extra or {})}
    write_plots(problem, result, runs, out)
    write_json(out / "report.json", report)
    atomic_write(out / "report.md", _markdown(problem.job, report))
    return report


def build_report(problem, result, runs) -> dict:
    """What report.json holds: the gains, the held-out (and stress) summaries and their
    verdicts, the run's cost. Numbers only: no file is written."""
    job = problem.job
    summary = summarize(problem, runs)
    stress = summarize_stress(problem, runs)
    verdict = verdicts(job, summary)
    tuned = problem.tuned
    gains = {
        "names": list(tuned.names),
        INITIAL: tuned.as_dict(tuned.from_theta(result.initial_theta)),
        TUNED: tuned.as_dict(tuned.from_theta(np.asarray(result.theta))),
        "bounds": {s.key: [s.lower, s.upper] for s in tuned.specs},
    }
    cost = {
        "method": result.method,
        "steps": len(result.history),
        "selected_step": result.selected_step,
        "variant_steps": int(result.variant_steps),
        "wall_clock_s": result.elapsed_s,
        "compile_s": result.compile_s,
        "kernel_memory_bytes": result.memory,
        "skipped_steps": result.skipped,
        "screen": result.screen,
        "smoothing": {
            "factors": list(job.smoothing.factors),
            "source": "rms" if job.smoothing.widths is None else "job",
            "follow": job.smoothing.follow,
            "scale": job.smoothing.scale,
            "widths": result.widths,  # the last (the result check's)
            "history": result.widths_history,  # step, scenario -> site -> width
        },
        "train_objective_exact": {INITIAL: result.exact_initial, TUNED: result.exact_final},
        "gradient": {
            "estimator": getattr(result, "estimator", "first"),
            "checks": list(getattr(result, "checks", [])),
            "alphas": [r["alpha"] for r in result.history if "alpha" in r],
        },
    }
    report = {
        "job": job.name, "job_file": str(job.source), "job_hash": job.hash,
        "controller": job.controller, "axis": job.axis, "gains": gains,
        "heldout": {"model": "exact (eps = 0), jaxlos.simulate_batch", "dtype": job.heldout_dtype,
                    "variants_per_scenario": job.heldout.variants,
                    "horizon_s": job.heldout.horizon, **summary},
        "verdicts": verdict, "cost": cost, "config_decisions": config_decisions(job),
    }  # fmt: skip
    if stress is not None:
        report["stress"] = {
            "model": "exact (eps = 0), jaxlos.simulate_batch; never trained on",
            "dtype": job.heldout_dtype,
            "settings": {st.name: {"config": st.config.name, "variants": st.set.variants,
                                   "horizon_s": st.set.horizon, "seed": st.set.seed,
                                   "gains_on": list(st.gains_on)} for st in job.stress},
            **stress,
        }  # fmt: skip
    return report


def config_decisions(job) -> list:
    """The documented decisions the scenarios' configs take (docs/model.md), said once
    in the report rather than warned of on every load: a plant whose inertia no real
    rigid body has, accepted as given (``plant.accept_non_rigid_inertia``)."""
    out = []
    for which in ("heldout", "stress"):
        for scn in _scenarios.members(job, which):
            table = _scenarios.scenario_table(job, scn, which, job.controller)
            if table.get("plant", {}).get("accept_non_rigid_inertia") is True:
                out.append(
                    f"{scn.name} ({scn.config.name}): its inertia breaks the triangle "
                    "inequality (no real rigid body has it); accepted as given, as the "
                    "paper states it (plant.accept_non_rigid_inertia; docs/model.md)"
                )  # fmt: skip
    return out


def write_plots(problem, result, runs, out: Path):
    """The convergence plot and one rate-response plot per held-out scenario (variant 0,
    initial and tuned gains, exact model)."""
    from . import _plots  # here: matplotlib is slow to load, and each start imports this module

    job = problem.job
    _plots.convergence(result, out / "convergence.png")
    if result.widths_history and job.smoothing.widths is None:
        _plots.widths(result.widths_history, SITES, out / "widths.png")
    vset = problem.heldout[job.controller]
    for gi, group in enumerate(vset.groups):
        if group.probe is not None:
            continue  # a frequency term keeps no traces
        for name, (a, _) in zip(group.scenarios, group.slices):
            traces = {label: runs[label][gi][1] for label in (INITIAL, TUNED)}
            k = group.params.axes.index(job.axis)
            _plots.rate_response(
                traces, a, k, job.axis, f"{name}: held-out variant 0, exact model",
                out / f"rate_response_{name}.png", job.heldout.steady_start,
            )  # fmt: skip


def _markdown(job, report) -> str:
    g, v, c, h = report["gains"], report["verdicts"], report["cost"], report["heldout"]
    obj = h["objective"]
    lines = [
        f"# Tuning report: {job.name} ({c['method']})", "",
        f"Controller `{job.controller}` on the {job.axis} axis; job `{job.source.name}` "
        f"(hash {job.hash}). Held-out set: {h['variants_per_scenario']} variants per "
        f"scenario, horizon {h['horizon_s']:g} s, evaluated on the **exact model** (eps = 0) "
        f"with `jaxlos.simulate_batch` in {h['dtype']}.", "",
        "## Verdict", "",
        f"- Held-out objective, initial {obj[INITIAL]:.4g} -> tuned {obj[TUNED]:.4g}: "
        f"**{100 * v['reduction']:.1f}% lower** (target >= 50%: "
        f"{'met' if v['halved'] else 'not met'}).",
        f"- Tuned {job.controller} keeps its lead over the others at their default gains: "
        f"**{'yes' if v['keeps_lead'] else 'no'}** ("
        + ", ".join(f"{k} {obj[k]:.4g}" for k in job.compare) + ").",
        "",
        *(["## Decisions in the configs", "",
           *(f"- {d}" for d in report.get("config_decisions", ())), ""]
          if report.get("config_decisions") else []),
        "## Gains", "",
        "| gain | initial | tuned | bounds |", "|---|---|---|---|",
    ]  # fmt: skip
    for n in g["names"]:
        lo, hi = g["bounds"][n]
        lines.append(f"| {n} | {g[INITIAL][n]:.5g} | {g[TUNED][n]:.5g} | [{lo:g}, {hi:g}] |")
    labels = [INITIAL, TUNED, *job.compare]
    lines += ["", "## Held-out objective (exact model; per scenario, aggregate "
              f"`{job.objective.aggregate}`)", "",
              "| scenario | " + " | ".join(labels) + " |",
              "|---|" + "---|" * len(labels)]  # fmt: skip
    for name, s in h["scenarios"].items():
        cells = [f"{s[lb]['objective']['aggregate']:.4g}" for lb in labels]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    for name, s in h.get("frequency", {}).items():
        cells = [f"{s[lb]['objective']['aggregate']:.4g}" for lb in labels]
        lines.append(f"| {name} (frequency term) | " + " | ".join(cells) + " |")
    lines.append("| **total** | " + " | ".join(f"**{obj[lb]:.4g}**" for lb in labels) + " |")
    level = job.objective.cvar_level
    lines += ["", f"## Held-out metrics (mean / CVaR at {level:g} / worst)", ""]
    for name, s in h["scenarios"].items():
        lines += [f"### {name}", "", "| metric | unit | " + " | ".join(labels) + " |",
                  "|---|---|" + "---|" * len(labels)]  # fmt: skip
        for metric in s[INITIAL]:
            base = metric.split(".")[-1]
            unit = METRICS.get(base, ("",))[0] if base != "objective" else ""
            cells = [_triple(s[lb].get(metric)) for lb in labels]
            lines.append(f"| {metric} | {unit} | " + " | ".join(cells) + " |")
        lines.append("")
    lines += _frequency_md(job, h)
    lines += _stress_md(job, report.get("stress"))
    tr = c["train_objective_exact"]
    sc = c.get("screen")
    lines += [
        "## Cost", "",
        f"- method `{c['method']}`: {c['steps']} steps, result from step {c['selected_step']} "
        f"(training objective on the exact model {tr[INITIAL]:.4g} -> {tr[TUNED]:.4g})",
        *([f"- start: the best of {sc['candidates']} screened gain vectors (exact model, "
           f"training objective {sc['initial']:.4g} at the initial gains -> {sc['best']:.4g}); "
           "the gradient steps went on from there"] if sc else []),
        f"- variant-steps simulated (current-loop periods x variants): {c['variant_steps']:.3e}",
        f"- wall-clock {c['wall_clock_s']:.1f} s, compile {c['compile_s']:.1f} s apart",
        f"- skipped steps (non-finite loss or gradient): {c['skipped_steps'] or 'none'}",
        "", *_widths_md(c.get("smoothing")), *_checks_md(c.get("gradient")),
        "Plots: `convergence.png`, `rate_response_<scenario>.png`. Tuned configs for "
        "`jaxlos simulate`: `tuned_<scenario>.toml`.", "",
    ]  # fmt: skip
    return "\n".join(lines)


def _frequency_md(job, h) -> list:
    """Frequency terms: the response magnitude in dB per label (mean / CVaR / worst over
    the held-out variants; one number for one variant)."""
    if not h.get("frequency"):
        return []
    labels = [INITIAL, TUNED, *job.compare]
    lines = [
        "## Frequency terms (held-out, exact model)", "",
        "The response magnitude at the probe's frequency, in dB (first harmonic of the "
        "rate error over whole cycles after settling, as `jaxlos freqresp`); smaller is "
        "better. Each term weighs into the objective above, scaled by its initial mean.", "",
        "| term | quantity | probe | config | variants | " + " | ".join(labels) + " |",
        "|---|---|---|---|---|" + "---|" * len(labels),
    ]  # fmt: skip
    for fr in job.frequency:
        s = h["frequency"][fr.name]
        quantity, unit = _frequency.QUANTITY[fr.input]
        quantity = quantity.replace("|", "\\|")  # |w / base rate| inside a table's cell
        probe = f"{fr.freq_hz:g} Hz, {fr.amp:g} {AMP_UNIT[fr.input]} on {fr.plan.signal_key}"
        cells = [_db(s[lb]["gain_db"], fr.variants) for lb in labels]
        lines.append(f"| {fr.name} | {quantity}{f' ({unit})' if unit else ''} | {probe} | "
                     f"{fr.config.name} | {fr.variants} | " + " | ".join(cells) + " |")  # fmt: skip
    return lines + [""]


def _db(s, n) -> str:
    if n == 1:
        return "nan" if not np.isfinite(s["mean"]) else f"{s['mean']:.2f}"
    return _triple(s)


def _stress_md(job, st) -> list:
    """Stress scenarios: the objective (scaled by the initial gains' means there) and the
    steady rate error of each label; a diverged variant is counted."""
    if not st:
        return []
    labels = [INITIAL, TUNED, *job.compare]
    lines = [
        "## Stress scenarios (never trained on; exact model)", "",
        f"Each stress scenario's objective, aggregate `{job.objective.aggregate}`, its terms "
        "scaled by the initial gains' means there (initial = 1 per term weight).", "",
        "| stress scenario | config | variants | horizon | gains on | " + " | ".join(labels)
        + " |", "|---|---|---|---|---|" + "---|" * len(labels),
    ]  # fmt: skip
    for name, s in st["scenarios"].items():
        cfg = st["settings"][name]
        cells = [f"{s[lb]['objective']['aggregate']:.4g}" for lb in labels]
        lines.append(f"| {name} | {cfg['config']} | {cfg['variants']} | {cfg['horizon_s']:g} s "
                     f"| {', '.join(cfg['gains_on'])} | " + " | ".join(cells) + " |")  # fmt: skip
    lines += ["", "Steady RMS rate error, deg/s (mean / CVaR / worst), and diverged variants:",
              "", "| stress scenario | metric | " + " | ".join(labels) + " |",
              "|---|---|" + "---|" * len(labels)]  # fmt: skip
    for name, s in st["scenarios"].items():
        for metric in s[INITIAL]:
            base = metric.split(".")[-1]
            if base not in ("rms_error_deg_s", "diverged"):
                continue
            if base == "diverged":
                n = st["settings"][name]["variants"]
                cells = [_diverged(s[lb].get(metric), n) for lb in labels]
            else:
                cells = [_triple(s[lb].get(metric)) for lb in labels]
            lines.append(f"| {name} | {metric} | " + " | ".join(cells) + " |")
    return lines + [""]


def _diverged(s, n) -> str:
    if s is None or not np.isfinite(s["mean"]):
        return "-"
    return f"{round(s['mean'] * n)} / {n}"


def _checks_md(g) -> list:
    """Does the gradient point where the exact model improves? (`tuning._check`)"""
    if not g or not g.get("checks"):
        return []
    from ._check import MIN_COSINE

    steps = list(g["checks"][0]["cosine"])
    lines = ["## Gradient check", "",
             "The tuner's gradient against a central finite difference of the exact "
             "model's training objective (cosine at each step size h, in log-gain units); "
             "whether a 1e-12 step moves the smoothed loss linearly (slope over 1e-12 / "
             "over 1e-9, float64; `jaxlos tune --check-gradient` runs it); the smoothing "
             f"bias. Informative: every cosine >= {MIN_COSINE:g} and not chaotic.", "",
             "| point | " + " | ".join(f"cosine h={h}" for h in steps)
             + " | 1e-12 step | bias | informative |",
             "|---|" + "---|" * (len(steps) + 3)]  # fmt: skip
    for c in g["checks"]:
        chaos = "not run" if c["linear"] is None else (
            f"{'linear' if c['linear'] else 'chaotic'} ({c['tiny_slope_ratio']:.3g})")  # fmt: skip
        cos = " | ".join(f"{c['cosine'][h]:+.2f}" for h in steps)
        lines.append(f"| {c['where']} | {cos} | {chaos} | {100 * c['bias']:+.1f}% | "
                     f"{'yes' if c['informative'] else 'no'} |")  # fmt: skip
    if g["estimator"] == "zeroth":
        lines += ["", "The gradient was uninformative at the start: the run stepped "
                  "along zeroth-order (Gaussian-smoothing) estimates of the exact "
                  "objective."]  # fmt: skip
    if g.get("alphas"):
        a = np.asarray(g["alphas"])
        lines += ["", f"The run stepped along the alpha-order mix of this gradient and "
                  f"zeroth-order estimates of the exact objective: alpha (the first-order "
                  f"share) {a.mean():.2f} on average, {a.min():.2f}-{a.max():.2f} over "
                  f"{len(a)} steps."]  # fmt: skip
    return lines + [""]


def _widths_md(sm) -> list:
    """The smoothing widths the gradient's model used, per scenario (at factor 1), and how
    they moved over the run (at most 6 of their settings, the first and the last kept)."""
    if not sm or not sm.get("widths"):
        return []
    factors = ", ".join(f"{f:g}" for f in sm["factors"])
    history = sm.get("history") or [dict(step=0, widths=sm["widths"])]
    if sm["source"] != "rms":
        how = "the job's [smoothing] widths"
        history = history[-1:]
    elif sm.get("follow", "point") == "initial":
        how = "each site's steady RMS on the exact model at the initial gains"
        history = history[:1]
    else:
        how = ("each site's steady RMS on the exact model at the run's best point so far, "
               "from the initial gains on" + (" (geometric mean with the widths before)"
                                              if sm.get("follow") == "mean" else ""))
    scaled = {k: v for k, v in sm.get("scale", {}).items() if v != 1}
    if sm["source"] == "rms" and scaled:
        how += " ([smoothing] scale: " + ", ".join(f"{k} x {v:g}" for k, v in scaled.items()) + ")"
    keep = sorted(set(np.linspace(0, len(history) - 1, min(6, len(history))).round().astype(int)))
    shown = [history[i] for i in keep]
    labels = ["initial" if i == 0 else "screen" if history[i]["step"] == 0
              else f"step {history[i]['step']}" for i in keep]  # fmt: skip
    lines = ["## Smoothing widths", "",
             f"Per scenario, {how}; times the homotopy factor ({factors}). Columns: the step "
             "after which each setting held (the initial gains', the screen's best's; "
             f"{len(history)} settings in all, report.json and widths.png have each).", "",
             "| scenario | site | " + " | ".join(labels) + " |",
             "|---|---|" + "---|" * len(shown)]  # fmt: skip
    for name in history[0]["widths"]:
        for k in SITES:
            cells = [f"{r['widths'][name][k]:.3g}" for r in shown]
            lines.append(f"| {name} | {k} | " + " | ".join(cells) + " |")
    return lines + [""]


def _triple(s) -> str:
    if s is None:
        return "-"
    return " / ".join(f"{s[k]:.4g}" for k in ("mean", "cvar", "worst"))
