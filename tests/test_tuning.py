"""Gain tuning: gradients (forward = reverse = finite differences), the tuning loop,
resume, and a report that scores the exact model. Tiny problems (0.03 s of Case 2, three
variants) share their compiled kernels through module fixtures and tuning's own cache."""

import csv
import json
import re
from dataclasses import replace
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _tuning_job import JOB, Interrupt, stop_after, write_job  # noqa: F401 (JOB: the tiny job, shared)
from jaxlos.tuning import _checkpoint, _scenarios
from jaxlos.tuning import _tune as tune_module
from jaxlos.tuning._cmaes import run_cmaes
from jaxlos.tuning._report import exact_params
from jaxlos.tuning._train import run_grad

import jaxlos
from jaxlos import cli, tuning

X64 = jax.config.jax_enable_x64


@pytest.fixture(scope="module")
def job(tmp_path_factory):
    return tuning.load_job(write_job(tmp_path_factory.mktemp("job") / "tiny.toml"))


@pytest.fixture(scope="module")
def problem(job):
    return tuning.prepare(job)


@pytest.fixture(scope="module")
def evaluator(problem):
    ev = problem.evaluator()
    theta0 = problem.tuned.init_theta()
    values, sites = ev.population(theta0[None], 0.0)
    ev.scales = ev.scales_from([v[0] for v in values])
    ev.widths = ev.widths_from([s[0] for s in sites])
    return ev


def _reference_metrics(problem, theta, factor=0.0, evaluator=None):
    """jaxlos.simulate_batch itself on the training batch, gains and widths set."""
    params = problem.train.groups[0].params
    if factor:
        params = tuning.with_widths(params, {k: factor * w for k, w in evaluator.widths[0].items()})

    def one(p):
        return problem.tuned.apply(p, jnp.asarray(theta, p.sim.dt.dtype))

    return jaxlos.simulate_batch(jax.vmap(one)(params), sites=True).metrics["pitch"]


def test_widths_are_each_sites_steady_rms_per_scenario(problem, evaluator):
    """At the starting gains on the exact model: the RMS over the variants of each site's
    steady RMS, times the site's scale (FTDO level 0's a tenth); the sliding one is the
    rate error's (no gyro noise here)."""
    ref = _reference_metrics(problem, problem.tuned.init_theta())
    widths = evaluator.widths_by_scenario()["case2"]
    for site in jaxlos.SITES:
        scale = 0.1 if site == "ftdo_0" else 1.0
        want = scale * float(np.sqrt(np.mean(np.asarray(ref[f"site_rms_{site}"]) ** 2)))
        assert widths[site] == pytest.approx(want, rel=1e-6), site
        # Case 2 has no Coulomb friction: that site's sign multiplies 0, its RMS is 0
        assert widths[site] > 0 or site == "friction", site
    rms = np.asarray(ref["rms_error_deg_s"]) * np.pi / 180
    assert widths["sliding"] == pytest.approx(float(np.sqrt(np.mean(rms**2))), rel=1e-6)


@pytest.mark.parametrize("factor", [0.0, 1.0])
def test_rollout_is_the_simulator(problem, evaluator, factor):
    theta = problem.tuned.init_theta() + 0.3
    values = np.asarray(evaluator.population_values(theta[None], factor)[0][0])  # (B, A, T)
    ref = _reference_metrics(problem, theta, factor, evaluator)
    for t, name in enumerate(("rms_error_deg_s", "chattering")):
        np.testing.assert_allclose(values[:, 0, t], ref[name], rtol=1e-5 if X64 else 1e-4)


def test_rollout_draws_the_simulators_gyro_noise(tmp_path):
    scenario = dict(JOB["scenario"][0], overrides={"pitch.reference_deg_s.const": 5.0})
    job = tuning.load_job(write_job(tmp_path / "noisy.toml", scenario=[scenario]))
    problem = tuning.prepare(job)
    assert problem.train.groups[0].gyro_noise
    theta = problem.tuned.init_theta()
    values = np.asarray(problem.evaluator().population_values(theta[None], 0.0)[0][0])
    ref = _reference_metrics(problem, theta)
    np.testing.assert_allclose(values[:, 0, 0], ref["rms_error_deg_s"], rtol=1e-5 if X64 else 1e-4)


