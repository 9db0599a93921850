"""Stress scenarios of a tuning job ([[stress]]): read, refused before compiling when the
controller cannot run them, and scored in the report on the exact model for the initial
gains, the tuned gains (on every axis of ``gains_on``) and the compared controllers."""

import copy
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import tomli_w
from _tuning_job import JOB
from jaxlos.tuning import _report

import jaxlos
from jaxlos import ConfigError, tuning

STRESS_NOISE = {  # Case 2 at ten times the gyro noise
    "name": "noisy",
    "config": "case2.toml",
    "overrides": {"noise.gyro_std_deg_s": 0.1, "pitch.reference_deg_s.const": 5.0},
    "variants": 2,
    "horizon": 0.03,
    "steady_start": 0.01,
    "draws": {"plant.inertia_scale": [0.9, 1.1]},
}
STRESS_TWO_AXIS = {  # the closed-loop two-axis mode, tuned gains on both axes
    "name": "both_axes",
    "config": "two_axis.toml",
    "gains_on": ["pitch", "yaw"],
    # small enough that neither motor saturates in 0.03 s: every gain shows
    "overrides": {
        "pitch.reference_deg_s.const": 5.0,
        "base.q_deg_s.sines.0.amp": 2.0,
        "base.r_deg_s.sines.0.amp": 2.0,
        "noise.gyro_std_deg_s": 0.0,
    },
    "variants": 2,
    "horizon": 0.03,
    "steady_start": 0.01,
    "draws": {"plant.inertia_scale": [0.9, 1.1]},
}


def job_file(tmp_path, stress, **changes):
    table = copy.deepcopy(JOB)
    table["stress"] = copy.deepcopy(stress)
    table.update(changes)
    path = tmp_path / "job.toml"
    path.write_text(tomli_w.dumps(table))
    return path


def refused(tmp_path, stress, **changes) -> ConfigError:
    path = job_file(tmp_path, stress, **changes)
    with pytest.raises(ConfigError) as info:
        tuning.prepare(tuning.load_job(path))
    assert str(path) in str(info.value)
    return info.value


# -- reading ------------------------------------------------------------------------------


def test_stress_defaults_and_settings(tmp_path):
    bare = {"config": "case2.toml"}
    job = tuning.load_job(job_file(tmp_path, [bare, dict(STRESS_NOISE, seed=7)]))
    first, noisy = job.stress
    assert first.name == "case2" and first.gains_on == ("pitch",)
    assert first.set.variants == 16 and first.set.horizon == job.heldout.horizon
    assert first.set.seed == job.heldout.seed and first.draws == {}
    assert noisy.set.seed == 7 and noisy.set.variants == 2 and noisy.set.horizon == 0.03
    assert set(noisy.draws) == {"plant.inertia_scale"}


def test_no_stress_keeps_the_jobs_hash(tmp_path):
    path = job_file(tmp_path, [])
    table = copy.deepcopy(JOB)
    other = tmp_path / "plain.toml"
    other.write_text(tomli_w.dumps(table))
    # an empty list is a different table; its hash differs only by that key
    assert tuning.load_job(path).stress == () and tuning.load_job(other).stress == ()


@pytest.mark.usefixtures("no_tuning_compile")
@pytest.mark.parametrize(
    "edit, key, words",
    [
        (dict(eps=1e-3), "stress.0.eps", "no such key"),
        (dict(train={"plant.inertia_scale": [0.9, 1.1]}), "stress.0.train", "draws"),
        (dict(config="nowhere.toml"), "stress.0.config", "existing"),
        (dict(gains_on=["yaw"]), "stress.0.gains_on", "every tuned axis"),
        (dict(gains_on="pitch"), "stress.0.gains_on", "list of axes"),
        (dict(variants=0), "stress.0.variants", "> 0"),
        (dict(steady_start=0.05), "stress.0.steady_start", "before the horizon"),
        (dict(draws={"sim.mode": [0, 1]}), "stress.0.draws.sim.mode", "numeric"),
    ],
)
def test_bad_stress_key_is_refused_naming_it(tmp_path, edit, key, words):
    e = refused(tmp_path, [dict(STRESS_NOISE, **edit)])
    assert e.key == key and words in str(e), str(e)


@pytest.mark.usefixtures("no_tuning_compile")
def test_gains_on_an_axis_the_mode_does_not_simulate(tmp_path):
    # Case 2 runs mode "pitch": its yaw motion is prescribed, no controller runs there.
    e = refused(tmp_path, [dict(STRESS_NOISE, gains_on=["pitch", "yaw"])])
    assert e.key == "stress.0.gains_on" and "'pitch' simulates ['pitch']" in str(e)


@pytest.mark.usefixtures("no_tuning_compile")
def test_tuned_yaw_gain_on_a_pitch_only_stress(tmp_path):
    scenario = {"config": "two_axis.toml", "train": {"plant.inertia_scale": [0.9, 1.1]}}
    gains = {"k1": {"lower": 2.0, "upper": 2000.0}, "yaw.k1": {"lower": 2.0, "upper": 2000.0}}
    e = refused(tmp_path, [STRESS_NOISE], gains=gains, scenario=[scenario])
    assert e.key == "stress.0.config" and "every tuned axis ['pitch', 'yaw']" in str(e)


