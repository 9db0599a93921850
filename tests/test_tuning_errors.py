"""Bad tuning input: each gets a clear error naming the file and the key, before anything
compiles (tuning's compiler and jaxlos' simulator are booby-trapped to prove it)."""

import copy

import numpy as np
import pytest
import tomli_w
from _tuning_job import JOB
from jaxlos.tuning import _checkpoint
from jaxlos.tuning._tune import tune

from jaxlos import ConfigError, cli, tuning

# tuning's compiler and jaxlos' simulator refuse to run (conftest)
pytestmark = pytest.mark.usefixtures("no_tuning_compile")


def job_file(tmp_path, edit, name="job.toml"):
    table = copy.deepcopy(JOB)
    edit(table)
    path = tmp_path / name
    path.write_text(tomli_w.dumps(table))
    return path


def load_error(tmp_path, edit) -> ConfigError:
    path = job_file(tmp_path, edit)
    with pytest.raises(ConfigError) as info:
        tuning.prepare(tuning.load_job(path))
    assert str(path) in str(info.value)
    return info.value


def _set(*keys, value):
    def edit(table):
        node = table
        for k in keys[:-1]:
            node = node.setdefault(k, {}) if not isinstance(node, list) else node[int(k)]
        node[keys[-1]] = value

    return edit


def test_unknown_gain_name(tmp_path):
    e = load_error(tmp_path, _set("gains", "kp", value={"lower": 1.0, "upper": 2.0}))
    assert e.key == "gains.kp" and "k1, k2, L, lambda0" in str(e)


def test_unknown_current_gain_name(tmp_path):
    e = load_error(tmp_path, _set("current_gains", "k3", value={"lower": 1.0, "upper": 2.0}))
    assert e.key == "current_gains.k3" and "STW" in str(e)


@pytest.mark.parametrize("lower, upper", [(5.0, 5.0), (10.0, 1.0)])
def test_bounds_lower_not_below_upper(tmp_path, lower, upper):
    e = load_error(tmp_path, _set("gains", "k1", value={"lower": lower, "upper": upper}))
    assert e.key == "gains.k1.lower" and "lower < upper" in str(e)


def test_init_outside_bounds(tmp_path):
    e = load_error(tmp_path, _set("gains", "k1", value={"lower": 1.0, "upper": 100.0}))
    assert e.key == "gains.k1.init" and "[1, 100]" in str(e)  # Table I's 120 is outside
    e = load_error(tmp_path, _set("gains", "L", value={"init": 0.1, "lower": 1.0, "upper": 9.0}))
    assert e.key == "gains.L.init"


def test_log_space_needs_positive_bounds(tmp_path):
    e = load_error(tmp_path, _set("gains", "k2", value={"lower": 0.0, "upper": 9.0}))
    assert e.key == "gains.k2.lower" and "log" in str(e)


@pytest.mark.parametrize("value", [0.0, -1e-3, 10.5, "x", [], [1.0, 0.0], True])
def test_homotopy_factor_out_of_range(tmp_path, value):
    e = load_error(tmp_path, _set("smoothing", "factor", value=value))
    assert e.key == "smoothing.factor" and "(0, 10]" in str(e)


@pytest.mark.parametrize("key", ["eps_start", "eps_end", "schedule"])
def test_single_eps_keys_are_refused_naming_the_new_ones(tmp_path, key):
    e = load_error(tmp_path, _set("smoothing", key, value=1e-3))
    assert e.key == f"smoothing.{key}" and "factor" in str(e) and "stw_q" in str(e)


def test_explicit_widths_checked_per_site(tmp_path):
    e = load_error(tmp_path, _set("smoothing", "widths", value={"stw_x": 1.0}))
    assert e.key == "smoothing.widths.stw_x" and "sliding" in str(e)
    e = load_error(tmp_path, _set("smoothing", "widths", value={"stw_q": -1.0}))
    assert e.key == "smoothing.widths.stw_q" and ">= 0" in str(e)
    e = load_error(tmp_path, _set("smoothing", "widths", value="max"))
    assert e.key == "smoothing.widths" and "rms" in str(e)
    e = load_error(tmp_path, _set("cmaes", "factor", value=11.0))
    assert e.key == "cmaes.factor"