def test_forward_equals_reverse_equals_finite_differences(job, problem, evaluator):
    theta = problem.tuned.init_theta()
    eps = 1.0  # the homotopy factor: each site's RMS width
    loss_f, grad_f = evaluator.value_and_grad(theta, eps)
    rev = tuning.Evaluator(
        replace(job, gradient=replace(job.gradient, mode="reverse")),
        problem.train, problem.tuned, problem.axes, problem.dtype,
    )  # fmt: skip
    rev.scales, rev.widths = evaluator.scales, evaluator.widths
    loss_r, grad_r = rev.value_and_grad(theta, eps)
    h = 1e-5 if X64 else 1e-2
    d = problem.tuned.size
    thetas = np.concatenate([theta + h * np.eye(d), theta - h * np.eye(d)])
    obj = evaluator.objective_of(evaluator.population_values(thetas, eps))
    grad_fd = (obj[:d] - obj[d:]) / (2 * h)
    tol = 1e-6 if X64 else 2e-2
    assert loss_f == pytest.approx(loss_r, rel=tol)
    np.testing.assert_allclose(grad_f, grad_r, rtol=tol, atol=1e-9)
    np.testing.assert_allclose(grad_f, grad_fd, rtol=1e-4 if X64 else 5e-2)
    assert np.all(np.abs(grad_f) > 1e-3)  # every gain matters here: a real comparison


def test_gradient_finite_where_the_sliding_variable_is_zero(tmp_path):
    # Reference 0, no load, no base motion, no noise: s = 0 at every sample.
    path = write_job(
        tmp_path / "still.toml",
        scenario=[{
            "config": "case2.toml",
            "overrides": {"noise.gyro_std_deg_s": 0.0, "pitch.reference_deg_s.const": 0.0,
                          "pitch.load_torque.const": 0.0, "pitch.load_torque.sines.0.amp": 0.0},
            "heldout": {"plant.inertia_scale": [0.9, 1.1]},
        }],
    )  # fmt: skip
    job = tuning.load_job(path)
    problem = tuning.prepare(job)
    ev = problem.evaluator()
    theta = problem.tuned.init_theta()
    values, sites = ev.population(theta[None], 0.0)
    assert np.all(np.asarray(values[0])[..., 0] == 0.0)  # rms error exactly 0: s == 0
    ev.scales = [jnp.ones_like(values[0][0])]
    ev.widths = ev.widths_from([s[0] for s in sites])
    assert ev.widths_by_scenario()["case2"]["sliding"] == 0.0  # so its width is 0 too
    for eps in (0.0, 1e-8, 1.0):
        loss, grad = ev.value_and_grad(theta, eps)
        assert np.isfinite(loss) and np.all(np.isfinite(grad)), eps


def test_short_run_lowers_the_objective_within_bounds(tmp_path):
    # k1 wants to grow here (see the gradient test); its upper bound stops it at 140.
    gains = {"k1": {"lower": 2.0, "upper": 140.0}, "L": {"lower": 0.5, "upper": 2000.0}}
    path = write_job(tmp_path / "bounded.toml", gains=gains)
    job = tuning.load_job(path)
    problem = tuning.prepare(job)
    result = run_grad(problem, tmp_path / "out", progress=False)
    gains = problem.tuned.as_dict(problem.tuned.from_theta(result.theta))
    assert result.exact_final < 0.9 * result.exact_initial
    lower, upper = problem.tuned.bounds()
    assert np.all(result.theta >= lower - 1e-12) and np.all(result.theta <= upper + 1e-12)
    assert gains["k1"] == pytest.approx(140.0, rel=1e-6)  # pushed onto the bound, not past
    for row in result.history:
        assert 2.0 <= row["k1"] <= 140.0 * (1 + 1e-6)


def test_screen_starts_from_the_best_scored_candidate(job, problem, tmp_path):
    screened = replace(job, optimizer=replace(job.optimizer, screen=4, steps=1))
    result = run_grad(replace(problem, job=screened), tmp_path / "out", progress=False)
    s = result.screen
    assert s["candidates"] == 4 and s["best"] <= s["initial"]
    start = problem.tuned.to_theta([s["best_gains"][n] for n in problem.tuned.names])
    first = problem.tuned.to_theta([result.history[0][n] for n in problem.tuned.names])
    assert np.max(np.abs(first - start)) <= job.optimizer.learning_rate * 1.01  # one Adam step
    assert result.exact_final <= s["best"]


