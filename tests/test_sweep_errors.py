"""Bad sweep specs: each a `ConfigError` naming the spec file and the key, raised before
anything compiles (the chunk compiler is replaced by one that fails the test)."""

import shutil
import textwrap

import pytest

import jaxlos
from jaxlos import ConfigError, sweep
from jaxlos.sweep import _run

CASE2 = jaxlos.shipped_configs() / "case2.toml"
HEAD = f"""
config = "{CASE2}"
controllers = ["sosmc_ftdo"]
overrides = {{ "sim.horizon" = 0.02, "metrics.steady_start" = 0.01 }}
"""


@pytest.fixture(autouse=True)
def no_compile(monkeypatch):
    def fail(*args, **kwargs):
        raise AssertionError("compiled before the error")

    monkeypatch.setattr(_run, "_compile", fail)


def run(tmp_path, body, name="bad.toml", **kwargs):
    path = tmp_path / name
    path.write_text(HEAD + textwrap.dedent(body))
    return sweep.run_sweep(path, out=tmp_path / "out", progress=False, **kwargs), path


def expect(tmp_path, body, key, words):
    with pytest.raises(ConfigError) as e:
        run(tmp_path, body)
    msg = str(e.value)
    assert str(tmp_path / "bad.toml") in msg and key in msg, msg
    for w in words:
        assert w in msg, msg
    assert not (tmp_path / "out" / "chunks").exists()
    return msg


def test_axis_key_not_in_schema(tmp_path):
    msg = expect(
        tmp_path,
        """
        [[grid]]
        key = "plant.inertia_scalee"
        values = [1.0, 2.0]
        """,
        "grid.0.key",
        ["plant.inertia_scalee", "no such key"],
    )
    assert "inertia_scale" in msg  # the known keys are listed
    expect(
        tmp_path,
        """
        [[grid]]
        key = "pitch.gains.kp"
        values = [1.0, 2.0]
        """,
        "grid.0.key",
        ["pitch.gains.kp", "a gain of this controller"],
    )
    expect(
        tmp_path,
        """
        [[grid]]
        key = "pitch.load_torque.sines.3.amp"
        values = [1.0, 2.0]
        """,
        "grid.0.key",
        ["list of 1 entries", "index 3"],
    )
    expect(
        tmp_path,
        """
        [[grid]]
        key = "name"
        values = [1.0]
        """,
        "grid.0.key",
        ["config section"],
    )


def test_empty_axis(tmp_path):
    expect(
        tmp_path,
        """
        [[grid]]
        key = "plant.inertia_scale"
        values = []
        """,
        "grid.0 (plant.inertia_scale).values",
        ["empty axis"],
    )
    expect(
        tmp_path,
        """
        [[grid]]
        key = "plant.inertia_scale"
        start = 0.5
        stop = 2.0
        num = 0
        """,
        "grid.0 (plant.inertia_scale).num",
        ["empty axis"],
    )


def test_log_axis_nonpositive_bound(tmp_path):
    expect(
        tmp_path,
        """
        [[grid]]
        key = "pitch.gains.k1"
        start = 0.0
        stop = 100.0
        num = 4
        spacing = "log"
        """,
        "grid.0 (pitch.gains.k1).start",
        ["> 0 on a log axis"],
    )


def test_unknown_distribution(tmp_path):
    expect(
        tmp_path,
        """
        [monte_carlo]
        samples = 4
        [[monte_carlo.draw]]
        key = "plant.inertia_scale"
        dist = "cauchy"
        low = 1.0
        high = 2.0
        """,
        "monte_carlo.draw.0.dist",
        ["'uniform'", "'normal'", "'log_uniform'", "cauchy"],
    )


def test_budget_too_small_for_one_variant(tmp_path):
    expect(
        tmp_path,
        """
        memory_budget_gb = 1e-9
        [[grid]]
        key = "plant.inertia_scale"
        values = [1.0, 2.0]
        """,
        "memory_budget_gb",
        ["one variant needs about"],
    )


def test_values_the_config_rejects(tmp_path):
    expect(
        tmp_path,
        """
        [[grid]]
        key = "pitch.gains.k1"
        values = [100.0, -1.0]
        """,
        "grid.0 (pitch.gains.k1)",
        ["pitch.gains.k1", "> 0"],
    )
    expect(
        tmp_path,
        """
        [monte_carlo]
        samples = 4
        [[monte_carlo.draw]]
        key = "sim.horizon"
        dist = "uniform"
        low = 0.015
        high = 0.03
        """,
        "monte_carlo.draw.0.key",
        ["[[grid]] axis"],
    )


def test_resume_on_another_specs_output(tmp_path):
    made = tmp_path / "out"
    made.mkdir()
    (made / "sweep.json").write_text('{"spec_hash": "0123abcd", "spec": "other.toml"}')
    (made / "results.csv").write_text("variant\n")
    with pytest.raises(ConfigError) as e:
        run(
            tmp_path,
            """
            [[grid]]
            key = "plant.inertia_scale"
            values = [1.0, 2.0]
            """,
            resume=True,
        )
    msg = str(e.value)
    assert "--resume" in msg and "different sweep spec" in msg and "other.toml" in msg, msg
    shutil.rmtree(made)


def test_resume_in_a_folder_not_made_by_sweep(tmp_path):
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "notes.txt").write_text("mine")
    with pytest.raises(ConfigError, match="has no sweep.json"):
        run(
            tmp_path,
            """
            [[grid]]
            key = "plant.inertia_scale"
            values = [1.0, 2.0]
            """,
            resume=True,
        )


def test_spec_keys_checked(tmp_path):
    expect(
        tmp_path,
        """
        colour = "red"
        """,
        "colour",
        ["no such key"],
    )
    with pytest.raises(ConfigError, match="controllers"):
        sweep.spec_from_dict(dict(config=str(CASE2), controllers=["lqr"]))
    with pytest.raises(ConfigError, match="x"):
        sweep.spec_from_dict(dict(config=str(CASE2), plot=dict(x="plant.inertia_scale")))
    with pytest.raises(ConfigError, match="horizon"):
        jaxlos.load_batch(CASE2, {"sim.horizon": [0.1, 0.2]})
