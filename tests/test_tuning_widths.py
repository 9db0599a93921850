"""Smoothing widths that follow the gains: after each exact-model evaluation that finds a
new best point (the screen's best, an ``eval_every`` scoring, a CMA-ES generation), the
widths are that point's site RMS per scenario under the job's ``[smoothing] follow``
rule; a resumed run smooths with the widths the uninterrupted run had."""

import json

import numpy as np
import pytest
from _tuning_job import Interrupt, stop_after, write_job
from jaxlos.tuning import _checkpoint
from jaxlos.tuning import _tune as tune_module
from jaxlos.tuning._cmaes import run_cmaes
from jaxlos.tuning._train import run_grad

from jaxlos import tuning

# The tiny job with a screen (the widths move at its best) and a longer run.
CHANGES = dict(optimizer={"steps": 6, "checkpoint_every": 2, "eval_every": 2, "screen": 6})


def _job(tmp_path_factory, follow):
    path = write_job(tmp_path_factory.mktemp(f"widths_{follow}") / "tiny.toml",
                     smoothing={"factor": [1.0, 0.3], "follow": follow}, **CHANGES)  # fmt: skip
    return tuning.load_job(path)


def _problem(tmp_path_factory, follow):
    return tuning.prepare(_job(tmp_path_factory, follow))


@pytest.fixture(scope="module")
def point(tmp_path_factory):
    """The gradient run of the screened tiny job, whole, through `tuning.tune` (report)."""
    job = _job(tmp_path_factory, "point")
    out = tmp_path_factory.mktemp("point_run") / "out"
    result, _ = tuning.tune(job, out, method="grad", progress=False)
    return tuning.prepare(job), out, result


def _sites_at(problem, points):
    """``(scenario -> site -> RMS)`` at each of ``points`` (gain dicts), one exact call."""
    tuned = problem.tuned
    ev = problem.evaluator()
    thetas = np.array([tuned.to_theta([p[n] for n in tuned.names]) for p in points])
    _, sites = ev.population(thetas, 0.0)
    out = []
    for i in range(len(points)):
        ev.widths = ev.widths_from([s[i] for s in sites])
        out.append(ev.widths_by_scenario())
    return out


def _points(result):
    """The gains each widths record was taken at: the initial gains, the screen's best,
    then the row of each step that set them (K = 1: the chain is at the new best)."""
    rows = {r["step"]: r for r in result.history}
    points = []
    for i, rec in enumerate(result.widths_history):
        if rec["step"] > 0:
            points.append(rows[rec["step"]])
        elif i == 0:
            points.append("initial")
        else:
            points.append("screen")
    return points


def _gains(problem, result, p):
    t = problem.tuned
    if p == "initial":
        return t.as_dict(t.from_theta(result.initial_theta))
    if p == "screen":
        return result.screen["best_gains"]
    return {n: p[n] for n in t.names}


def _flat(w):
    return np.array([w[n][k] for n in sorted(w) for k in sorted(w[n])])


def test_the_widths_move_to_each_new_best_point(point):
    problem, out, result = point
    history = result.widths_history
    steps = [r["step"] for r in history]
    assert steps[0] == 0 and len(history) >= 3, steps  # the start, the screen, an eval
    assert any(s > 0 for s in steps), steps
    gains = [_gains(problem, result, p) for p in _points(result)]
    expected = _sites_at(problem, gains)
    for rec, want in zip(history, expected):
        np.testing.assert_allclose(_flat(rec["widths"]), _flat(want), rtol=1e-5)
    assert not np.allclose(_flat(history[0]["widths"]), _flat(history[-1]["widths"]))
    assert result.widths == history[-1]["widths"]  # what the result check smoothed with
    # the widths at the result are its own point's: the best exact point is the result
    np.testing.assert_allclose(_flat(result.widths), _flat(_sites_at(
        problem, [problem.tuned.as_dict(problem.tuned.from_theta(result.theta))])[0]),
        rtol=1e-5)  # fmt: skip


