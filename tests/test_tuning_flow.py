"""The tuning package as one flow, job -> problem -> method -> result -> report: the job
travels inside the problem, each output file is written once, the smoothing widths go one
way (computed from the exact model's site RMS, given to the evaluator, recorded, reported), and the
report compiles one kernel per distinct structure."""

import ast
import copy
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _tuning_job import JOB, write_job
from jaxlos.tuning import _report, _runner

from jaxlos import _io, tuning

TUNING = Path(tuning.__file__).resolve().parent


def test_no_function_takes_the_job_beside_the_problem_that_holds_it():
    both = []
    for path in sorted(TUNING.glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                args = {a.arg for a in node.args.args + node.args.kwonlyargs}
                if {"job", "problem"} <= args:
                    both.append(f"{path.name}:{node.lineno} {node.name}")
    assert not both, both


def test_the_evaluator_returns_what_it_computes():
    """No result is left on the evaluator for another file to read later."""
    ev = tuning.Evaluator
    for name in ("last_sites", "set_widths_from", "set_scales_from"):
        assert not hasattr(ev, name), name


@pytest.fixture(scope="module")
def tuned_out(tmp_path_factory):
    """The tiny job by CMA-ES (two generations), whole: every file it writes, counted."""
    tmp = tmp_path_factory.mktemp("flow")
    path = write_job(tmp / "flow.toml", tune={"method": "cmaes", "compare": ["pid"]},
                     cmaes={"population": 4, "generations": 2, "checkpoint_every": 1})  # fmt: skip
    job = tuning.load_job(path)
    writes = []
    original = _io.atomic_file
    mp = pytest.MonkeyPatch()

    def counted(p, mode="w"):
        writes.append(Path(p).name)
        return original(p, mode)

    mp.setattr(_io, "atomic_file", counted)
    try:
        result, report = tuning.tune(job, tmp / "out", progress=False)
    finally:
        mp.undo()
    return job, tmp / "out", result, report, writes


def test_each_output_is_written_once(tuned_out):
    job, out, result, report, writes = tuned_out
    assert writes.count("report.json") == 1 and writes.count("report.md") == 1
    repeated = sorted({w for w in writes if writes.count(w) > 1})
    assert not repeated, repeated
    on_disk = json.loads((out / "report.json").read_text())
    assert on_disk["timing"]["total_s"] >= on_disk["timing"]["report_s"] > 0
    assert on_disk["out"] == str(out) and on_disk["job_hash"] == job.hash


def test_the_widths_go_one_way(tuned_out):
    """The widths the run starts from are the site RMS of the exact model at the initial
    gains, computed again here from the job alone; each later setting is recorded, the
    result's are the last, and the report gives them all: nothing changed them aside."""
    job, out, result, report, _ = tuned_out
    problem = tuning.prepare(job)
    ev = problem.evaluator()
    assert ev.widths is None  # an evaluator starts without: they are an input
    _, sites = ev.population(problem.tuned.init_theta()[None], 0.0)
    widths = ev.widths_from([s[0] for s in sites])
    expected = {
        name: {k: float(w[k][start]) for k in w}
        for group, w in zip(problem.train.groups, widths)
        for name, (start, _) in zip(group.scenarios, group.slices)
    }  # fmt: skip
    assert ev.widths is None  # computing them set nothing
    first = result.widths_history[0]
    assert first["step"] == 0
    for name, w in expected.items():
        np.testing.assert_allclose([first["widths"][name][k] for k in w], list(w.values()),
                                   rtol=1e-12)  # fmt: skip
    assert result.widths == result.widths_history[-1]["widths"]
    reported = json.loads((out / "report.json").read_text())["cost"]["smoothing"]
    assert reported["history"] == result.widths_history
    assert reported["widths"] == result.widths
    # the runner's start gives the evaluator those same widths
    fresh = problem.evaluator()
    _runner.initial_scores(fresh, problem.tuned.init_theta())
    assert fresh.widths_by_scenario() == first["widths"]


def test_report_compiles_one_kernel_per_structure(tmp_path, compile_log):
    """Two held-out scenarios of one structure share a batch and its kernels; initial and
    tuned gains share one (traced) kernel, a compared controller has its own; scoring other
    gains compiles nothing. (A horizon no other test uses: nothing compiled before.)"""
    second = copy.deepcopy(JOB["scenario"][0])
    second["name"] = "case2_faster"
    second["overrides"]["pitch.reference_deg_s.const"] = 8.0
    path = write_job(tmp_path / "two.toml", scenario=[JOB["scenario"][0], second],
                     heldout={"horizon": 0.027})  # fmt: skip
    job = tuning.load_job(path)
    problem = tuning.prepare(job)
    (group,) = problem.heldout[job.controller].groups
    assert group.scenarios == ("case2", "case2_faster")
    theta0 = problem.tuned.init_theta()
    start = len(compile_log)
    _report.evaluate(problem, theta0 + 0.1)
    loops = [n for n in compile_log.names()[start:] if "simulate_batch" in n]
    assert len(loops) == 1 + len(job.compare), compile_log.names()
    again = len(compile_log)
    runs = _report.evaluate(problem, theta0 - 0.2)
    assert [n for n in compile_log.names()[again:] if "simulate_batch" in n] == []
    assert set(runs) == {"initial", "tuned", *job.compare, "stress"}


def test_the_report_runs_ahead_of_the_tuner_what_the_tuned_gains_do_not_change(
    tmp_path, compile_log
):
    """`_report.Ahead` (started beside the tuner) runs the initial gains and the compared
    controllers and compiles every kernel: after it, the tuned gains' runs compile
    nothing, and the report is the one `evaluate` gives alone. (A horizon no other test
    uses: nothing compiled before.)"""
    path = write_job(tmp_path / "ahead.toml", heldout={"horizon": 0.029})
    problem = tuning.prepare(tuning.load_job(path))
    theta = problem.tuned.init_theta() + 0.1
    ahead = _report.Ahead(problem)
    assert ahead.beside.is_set()  # one compile at a time while the tuner runs
    fixed = ahead.wait()
    assert not ahead.beside.is_set()
    assert {label for _, label in fixed} == {"initial", *problem.job.compare}
    start = len(compile_log)
    runs = _report.evaluate(problem, theta, ahead)
    assert [n for n in compile_log.names()[start:] if "simulate_batch" in n] == []
    alone = _report.evaluate(problem, theta)
    assert set(runs) == set(alone)
    for label in runs:
        a, b = jax.tree_util.tree_leaves(runs[label]), jax.tree_util.tree_leaves(alone[label])
        assert len(a) == len(b) and all(np.array_equal(x, y, equal_nan=True) for x, y in zip(a, b))


def test_the_evaluator_passes_a_whole_batch_as_it_is_and_gathers_rows_in_one_call():
    """A generation's batch is not copied leaf by leaf (about 200 eager gathers cost
    more than its simulation); a chunk's rows are those rows."""
    tree = {"a": jnp.arange(6.0), "b": jnp.arange(12.0).reshape(6, 2)}
    assert tuning.Evaluator._rows(tree, np.arange(6)) is tree
    rows = np.array([5, 0, 5])
    part = tuning.Evaluator._rows(tree, rows)
    np.testing.assert_array_equal(part["b"], np.asarray(tree["b"])[rows])
    np.testing.assert_array_equal(part["a"], [5.0, 0.0, 5.0])