def test_worse_exact_point_sends_the_run_back_to_the_best(job, problem, tmp_path):
    """Steps of e^3 in every gain make the exact objective worse: at such an evaluation
    the run returns to the best gains so far (and keeps them as its result)."""
    o = replace(job.optimizer, learning_rate=3.0, clip_norm=1e9, schedule="constant",
                steps=3, eval_every=1, checkpoint_every=3, screen=1)  # fmt: skip
    result = run_grad(replace(problem, job=replace(job, optimizer=o)), tmp_path / "out",
                      progress=False)  # fmt: skip
    assert result.restarts, [row["exact"] for row in result.history]
    names = problem.tuned.names
    best, best_gains = result.exact_initial, problem.tuned.as_dict(problem.tuned.from_theta(
        problem.tuned.init_theta()))  # fmt: skip
    restarted = {step for step, _ in result.restarts}  # (step, the chains sent back)
    for row in result.history:
        gains = {n: row[n] for n in names}
        if row["step"] in restarted:
            assert not row["exact"] < best
            for n in names:
                assert gains[n] == pytest.approx(best_gains[n], rel=1e-6), n
        else:
            assert row["exact"] < best
            best, best_gains = row["exact"], gains
    assert result.exact_final == best


def _comparable(history):
    return [{k: v for k, v in row.items() if k != "elapsed_s"} for row in history]


@pytest.mark.parametrize("method", ["grad", "cmaes"])
def test_resume_gives_the_uninterrupted_result(job, problem, tmp_path, method):
    run = {"grad": run_grad, "cmaes": run_cmaes}[method]
    whole = run(problem, tmp_path / "whole", progress=False)
    part = tmp_path / "part"
    with pytest.raises(Interrupt):  # killed after step 3; the last checkpoint is step 2
        run(problem, part, progress=False, on_step=stop_after(3))
    meta, _ = _checkpoint.load(part, job, method, tune_module.SHAPES[method](problem))
    assert meta["step"] == 2
    resumed = run(problem, part, resume=True, progress=False)
    np.testing.assert_array_equal(resumed.theta, whole.theta)
    assert _comparable(resumed.history) == _comparable(whole.history)
    assert resumed.variant_steps == whole.variant_steps


# What differs between two runs of one job: readings of the run itself (its clock, its
# kernels' memory, which depends on what the process compiled before) and its folder.
_CLOCK = ("elapsed_s", "wall_clock_s", "compile_s", "tuning_s", "report_s", "total_s", "out",
          "timing", "kernel_memory_bytes")  # fmt: skip
_SECONDS = re.compile(r"\d s\b")  # report.md's lines that give seconds


def _without_clock(x):
    if isinstance(x, dict):
        return {k: _without_clock(v) for k, v in x.items() if k not in _CLOCK}
    if isinstance(x, list):
        return [_without_clock(v) for v in x]
    return x


def _folder(out: Path) -> dict:
    """Every file a run wrote, its clock readings left out: report.json and history.csv
    parsed, report.md without its timing lines, figures as present, the rest as bytes."""
    files = {}
    for f in sorted(out.iterdir()):
        if f.name == "report.json":
            files[f.name] = _without_clock(json.loads(f.read_text()))
        elif f.name == "history.csv":
            files[f.name] = _without_clock(list(csv.DictReader(f.open())))
        elif f.name == "report.md":
            lines = f.read_text().splitlines()
            files[f.name] = [line for line in lines if not _SECONDS.search(line)]
        elif f.suffix == ".png":
            files[f.name] = f.read_bytes()[:4]
        elif f.name != _checkpoint.NAME:
            files[f.name] = f.read_bytes()
    return files


@pytest.mark.slow
@pytest.mark.parametrize("method", ["grad", "cmaes"])
def test_a_resumed_run_writes_what_the_uninterrupted_run_writes(job, tmp_path, method):
    """Killed after a checkpoint, then resumed (and resumed again once finished): the whole
    output folder, report included, is the uninterrupted run's."""
    whole, part = tmp_path / "whole", tmp_path / "part"
    tuning.tune(job, whole, method=method, progress=False)
    with pytest.raises(Interrupt):
        tuning.tune(job, part, method=method, progress=False, on_step=stop_after(3))
    assert not (part / "report.json").exists()
    tuning.tune(job, part, method=method, resume=True, progress=False)
    assert _folder(part) == _folder(whole)
    tuning.tune(job, part, method=method, resume=True, progress=False)  # a finished run
    assert _folder(part) == _folder(whole)


def _damage(path: Path, name: str, array):
    with np.load(path) as f:
        arrays = {k: f[k] for k in f.files}
    if array is None:
        del arrays[name]
    else:
        arrays[name] = array
    np.savez(path, **arrays)


