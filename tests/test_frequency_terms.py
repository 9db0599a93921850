"""Frequency terms of a tuning job ([[frequency]]): the value is `jaxlos freqresp`'s
gain at the same point, its derivatives (forward and reverse) agree with finite
differences of the smoothed model, bad input is refused naming the key before anything
compiles, and a job with such terms runs end to end with the terms in report.md."""

import copy
import json
from dataclasses import replace

import jax.numpy as jnp
import numpy as np
import pytest
import tomli_w
from _tuning_job import JOB
from jaxlos.tuning import _grad

from jaxlos import ConfigError, freqresp, tuning
from jaxlos.cli import run as cli_run

X64 = JOB["tune"]["dtype"] == "float64"
FAST = {"settle_s": 0.02, "measure_s": 0.02}  # a window of one cycle from 0.05 s (20 Hz)
LOAD = {"name": "load_20hz", "input": "load", "freq_hz": 20.0, "amp": 0.05, **FAST}
REFERENCE = {"input": "reference", "freq_hz": 50.0, "amp": 0.5, "weight": 0.5, "variants": 2,
             "draws": {"plant.inertia_scale": [0.9, 1.1]}, **FAST}  # fmt: skip


def job_file(path, frequency, **changes):
    table = copy.deepcopy(JOB)
    table["frequency"] = copy.deepcopy(frequency)
    table.update(changes)
    path.write_text(tomli_w.dumps(table))
    return path


@pytest.fixture(scope="module")
def job_path(tmp_path_factory):
    return job_file(tmp_path_factory.mktemp("freq") / "job.toml", [LOAD, REFERENCE])


@pytest.fixture(scope="module")
def problem(job_path):
    return tuning.prepare(tuning.load_job(job_path))


@pytest.fixture(scope="module")
def evaluator(problem):
    ev = problem.evaluator("train")
    theta0 = problem.tuned.init_theta()
    values = ev.population_values(theta0[None], 0.0)
    ev.set_scales_from([v[0] for v in values])
    ev.set_widths_from([v[0] for v in ev.last_sites])
    return ev


def test_the_job_reads_its_terms(problem):
    job = problem.job
    load, ref = job.frequency
    assert (load.name, ref.name) == ("load_20hz", "reference_50hz")
    # no config: the first scenario's, with its overrides; still by default
    assert load.config.name == "case2.toml" and load.overrides == JOB["scenario"][0]["overrides"]
    assert load.plan.table["pitch"]["reference_deg_s"] == {"const": 0.0}
    assert load.window == 0 and (load.variants, ref.variants) == (1, 2)
    groups = problem.train.groups
    assert [g.members for g in groups] == [("case2",), ("load_20hz",), ("reference_50hz",)]
    assert groups[2].weights == (0.5,) and groups[1].probe.k == 0
    assert groups[1].params.sim.n_rate == 1024  # the term's own horizon (0.1 s, whole blocks)


def test_value_is_freqresps_gain(problem, evaluator):
    """At the initial gains (Table I: case2's), the exact model's term values are what
    `jaxlos freqresp` reports at the same config, probe and amplitude."""
    values = evaluator.population_values(problem.tuned.init_theta()[None], 0.0)
    load, ref = problem.job.frequency
    overrides = JOB["scenario"][0]["overrides"]
    r = freqresp.run_freqresp("configs/case2.toml", input="load", freqs=[20.0], amps=[0.05],
                              still=True, overrides=overrides, **FAST)  # fmt: skip
    got = float(values[1][0, 0, 0, 0])
    assert got == pytest.approx(float(r.table["gain"][0]), rel=1e-6 if X64 else 1e-4)
    inertia = problem.train.draws["reference_50hz"]["plant.inertia_scale"]
    for j, scale in enumerate(inertia):
        r = freqresp.run_freqresp(
            "configs/case2.toml", input="reference", freqs=[50.0], amps=[0.5], still=True,
            overrides={**overrides, "plant.inertia_scale": float(scale)}, **FAST,
        )  # fmt: skip
        sensitivity = 10 ** (float(r.table["sensitivity_db"][0]) / 20)
        got = float(values[2][0, j, 0, 0])
        assert got == pytest.approx(sensitivity, rel=1e-6 if X64 else 1e-4)
    # the two draws differ: a real comparison per variant
    assert abs(float(values[2][0, 0, 0, 0]) / float(values[2][0, 1, 0, 0]) - 1) > 1e-3


