"""Gain keys that name their axis ("yaw.k1", "pitch.current_gains.k1", [gains.yaw]): read,
refused when wrong before compiling, and applied to the axis they name."""

import copy

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import tomli_w
from _tuning_job import JOB

from jaxlos import ConfigError, tuning

TWO_AXIS = {"config": "two_axis.toml", "train": {"plant.inertia_scale": [0.9, 1.1]}}
BOUNDS = {"lower": 2.0, "upper": 2000.0}
CURRENT = {"lower": 300.0, "upper": 30000.0}


def job_file(tmp_path, gains, current=None, scenario=TWO_AXIS):
    table = copy.deepcopy(JOB)
    table["gains"] = gains
    if current is not None:
        table["current_gains"] = current
    table["scenario"] = [scenario]
    path = tmp_path / "job.toml"
    path.write_text(tomli_w.dumps(table))
    return path


def test_dotted_keys_and_nested_tables_read_alike(tmp_path):
    dotted = {"k1": BOUNDS, "yaw.k1": BOUNDS, "yaw.current_gains.k1": CURRENT}
    nested = {"k1": BOUNDS, "yaw": {"k1": BOUNDS, "current_gains": {"k1": CURRENT}}}
    a = tuning.load_job(job_file(tmp_path, dotted))
    b = tuning.load_job(job_file(tmp_path, nested))
    assert a.gains == b.gains
    assert a.gain_names == ("k1", "yaw.k1", "yaw.current_gains.k1")
    assert a.tuned_axes == ("pitch", "yaw")
    assert [g.axis for g in a.gains] == [None, "yaw", "yaw"]
    assert a.gains[2].init == 3000.0  # the STW default


def test_default_job_keeps_its_names(tmp_path):
    job = tuning.load_job(job_file(tmp_path, {"k1": BOUNDS}, {"k1": CURRENT},
                                   scenario=JOB["scenario"][0]))  # fmt: skip
    assert job.gain_names == ("k1", "current.k1") and job.tuned_axes == ("pitch",)


@pytest.mark.parametrize(
    "gains, key, words",
    [
        ({"yaw.kp": BOUNDS}, "gains.yaw.kp", "a gain of sosmc_ftdo"),
        ({"yaw.current_gains.k3": BOUNDS}, "gains.yaw.current_gains.k3", "STW"),
        ({"roll.k1": BOUNDS}, "gains.roll.k1", '"pitch.k1"'),
        ({"k1": BOUNDS, "pitch.k1": BOUNDS}, "gains.pitch.k1", "also gains.k1"),
        ({"yaw.k1": BOUNDS, "yaw": {"k1": BOUNDS}}, "gains.yaw.k1", "each gain once"),
        ({"yaw.k1": {"lower": 5.0, "upper": 1.0}}, "gains.yaw.k1.lower", "lower < upper"),
    ],
)
def test_bad_axis_gain_key(tmp_path, gains, key, words):
    with pytest.raises(ConfigError) as info:
        tuning.load_job(job_file(tmp_path, gains))
    assert info.value.key == key and words in str(info.value), str(info.value)


def test_current_gain_twice(tmp_path):
    gains = {"k1": BOUNDS, "pitch.current_gains.k1": CURRENT}
    with pytest.raises(ConfigError) as info:
        tuning.load_job(job_file(tmp_path, gains, {"k1": CURRENT}))
    assert info.value.key == "current_gains.k1" and "also gains.pitch.current_gains.k1" in str(
        info.value)  # fmt: skip


def test_yaw_gain_in_a_pitch_only_scenario(tmp_path):
    job = tuning.load_job(job_file(tmp_path, {"k1": BOUNDS, "yaw.k1": BOUNDS},
                                   scenario=JOB["scenario"][0]))  # fmt: skip
    with pytest.raises(ConfigError) as info:
        tuning.prepare(job)
    assert info.value.key == "gains.yaw.k1" and "mode 'pitch'" in str(info.value)


def test_apply_sets_the_named_axis_only(tmp_path):
    gains = {"k1": BOUNDS, "yaw.k1": BOUNDS, "yaw.current_gains.k1": CURRENT}
    job = tuning.load_job(job_file(tmp_path, gains))
    problem = tuning.prepare(job)
    params = problem.train.groups[0].params
    p1 = jax.tree_util.tree_map(lambda x: x[0], params)  # the batch's first variant
    tuned = problem.tuned
    theta = jnp.log(jnp.asarray([10.0, 20.0, 400.0], p1.sim.dt.dtype))
    p = tuned.apply(p1, theta)
    assert float(p.pitch.gains.k1) == pytest.approx(10.0)
    assert float(p.yaw.gains.k1) == pytest.approx(20.0)
    assert float(p.yaw.current_gains.k1) == pytest.approx(400.0)
    assert float(p.pitch.current_gains.k1) == float(p1.pitch.current_gains.k1)  # untouched
    assert float(p.yaw.gains.L) == float(p1.yaw.gains.L)
    # mirrored onto yaw: the pitch gains, unless yaw has its own
    only_pitch = tuning.TunedGains("pitch", job.gains[:1]).mirrored(("pitch", "yaw"))
    q = only_pitch.apply(p1, theta[:1])
    assert float(q.yaw.gains.k1) == pytest.approx(10.0) == float(q.pitch.gains.k1)
    assert tuned.mirrored(("pitch", "yaw")).mirror == ()
    np.testing.assert_allclose(tuned.from_theta(np.asarray(theta)), [10.0, 20.0, 400.0])


def test_shipped_two_axis_job_tunes_sixteen_gains():
    job = tuning.load_job(tuning.DEFAULT_JOB.parent / "tune_two_axis.toml")
    assert len(job.gains) == 16 and job.tuned_axes == ("pitch", "yaw")
    assert job.gradient.mode == "reverse"
    for axis in ("pitch", "yaw"):
        for name in ("k1", "k2", "L", "lambda0", "lambda1", "lambda2"):
            assert f"{axis}.{name}" in job.gain_names
        for name in ("k1", "k2"):
            assert f"{axis}.current_gains.{name}" in job.gain_names