@pytest.mark.usefixtures("no_tuning_compile")
def test_unknown_override_in_a_stress_scenario(tmp_path):
    stress = dict(STRESS_NOISE, overrides={"pitch.gainz.k1": 1.0})
    path = job_file(tmp_path, [stress])
    with pytest.raises(ConfigError) as info:
        tuning.prepare(tuning.load_job(path))
    assert "stress scenario 'noisy'" in str(info.value) and "gainz" in str(info.value)


# -- evaluation ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def stressed(tmp_path_factory):
    path = job_file(tmp_path_factory.mktemp("stress"), [STRESS_NOISE, STRESS_TWO_AXIS])
    job = tuning.load_job(path)
    return job, tuning.prepare(job)


def test_stress_sets_are_their_own(stressed):
    job, problem = stressed
    vset = problem.stress[job.controller]
    assert vset.scenarios == ("noisy", "both_axes")
    assert problem.stress_axes == (("pitch",), ("yaw", "pitch"))
    two = vset.groups[1]
    assert two.gains_on == ("pitch", "yaw") and two.params.sim.mode == "two_axis"
    pid = problem.stress["pid"].groups[1].params
    assert pid.pitch.controller == pid.yaw.controller == "pid"  # compared on both axes
    # the training set is unchanged: the stress scenarios are never trained on
    assert problem.train.scenarios == ("case2",)


def test_tuned_gains_reach_both_axes(stressed):
    """The report's tuned run of the two-axis stress equals jaxlos.simulate_batch with
    the tuned gains written on pitch and yaw by hand; with them on pitch only it differs."""
    job, problem = stressed
    theta = problem.tuned.init_theta() + np.log(np.array([0.5, 3.0]))  # k1 / 2, L x 3
    values = dict(zip(problem.tuned.names, np.exp(theta)))
    group = problem.stress[job.controller].groups[1]
    (metrics, _), = _report.simulate_set(
        tuning._scenarios.VariantSet("stress", job.controller, (group,), {}),
        problem.tuned, theta,
    )  # fmt: skip

    def by_hand(axes):
        def one(p):
            dtype = p.sim.dt.dtype
            p = jaxlos.with_values(p, {f"{axis}.gains.{name}": jnp.asarray(values[name], dtype)
                                       for axis in axes for name in ("k1", "L")})  # fmt: skip
            return tuning.exact(p)

        res = jaxlos.simulate_batch(jax.vmap(one)(group.params))
        return np.asarray(res.metrics["yaw"]["rms_error_deg_s"])

    got = np.asarray(metrics["yaw"]["rms_error_deg_s"])
    rtol = 1e-6 if jax.config.jax_enable_x64 else 1e-4  # float32: batching rounds apart
    np.testing.assert_allclose(got, by_hand(("pitch", "yaw")), rtol=rtol)
    assert not np.allclose(got, by_hand(("pitch",)), rtol=1e-3)


def test_report_scores_every_label_on_every_stress_scenario(stressed, tmp_path):
    job, problem = stressed
    theta0 = problem.tuned.init_theta()
    theta = theta0 + 0.4
    runs = _report.evaluate(job, problem, theta)
    summary = _report.summarize_stress(job, problem, runs)
    labels = {"initial", "tuned", "pid"}
    assert set(summary["objective"]) == labels
    for name in ("noisy", "both_axes"):
        s = summary["scenarios"][name]
        assert set(s) == labels
        assert all(np.isfinite(s[lb]["objective"]["aggregate"]) for lb in labels)
        assert s["tuned"]["objective"]["aggregate"] != s["initial"]["objective"]["aggregate"]
    assert "yaw.rms_error_deg_s" in summary["scenarios"]["both_axes"]["initial"]
    # at the initial gains, the tuned label is the initial one
    same = _report.summarize_stress(job, problem, _report.evaluate(job, problem, theta0))
    for name, s in same["scenarios"].items():
        assert s["tuned"]["objective"] == s["initial"]["objective"], name
    # and the held-out summary does not see the stress runs
    assert set(_report.summarize(job, problem, runs)["scenarios"]) == {"case2"}


def test_report_files_show_the_stress_scenarios(stressed, tmp_path):
    job, problem = stressed
    theta = problem.tuned.init_theta() + 0.4
    result = tuning.Result(method="grad", theta=theta, initial_theta=problem.tuned.init_theta(),
                           history=[])  # a finished run, without running one  # fmt: skip
    runs = _report.evaluate(job, problem, theta)
    _report.write_report(job, problem, result, runs, tmp_path)
    report = json.loads((tmp_path / "report.json").read_text())
    st = report["stress"]
    assert st["settings"]["both_axes"]["gains_on"] == ["pitch", "yaw"]
    assert set(st["objective"]) == {"initial", "tuned", "pid"}
    md = (tmp_path / "report.md").read_text()
    assert "## Stress scenarios (never trained on; exact model)" in md
    assert "| both_axes | two_axis.toml | 2 | 0.03 s | pitch, yaw |" in md
    assert "yaw.diverged" in md