@pytest.mark.parametrize("method, name, array", [
    ("grad", "thetas", None), ("grad", "best_theta", np.zeros(5)), ("grad", "opt.1", None),
    ("cmaes", "es", None), ("cmaes", "best_theta", np.zeros((2, 2))),
])  # fmt: skip
def test_a_damaged_checkpoint_is_refused_before_compiling(job, tmp_path, no_tuning_compile,
                                                          method, name, array):  # fmt: skip
    out = tmp_path / "run"
    _checkpoint.save(out, job, method, {"step": 2}, **_checkpoint_arrays(job, method))
    _damage(out / _checkpoint.NAME, name, array)
    with pytest.raises(jaxlos.ConfigError, match=rf"checkpoint.npz: key '{name}': expected"):
        tuning.tune(job, out, method=method, resume=True, progress=False)


def _checkpoint_arrays(job, method) -> dict:
    """Arrays of the shapes a checkpoint of ``method`` holds for ``job``."""
    problem = tuning.prepare(job)
    return {name: np.zeros(shape or (3,)) for name, shape in
            tune_module.SHAPES[method](problem).items()}  # fmt: skip


def test_cmaes_draws_from_the_job_seed_alone(job, problem, tmp_path):
    """pycma samples from a generator seeded by the job, never numpy's global state."""
    np.random.seed(1)
    before = np.random.get_state()[1].copy()
    first = run_cmaes(problem, tmp_path / "first", progress=False)
    np.testing.assert_array_equal(np.random.get_state()[1], before)  # left alone
    np.random.seed(2)
    again = run_cmaes(problem, tmp_path / "again", progress=False)
    assert _comparable(again.history) == _comparable(first.history)
    reseeded = replace(job, train=replace(job.train, seed=job.train.seed + 1))
    other = run_cmaes(replace(problem, job=reseeded), tmp_path / "other", progress=False)
    assert [r["sigma"] for r in other.history] != [r["sigma"] for r in first.history]


def test_non_finite_step_is_skipped_and_never_the_result(job, problem, tmp_path, monkeypatch):
    calls = []
    original = tuning.Evaluator.value_and_grad

    def flaky(self, theta, eps):
        calls.append(1)
        loss, grad = original(self, theta, eps)
        if len(calls) == 3:  # the gradient check at the initial gains is call 1, step 1 call 2
            return float("nan"), grad * np.nan
        return loss, grad

    monkeypatch.setattr(tuning.Evaluator, "value_and_grad", flaky)
    result = run_grad(problem, tmp_path / "out", progress=False)
    assert result.skipped == [2]
    h = result.history
    assert h[1]["skipped"] == 1 and h[0]["skipped"] == 0
    assert (h[1]["k1"], h[1]["L"]) == (h[0]["k1"], h[0]["L"])  # no update on that step
    assert np.all(np.isfinite(result.theta)) and np.isfinite(result.exact_final)


def test_cli_job_writes_an_exact_model_report(tmp_path, capsys):
    path = write_job(tmp_path / "tiny.toml", optimizer={"steps": 2})
    out = tmp_path / "run"
    assert cli.run(["tune", str(path), "--out", str(out), "--no-progress"]) == 0
    assert "held-out objective" in capsys.readouterr().out
    for name in ("report.md", "report.json", "history.csv", "checkpoint.npz", "tuned_case2.toml"):
        assert (out / name).is_file(), name
    for png in ("convergence.png", "rate_response_case2.png"):
        assert (out / png).read_bytes()[:4] == b"\x89PNG"
    report = json.loads((out / "report.json").read_text())
    rows = list(csv.DictReader((out / "history.csv").open()))
    assert [int(r["step"]) for r in rows] == [1, 2]

    # The report's held-out numbers are the exact model's (eps = 0), from jaxlos itself.
    job = tuning.load_job(path)
    problem = tuning.prepare(job)
    tuned = report["gains"]["tuned"]
    theta = problem.tuned.to_theta([tuned[n] for n in problem.tuned.names])
    group = problem.heldout[job.controller].groups[0]
    exact = jaxlos.simulate_batch(exact_params(group.params, problem.tuned, theta))
    exact_rms = float(np.mean(exact.metrics["pitch"]["rms_error_deg_s"]))
    reported = report["heldout"]["scenarios"]["case2"]["tuned"]["rms_error_deg_s"]["mean"]
    assert reported == pytest.approx(exact_rms, rel=1e-9 if X64 else 1e-5)
    smoothed_params = tuning.with_widths(
        exact_params(group.params, problem.tuned, theta), dict.fromkeys(jaxlos.SITES, 1e-3)
    )
    smoothed = float(
        np.mean(jaxlos.simulate_batch(smoothed_params).metrics["pitch"]["rms_error_deg_s"])
    )
    assert abs(smoothed - reported) > 0.01 * reported  # the check can tell the two apart

    # The tuned config is one `jaxlos simulate` loads, with the tuned gains.
    params = jaxlos.load_config(out / "tuned_case2.toml")
    assert float(params.pitch.gains.k1) == pytest.approx(tuned["k1"])
    assert float(params.pitch.gains.L) == pytest.approx(tuned["L"])
    assert float(params.pitch.gains.k2) == 2.5  # untuned gains keep their values