def test_the_report_shows_the_widths_moving(point):
    problem, out, result = point
    sm = json.loads((out / "report.json").read_text())["cost"]["smoothing"]
    assert sm["follow"] == "point" and sm["history"] == result.widths_history
    md = (out / "report.md").read_text()
    last = result.widths_history[-1]["step"]
    assert f"step {last}" in md and "best point so far" in md
    assert (out / "widths.png").read_bytes()[:4] == b"\x89PNG"
    header = (out / "history.csv").read_text().splitlines()[0].split(",")
    assert "w.case2.ftdo_0" in header
    assert [c["where"] for c in result.checks] == ["screened", "mid", "result"]


def test_mean_widths_are_the_geometric_mean_with_the_widths_before(tmp_path_factory):
    problem = _problem(tmp_path_factory, "mean")
    result = run_grad(problem, tmp_path_factory.mktemp("mean_run"), progress=False)
    history = result.widths_history
    assert len(history) >= 3
    rms = _sites_at(problem, [_gains(problem, result, p) for p in _points(result)])
    np.testing.assert_allclose(_flat(history[0]["widths"]), _flat(rms[0]), rtol=1e-5)
    for before, rec, new in zip(history, history[1:], rms[1:]):
        want = np.sqrt(_flat(before["widths"]) * _flat(new))
        np.testing.assert_allclose(_flat(rec["widths"]), want, rtol=1e-5)


def test_initial_widths_stay(tmp_path_factory):
    problem = _problem(tmp_path_factory, "initial")
    result = run_grad(problem, tmp_path_factory.mktemp("initial_run"), progress=False)
    first = result.widths_history[0]["widths"]
    assert all(r["widths"] == first for r in result.widths_history)


@pytest.mark.parametrize("method", ["grad", "cmaes"])
def test_a_resumed_run_smooths_with_the_moved_widths(point, tmp_path, method):
    """Killed after step 3 (checkpoint at step 2, after the widths moved), resumed: the
    uninterrupted run's steps, widths and result."""
    problem, _, whole = point
    run = {"grad": run_grad, "cmaes": run_cmaes}[method]
    if method == "cmaes":
        whole = run(problem, tmp_path / "whole", progress=False)
    part = tmp_path / "part"
    with pytest.raises(Interrupt):
        run(problem, part, progress=False, on_step=stop_after(3))
    meta, _ = _checkpoint.load(part, problem.job, method, tune_module.SHAPES[method](problem))
    assert meta["step"] == 2
    moved = [r for r in meta["widths"] if r["widths"] != meta["widths"][0]["widths"]]
    assert moved, "the widths had moved by the checkpoint"
    resumed = run(problem, part, resume=True, progress=False)
    np.testing.assert_array_equal(resumed.theta, whole.theta)
    assert resumed.widths_history == whole.widths_history
    strip = [{k: v for k, v in r.items() if k != "elapsed_s"} for r in whole.history]
    assert [{k: v for k, v in r.items() if k != "elapsed_s"} for r in resumed.history] == strip


def test_each_sites_width_is_its_rms_times_its_scale(tmp_path):
    """``[smoothing] scale`` multiplies a site's RMS width (FTDO level 0's is a tenth by
    default), per site, and the report says so."""
    from jaxlos.tuning._report import _widths_md

    from jaxlos import SITES

    path = write_job(tmp_path / "scaled.toml", smoothing={"scale": {"stw_q": 2.0}})
    problem = tuning.prepare(tuning.load_job(path))
    ev = problem.evaluator("train")
    rms = np.arange(1.0, len(SITES) + 1)  # site j's RMS over the variants: j + 1
    sites = [np.broadcast_to(rms, (g.size, 1, len(SITES))) for g in problem.train.groups]
    ev.widths = ev.widths_from(sites)
    widths = ev.widths[0]
    want = dict(zip(SITES, rms), ftdo_0=0.1 * 2.0, stw_q=2.0 * rms[SITES.index("stw_q")])
    assert {k: float(widths[k][0]) for k in SITES} == pytest.approx(want)
    sm = dict(source="rms", follow="point", factors=[1.0], scale=problem.job.smoothing.scale,
              widths=ev.widths_by_scenario())  # fmt: skip
    assert "ftdo_0 x 0.1, stw_q x 2" in "\n".join(_widths_md(sm))