@pytest.mark.slow
def test_forward_and_reverse_derivatives_match_finite_differences(problem, evaluator):
    """The load term's Jacobian in the gains, smoothed model (factor 1), whole-horizon
    tangents: forward (jvp) == reverse (grad) == a central difference."""
    gi, factor = 1, 1.0
    group = problem.train.groups[gi]
    params = evaluator.smoothed(gi, factor)
    theta = jnp.asarray(problem.tuned.init_theta(), evaluator.dtype)
    d = theta.shape[0]
    whole = replace(group, window=0)
    fwd = evaluator.static("forward", whole)
    values, jac = _grad._forward_rows(theta[None], params, fwd)
    cot = jnp.ones_like(values)  # (B, A, T): one variant, one axis, one term
    _, grad_r = _grad._reverse(theta, params, cot, evaluator.static("reverse", whole))
    h = 1e-5 if X64 else 1e-2
    thetas = jnp.concatenate([theta[None] + h * jnp.eye(d), theta[None] - h * jnp.eye(d)])
    pop = np.asarray(_grad._population(thetas, params, evaluator.static("population", whole)))
    fd = (pop[:d, 0, 0, 0] - pop[d:, 0, 0, 0]) / (2 * h)
    jac = np.asarray(jac[0, 0, 0])
    np.testing.assert_allclose(jac, fd, rtol=1e-4 if X64 else 5e-2)
    np.testing.assert_allclose(np.asarray(grad_r), jac, rtol=1e-6 if X64 else 1e-3)
    assert np.all(np.abs(jac) > 1e-3 * abs(float(values[0, 0, 0])))  # every gain matters


def test_the_terms_enter_the_objective(problem, evaluator):
    """Each term counts as a scenario of one term: weight x aggregate of value / scale,
    the scale its mean at the initial gains (so 1 x weight there)."""
    values = evaluator.population_values(problem.tuned.init_theta()[None], 0.0)
    total = float(evaluator.objective_of(values)[0])
    scenario_only = tuning.Evaluator(
        problem.job, replace(problem.train, groups=problem.train.groups[:1]), problem.tuned,
        problem.axes, problem.dtype,
    )  # fmt: skip
    scenario_only.scales = evaluator.scales[:1]
    base = float(scenario_only.objective_of(values[:1])[0])
    # at the initial gains every term's cost is 1: the load term at weight 1, the
    # reference term's CVaR of two variants of mean 1 at weight 0.5
    v = np.asarray(values[2][0, :, 0, 0], float)
    cvar = max(v) / v.mean()  # cvar_level 0.5 of two variants: the worse one
    assert total - base == pytest.approx(1.0 + 0.5 * cvar, rel=1e-5)


# -- refusals -----------------------------------------------------------------------------


@pytest.mark.usefixtures("no_tuning_compile")
@pytest.mark.parametrize(
    "edit, key, words",
    [
        (dict(freq_hz=1500.0), "frequency.0.freq_hz", "up to 1000 Hz"),  # 0.2 x 5 kHz
        (dict(freq_hz=None), "frequency.0.freq_hz", "required"),
        (dict(amp=0.0), "frequency.0.amp", "> 0"),
        (dict(amp=None), "frequency.0.amp", "required"),
        (dict(input="sideways"), "frequency.0.input", "'base', 'load', 'reference'"),
        (dict(input=None), "frequency.0.input", "required"),
        (dict(base_axis="q"), "frequency.0.base_axis", 'only with input = "base"'),
        (dict(input="base", base_axis="x"), "frequency.0.base_axis", "p, q or r"),
        (dict(axis="yaw"), "frequency.0.axis", "prescribes the yaw motion"),
        (dict(weight=-1.0), "frequency.0.weight", ">= 0"),
        (dict(scale=0.0), "frequency.0.scale", "> 0"),
        (dict(eps=1.0), "frequency.0.eps", "no such key"),
        (dict(config="nowhere.toml"), "frequency.0.config", "existing"),
        (dict(name="case2"), "frequency.0.name", "not used by a scenario"),
        (dict(draws={"sim.mode": [0, 1]}), "frequency.0.draws.sim.mode", "numeric"),
        (dict(overrides={"pitch.gainz.k1": 1.0}), "pitch.gainz", "frequency term 'load_20hz'"),
    ],
)
def test_bad_frequency_term_is_refused_naming_the_key(tmp_path, edit, key, words, compile_log):
    item = dict(LOAD)
    for k, v in edit.items():
        if v is None:
            item.pop(k)
        else:
            item[k] = v
    path = job_file(tmp_path / "job.toml", [item])
    with pytest.raises(ConfigError) as info:
        tuning.prepare(tuning.load_job(path))
    e = info.value
    assert e.key == key and words in str(e) and str(path) in str(e), str(e)
    assert len(compile_log) == 0


