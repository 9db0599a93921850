"""One tuning job end to end: validate, optimise, evaluate on the held-out set, write."""

import time
from pathlib import Path

from jaxlos import read_toml
from jaxlos.internal import MAX_VARIANT_STEPS, MAX_VARIANTS, check_size, claim_out_dir

from . import _checkpoint, _cmaes, _report, _train
from ._problem import prepare

METHODS = {"grad": _train.run_grad, "cmaes": _cmaes.run_cmaes}
SHAPES = {"grad": _train.checkpoint_shapes, "cmaes": _cmaes.checkpoint_shapes}


def default_out(job, method: str) -> Path:
    """``runs/<job>`` for the job's own method, ``runs/<job>_<method>`` for another."""
    return Path("runs") / (job.name if method == job.method else f"{job.name}_{method}")


def tune(job, out=None, method=None, resume=False, overwrite=False, progress=True,
         on_step=None, report=True, allow_large=False, check_gradient=False):  # fmt: skip
    """Run ``job`` (a `tuning.Job`) into ``out``; returns ``(result, report_dict)``.

    Every input problem (job keys, scenario files, held-out set, a checkpoint of another
    job with ``resume``, a job past the size limits without ``allow_large``) raises before
    anything compiles; ``out`` is locked for one writer while the job runs.
    """
    method = method or job.method
    if method not in METHODS:
        raise ValueError(f"--method: expected one of {', '.join(METHODS)}, got {method!r}")
    if resume and overwrite:
        raise ValueError("--resume and --overwrite exclude each other")
    out = Path(out) if out is not None else default_out(job, method)
    t0 = time.perf_counter()
    check_tune(job, allow_large)  # before any variant is drawn
    problem = prepare(job)
    if resume:
        # refuse a foreign or damaged checkpoint before compiling
        _checkpoint.load(out, job, method, SHAPES[method](problem))
    with claim_out_dir(out, overwrite=overwrite, resume=resume) as (out, _):
        extra = {"check_chaos": True} if check_gradient and method == "grad" else {}
        return _run(problem, method, out, resume, progress, on_step, report, t0, extra)


def _run(problem, method, out, resume, progress, on_step, report, t0, extra=None):
    """problem (the job, prepared) -> method -> result -> report; each file written once."""
    if not resume:
        (out / _checkpoint.NAME).unlink(missing_ok=True)
    ahead = _report.Ahead(problem) if report else None
    result = METHODS[method](problem, out, resume=resume, progress=progress,
                             on_step=on_step, **(extra or {}))  # fmt: skip
    _report.write_history(out, result.history, result.widths_history)
    _report.tuned_configs(problem, result.theta, out)
    summary = None
    if report:
        t1 = time.perf_counter()
        runs = _report.evaluate(problem, result.theta, ahead)
        t2 = time.perf_counter()  # the report's files are written after: not timed
        timing = {"tuning_s": t1 - t0, "report_s": t2 - t1, "total_s": t2 - t0}
        summary = _report.write_report(problem, result, runs, out,
                                       extra={"timing": timing, "out": str(out)})  # fmt: skip
    return result, summary


def check_tune(job, allow_large=False):
    """A tuning job, from its keys alone (before any variant is drawn): the variants of
    each set and the variant-steps of the optimisation."""
    n_scn = len(job.scenarios)
    n_ctrl = 1 + len(job.compare)
    for name, spec, factor in (("train", job.train, 1), ("heldout", job.heldout, n_ctrl)):
        check_size(job.source, f"{name}.variants", "variants per set",
              spec.variants * n_scn * factor, MAX_VARIANTS, allow_large)  # fmt: skip
    steps = 0.0
    for scn in job.scenarios:
        sim = read_toml(scn.config).get("sim", {})
        sim = {**sim, **{k[4:]: v for k, v in scn.overrides.items() if k.startswith("sim.")}}
        hz, sub = sim.get("current_loop_hz", 20000.0), sim.get("substeps", 1)
        if not all(isinstance(x, (int, float)) and x > 0 for x in (hz, sub)):
            continue  # the loader reports it
        steps += job.train.variants * job.train.horizon * hz * sub
    for fr in job.frequency:  # each term its own horizon (freqresp's window) and variants
        sim = fr.plan.table.get("sim", {})
        hz, sub = sim.get("current_loop_hz", 20000.0), sim.get("substeps", 1)
        steps += fr.variants * fr.plan.horizon * hz * sub
    steps *= max(job.optimizer.steps, 1)
    check_size(job.source, "train.variants", "variant-steps of training", steps, MAX_VARIANT_STEPS,
          allow_large)  # fmt: skip