def test_case1_and_case2_share_one_batch_with_padded_signals(tmp_path):
    path = write_job(tmp_path / "two.toml", scenario=[
        {"config": "case1.toml", "train": {"plant.inertia_scale": [0.9, 1.1]}},
        {"config": "case2.toml", "train": {"plant.inertia_scale": [0.9, 1.1]}},
    ])  # fmt: skip
    job = tuning.load_job(path)
    problem = tuning.prepare(job)
    (group,) = problem.train.groups  # one compiled structure for both cases
    assert group.scenarios == ("case1", "case2") and group.slices == ((0, 3), (3, 6))
    case2 = replace(job, scenarios=job.scenarios[1:])
    ref = _scenarios.build(case2, "train", _scenarios.draw(case2, "train")).groups[0].params
    t = jnp.linspace(0.0, 0.03, 7)

    def values(signal, row):
        one = jax.tree_util.tree_map(lambda x: x[row], signal)
        return jax.vmap(lambda tt: jaxlos._signals.value(one, tt))(t)

    for field in ("q", "r"):
        merged, single = getattr(group.params.base, field), getattr(ref.base, field)
        assert merged.sine_amp.shape[-1] == 1 and single.sine_amp.shape[-1] == 0  # padded
        for i in range(3):
            np.testing.assert_array_equal(values(merged, 3 + i), values(single, i))


@pytest.mark.parametrize("level", [0.25, 0.5, 1.0])
def test_cvar_is_the_mean_of_the_worst_fraction(level):
    costs = jnp.asarray([3.0, 1.0, 4.0, 1.5, 9.0, 2.0, 6.0, 5.0])
    worst = np.sort(np.asarray(costs))[::-1][: int(level * 8)]
    assert float(tuning.cvar(costs, level)) == pytest.approx(worst.mean())
    assert float(tuning.mean(costs)) <= float(tuning.smooth_max(costs, 0.5)) <= float(costs.max())


@pytest.mark.slow
def test_reverse_mode_runs_under_the_commands_devices(tmp_path):
    """`jaxlos tune` with reverse-mode gradients under the command's XLA settings (one
    device per core): the cotangent reaches the compiled kernel in its sharding."""
    import os
    import subprocess
    import sys

    path = write_job(
        tmp_path / "rev.toml",
        gradient={"mode": "reverse"},
        optimizer={"steps": 1, "eval_every": 1, "checkpoint_every": 1},
        train={"variants": 4},
        tune={"compare": []},  # the report's compared controllers are tested in-process
    )  # fmt: skip  (4: split over 2 devices)
    cmd = [sys.executable, "-m", "jaxlos.cli", "tune", str(path), "--out", str(tmp_path / "o"),
           "--no-progress"]  # fmt: skip
    # the suite's one-device XLA_FLAGS left out: the command sets its own, a device per core
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=env)
    assert run.returncode == 0, run.stderr[-2000:]
    assert "held-out objective" in run.stdout


def test_cmaes_can_start_from_the_screen(job, problem, tmp_path):
    """[cmaes] start = "screen": the first mean is the best of the exact-model screen, so
    the result is at least as good as that candidate, and the report says so."""
    j = replace(job, cmaes=replace(job.cmaes, start="screen", generations=2),
                optimizer=replace(job.optimizer, screen=4))  # fmt: skip
    result = run_cmaes(replace(problem, job=j), tmp_path / "out", progress=False)
    s = result.screen
    assert s is not None and s["candidates"] == 4 and s["best"] <= s["initial"]
    assert result.exact_final <= s["best"]
    start = problem.tuned.to_theta([s["best_gains"][n] for n in problem.tuned.names])
    es = _cmaes_strategy(j, start)
    np.testing.assert_allclose(es.mean, start)


def _cmaes_strategy(job, theta):
    from jaxlos.tuning._cmaes import _strategy

    return _strategy(job, theta)