@pytest.mark.usefixtures("no_tuning_compile")
def test_a_term_whose_config_cannot_run_the_tuned_axes(tmp_path, compile_log):
    gains = {"k1": {"lower": 2.0, "upper": 2000.0}, "yaw.k1": {"lower": 2.0, "upper": 2000.0}}
    scenario = {"config": "two_axis.toml", "train": {"plant.inertia_scale": [0.9, 1.1]}}
    path = job_file(tmp_path / "job.toml", [dict(LOAD, config="case2.toml")], gains=gains,
                    scenario=[scenario])  # fmt: skip
    with pytest.raises(ConfigError) as info:
        tuning.prepare(tuning.load_job(path))
    assert info.value.key == "frequency.0.config" and "['pitch', 'yaw']" in str(info.value)
    assert len(compile_log) == 0


# -- end to end ---------------------------------------------------------------------------


@pytest.mark.slow
def test_tune_command_reports_the_terms(job_path, problem, tmp_path, capsys):
    out = tmp_path / "run"
    argv = ["tune", str(job_path), "--out", str(out), "--method", "cmaes", "--no-progress"]
    assert cli_run(argv) == 0
    capsys.readouterr()
    report = json.loads((out / "report.json").read_text())
    held = report["heldout"]
    assert set(held["frequency"]) == {"load_20hz", "reference_50hz"}
    labels = ("initial", "tuned", "pid")
    for name in ("load_20hz", "reference_50hz"):
        s = held["frequency"][name]
        assert set(labels) <= set(s)
        assert s["initial"]["objective"]["aggregate"] == pytest.approx(
            1.0 if name == "load_20hz" else s["initial"]["gain"]["worst"]
            / s["initial"]["gain"]["mean"], rel=1e-6)  # fmt: skip
        assert all(np.isfinite(s[lb]["gain_db"]["mean"]) for lb in labels)
        assert s["pid"]["gain"]["mean"] != pytest.approx(s["initial"]["gain"]["mean"], rel=1e-3)
    # the held-out total: the scenario's aggregate plus each term's, weighted
    for lb in labels:
        parts = held["scenarios"]["case2"][lb]["objective"]["aggregate"] + sum(
            w * held["frequency"][n][lb]["objective"]["aggregate"]
            for n, w in (("load_20hz", 1.0), ("reference_50hz", 0.5))
        )
        assert held["objective"][lb] == pytest.approx(parts, rel=1e-9)
    # the tuned gains' held-out value is the exact model's, from freqresp's scan
    tuned = report["gains"]["tuned"]
    theta = problem.tuned.to_theta([tuned[n] for n in problem.tuned.names])
    group = problem.heldout[problem.job.controller].groups[1]
    ev = problem.evaluator("heldout")
    mine = ev.population_values(np.asarray(theta)[None], 0.0)[1]
    assert held["frequency"]["load_20hz"]["tuned"]["gain"]["mean"] == pytest.approx(
        float(mine[0, 0, 0, 0]), rel=1e-9 if X64 else 1e-5)  # fmt: skip
    assert group.probe is not None
    md = (out / "report.md").read_text()
    assert "## Frequency terms (held-out, exact model)" in md
    assert "| load_20hz (frequency term) |" in md
    assert "rate error per load torque \\|e / T_load\\|" in md  # escaped: one table cell
    assert "20 Hz, 0.05 N m on pitch.load_torque" in md
    db = held["frequency"]["load_20hz"]["tuned"]["gain_db"]["mean"]
    assert f"{db:.2f}" in md


@pytest.mark.slow
def test_gradient_method_runs_with_the_terms(job_path, problem, tmp_path):
    """Forward-mode steps (and the start's gradient check) through the frequency terms."""
    result, report = tuning.tune(problem.job, out=tmp_path / "grad", method="grad",
                                 progress=False)  # fmt: skip
    assert len(result.history) == problem.job.optimizer.steps
    assert np.all(np.isfinite([r["loss"] for r in result.history]))
    checks = report["cost"]["gradient"]["checks"]
    assert checks and all(np.all(np.isfinite(c["grad"])) for c in checks)
    assert "reference_50hz" in report["heldout"]["frequency"]
    assert "reference_50hz" in report["cost"]["smoothing"]["widths"]


def test_the_default_jobs_commented_example_reads(tmp_path):
    """The example in tune_default.toml, uncommented, is a valid job (no compile)."""
    text = tuning.DEFAULT_JOB.read_text()
    head, example = text.split("# [[frequency]]\n")
    lines = ["[[frequency]]"] + [line[2:] for line in example.splitlines()]
    path = tmp_path / "tune_default.toml"
    path.write_text(head + "\n".join(lines) + "\n")
    (fr,) = tuning.load_job(path).frequency
    assert (fr.name, fr.input, fr.freq_hz, fr.amp, fr.variants) == ("isolation_2hz", "base",
                                                                    2.0, 0.5, 4)  # fmt: skip
    assert fr.plan.signal_key == "base.r_deg_s" and set(fr.draws) == {"plant.inertia_scale"}