def test_width_scales_checked_per_site(tmp_path):
    e = load_error(tmp_path, _set("smoothing", "scale", value={"ftdo_9": 0.5}))
    assert e.key == "smoothing.scale.ftdo_9" and "ftdo_0" in str(e)
    e = load_error(tmp_path, _set("smoothing", "scale", value={"ftdo_0": 0.0}))
    assert e.key == "smoothing.scale.ftdo_0" and "> 0" in str(e)
    e = load_error(tmp_path, _set("smoothing", "scale", value=0.5))
    assert e.key == "smoothing.scale"


@pytest.mark.parametrize("level", [0.0, -0.5, 1.5])
def test_cvar_level_outside_unit_interval(tmp_path, level):
    e = load_error(tmp_path, _set("objective", "cvar_level", value=level))
    assert e.key == "objective.cvar_level" and "(0, 1]" in str(e)


def test_heldout_identical_to_training(tmp_path):
    def same(table):
        table["heldout"].update(seed=0, widen=1.0)  # the training seed and ranges

    e = load_error(tmp_path, same)
    assert e.key == "scenario.0.heldout" and "different from the training" in str(e)


def test_unknown_metric_and_structure_range(tmp_path):
    e = load_error(tmp_path, _set("objective", "terms", value={"rms_err": 1.0}))
    assert e.key == "objective.terms.rms_err"
    e = load_error(tmp_path, _set("scenario", "0", "train", "sim.horizon", value=[0.1, 0.2]))
    assert e.key == "scenario.0.train.sim.horizon" and "structure" in str(e)


def test_range_on_a_missing_list_item_or_key(tmp_path):
    e = load_error(
        tmp_path, _set("scenario", "0", "train", "pitch.load_torque.sines.3.amp", value=[0, 1])
    )
    assert e.key == "pitch.load_torque.sines.3.amp" and "index" in str(e)
    e = load_error(tmp_path, _set("scenario", "0", "train", "plant.inertia_scal", value=[1, 2]))
    assert "plant.inertia_scal" in str(e) and "case2.toml" in str(e)


def test_resume_with_a_checkpoint_of_another_job(tmp_path):
    out = tmp_path / "run"
    other = tuning.load_job(job_file(tmp_path, _set("optimizer", "steps", value=9), "other.toml"))
    _checkpoint.save(out, other, "grad", {"step": 1}, theta=np.zeros(2))
    job = tuning.load_job(job_file(tmp_path, lambda t: None))
    with pytest.raises(ConfigError) as info:
        tune(job, out, resume=True, progress=False)
    assert info.value.key == "job_hash" and "checkpoint.npz" in str(info.value)
    with pytest.raises(ConfigError, match="method"):  # same job, other method
        _checkpoint.save(out, job, "cmaes", {"step": 1})
        tune(job, out, resume=True, progress=False)


def test_resume_with_a_cmaes_checkpoint_without_pycma_state(tmp_path):
    out = tmp_path / "run"
    job = tuning.load_job(job_file(tmp_path, lambda t: None))
    # the leaves of an older strategy's state tree, without the pickled pycma strategy
    old_state = {"es.0": np.zeros(2)}
    _checkpoint.save(out, job, "cmaes", {"step": 1}, best_theta=np.zeros(2), **old_state)
    with pytest.raises(ConfigError, match="'es': expected an array.*missing") as info:
        tune(job, out, method="cmaes", resume=True, progress=False)
    assert info.value.key == "es" and "checkpoint.npz" in str(info.value)


def test_resume_without_checkpoint(tmp_path):
    job = tuning.load_job(job_file(tmp_path, lambda t: None))
    with pytest.raises(ConfigError, match="checkpoint to resume"):
        tune(job, tmp_path / "empty", resume=True, progress=False)


def test_cli_reports_the_file_and_key(tmp_path, capsys):
    path = job_file(tmp_path, _set("objective", "cvar_level", value=2.0))
    assert cli.run(["tune", str(path), "--out", str(tmp_path / "o"), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "jaxlos tune: error:" in err and str(path) in err and "objective.cvar_level" in err
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize(
    "keys, value, expected",
    [
        (("gradient", "estimator"), "second", "'auto', 'first', 'zeroth', 'alpha'"),
        (("gradient", "alpha_gamma"), 0.0, "> 0"),
        (("cmaes", "gradient_every"), -1, ">= 0"),
        (("cmaes", "gradient_every"), 1.5, "integer"),
    ],
)
def test_estimator_and_gradient_injection_keys(tmp_path, keys, value, expected):
    e = load_error(tmp_path, _set(*keys, value=value))
    assert e.key == ".".join(keys) and expected in str(e), str(e)
