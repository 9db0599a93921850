"""Config loading: the paper's cases load as the paper states them, and every bad input
gets one `ConfigError` naming the file, the key and what was expected, raised before
anything is compiled."""

import math
import warnings
from pathlib import Path

import numpy as np
import pytest
import tomli_w

import jaxlos
from jaxlos import _signals

CONFIGS = jaxlos.shipped_configs()
CASE1, CASE2 = CONFIGS / "case1.toml", CONFIGS / "case2.toml"
DEG = math.pi / 180


def _value(sig, t):
    return float(_signals.value(sig, np.float64(t)))


# --- the paper's cases -------------------------------------------------------------------


def test_case1_is_the_paper_case1():
    p = jaxlos.load_config(CASE1)
    J_AN = np.diag([0.0835, 0.125035, 0.0835])
    dJ_A = np.array(
        [[0.0148, -0.0329, -0.0468], [-0.0329, 0.0245, 0.0375], [-0.0468, 0.0375, 0.0185]]
    )
    np.testing.assert_allclose(np.asarray(p.plant.J_A_nominal), J_AN)
    np.testing.assert_allclose(np.asarray(p.plant.J_A), J_AN + dJ_A)
    assert p.sim.mode == "pitch" and p.axes == ("pitch",)
    assert p.pitch.controller == "sosmc_ftdo"
    for t in (0.0, 0.13, 0.4, 1.7):  # Omega_B = [0, 25 sin 2 pi t, 25 cos 2 pi t] deg/s
        assert _value(p.base.p, t) == pytest.approx(0.0, abs=1e-12)
        assert _value(p.base.q, t) == pytest.approx(25 * DEG * math.sin(2 * math.pi * t))
        assert _value(p.base.r, t) == pytest.approx(25 * DEG * math.cos(2 * math.pi * t))
    # yaw at 15 deg/s from t = 1 s (ramped over 10 ms), pitch reference 60 deg/s, d_N
    assert _value(p.yaw.prescribed_rate, 0.99) == 0.0
    assert _value(p.yaw.prescribed_rate, 1.011) == pytest.approx(15 * DEG)
    assert _value(p.pitch.reference, 0.3) == pytest.approx(60 * DEG)
    assert _value(p.pitch.load, 0.7) == pytest.approx(0.25)
    # 20 kHz current loop, 10 kHz rate loop, 2 s
    assert float(p.sim.dt) == pytest.approx(5e-5)
    assert (p.sim.n_current, p.sim.n_rate) == (2, 20000)


def test_case2_is_the_paper_case2():
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a real rigid body: no inertia warning
        p = jaxlos.load_config(CASE2)
    for t in (0.0, 0.25, 0.5, 1.3):  # d_e = 0.35 sin(pi t) + 0.1 + d_N, d_N = 0.25
        assert _value(p.pitch.load, t) == pytest.approx(0.35 * math.sin(math.pi * t) + 0.35)
        for c in "pqr":
            assert _value(getattr(p.base, c), t) == 0.0
        assert _value(p.yaw.prescribed_rate, t) == 0.0
    np.testing.assert_allclose(np.asarray(p.plant.J_A), np.diag([0.0835, 0.125035, 0.0835]))


def test_table_I_and_motor_defaults():
    p = jaxlos.load_config(CASE2)
    m = p.pitch.motor
    values = {k: float(getattr(m, k)) for k in ("Rs", "L", "n_p", "phi", "Udc", "iq_max")}
    assert values == dict(Rs=1.52, L=0.004, n_p=4.0, phi=0.0931, Udc=200.0, iq_max=5.0)
    assert float(p.pitch.friction) == pytest.approx(7.403e-5)
    table_I = {
        "pid": dict(kp=120.0, ki=4.5, kd=0.0),
        "smc": dict(L=120.0, eta=1.5, epsilon=0.1),
        "ftc": dict(k1=120.0, k2=10.0),
        "sosmc_ftdo": dict(k1=120.0, k2=2.5, L=15.0, lambda0=2.0, lambda1=1.5, lambda2=1.1),
    }
    for name, gains in table_I.items():
        q = jaxlos.load_config(CASE2, {"pitch.controller": name})
        assert q.pitch.controller == name
        assert {k: float(v) for k, v in vars(q.pitch.gains).items()} == gains
    assert (float(p.pitch.current_gains.k1), float(p.pitch.current_gains.k2)) == (3000.0, 4.4e6)


def test_overrides_and_per_variant_arrays():
    p = jaxlos.load_config(
        CASE2, {"pitch.gains.k1": 150.0, "sim": {"horizon": 0.6}, "noise.gyro_std_deg_s": 0.0}
    )
    assert float(p.pitch.gains.k1) == 150.0
    assert p.sim.n_rate == 6000 and not p.sim.gyro_noise
    table = jaxlos.merge(
        jaxlos.read_toml(CASE2), {"pitch.gains.k1": np.array([100.0, 200.0, 300.0])}
    )
    many = jaxlos.params_from_dict(table, CASE2)
    b = jaxlos.batch(many, 3, reference=jaxlos.load_config(CASE2))
    np.testing.assert_array_equal(b.pitch.gains.k1, [100.0, 200.0, 300.0])
    assert np.shape(b.plant.J_A_nominal) == (3, 3, 3)


# --- bad input ---------------------------------------------------------------------------


@pytest.fixture
def expect_error(tmp_path, compile_log):
    """Write TOML text to a file, load it, and check the one ConfigError it must give."""

    def check(text, key, expected, *, overrides=None, name="scenario.toml"):
        path = tmp_path / name
        path.write_text(text)
        with pytest.raises(jaxlos.ConfigError) as info:
            jaxlos.load_config(path, overrides)
        err = info.value
        msg = str(err)
        assert str(path) in msg, msg
        assert f"'{key}'" in msg and err.key == key, msg
        assert expected in msg, msg
        assert len(compile_log) == 0, compile_log.names()  # nothing compiled
        return msg

    return check


UNKNOWN = [
    ("[sim]\nhorizn = 1.0\n", "sim.horizn", "no such key"),
    ("[pich]\ncontroller = 'pid'\n", "pich", "no such key"),
    ("[pitch.gains]\nkp = 1.0\n", "pitch.gains.kp", "a gain of this controller"),
    ("[base]\nq_deg_s = { sines = [{ amp = 1, freq_hz = 1, phase = 0 }] }\n",
     "base.q_deg_s.sines.0.phase", "no such key"),
    ("[motor]\nKt = 0.5\n", "motor.Kt", "no such key"),
]  # fmt: skip


@pytest.mark.parametrize("text, key, expected", UNKNOWN)
def test_unknown_key(expect_error, text, key, expected):
    msg = expect_error(text, key, expected)
    assert "known keys" in msg or "gain of this controller: k1" in msg


WRONG_TYPE = [
    ('[sim]\nhorizon = "long"\n', "sim.horizon", "a number"),
    ("[sim]\nmode = 'three_axis'\n", "sim.mode", "one of 'pitch', 'two_axis'"),
    ("[pitch]\ncontroller = 'lqr'\n", "pitch.controller",
     "one of 'pid', 'smc', 'ftc', 'sosmc_ftdo'"),
    ("[sim]\nanti_windup = 1\n", "sim.anti_windup", "true or false"),
    ("[sim]\nsubsteps = 1.5\n", "sim.substeps", "an integer"),
    ("[sim]\nseed = 'abc'\n", "sim.seed", "an integer"),
    ("[noise]\ngyro_std_deg_s = true\n", "noise.gyro_std_deg_s", "a number"),
    ("[sim]\nhorizon = inf\n", "sim.horizon", "a finite number"),
    ("[plant]\nJ_A_nominal = [[1, 2], [3, 4]]\n", "plant.J_A_nominal", "a 3x3 array"),
    ("[pitch]\nload_torque = { steps = { amp = 1 } }\n", "pitch.load_torque.steps",
     "a list of tables"),
    ("[pitch]\nload_torque = 0.3\n", "pitch.load_torque", "a table"),
    ("sim = 3\n", "sim", "a table"),
    ("[motor]\nvoltage_limit = 'square'\n", "motor.voltage_limit", "one of 'circular', 'per_axis'"),
]  # fmt: skip


@pytest.mark.parametrize("text, key, expected", WRONG_TYPE)
def test_wrong_type(expect_error, text, key, expected):
    expect_error(text, key, expected)


MISSING = [
    ("[pitch]\nload_torque = { steps = [{ t0 = 0.5 }] }\n", "pitch.load_torque.steps.0.amp"),
    ("[base]\nq_deg_s = { sines = [{ amp = 25.0 }] }\n", "base.q_deg_s.sines.0.freq_hz"),
    ("[yaw]\nprescribed_rate_deg_s = { steps = [{ amp = 15.0 }, { t0 = 2.0 }] }\n",
     "yaw.prescribed_rate_deg_s.steps.1.amp"),
]  # fmt: skip


@pytest.mark.parametrize("text, key", MISSING)
def test_missing_required_value(expect_error, text, key):
    expect_error(text, key, "a value (required)")


NOT_POSITIVE = [
    ("[pitch.gains]\nk1 = -1.0\n", "pitch.gains.k1", "a number > 0"),
    ("[pitch.gains]\nL = 0\n", "pitch.gains.L", "a number > 0"),
    ("[pitch]\ncontroller = 'pid'\ngains = { kd = -0.1 }\n", "pitch.gains.kd", "a number >= 0"),
    ("[pitch]\ncontroller = 'smc'\ngains = { epsilon = 0.0 }\n", "pitch.gains.epsilon",
     "a number > 0"),
    ("[yaw]\ncontroller = 'ftc'\ngains = { k2 = -10 }\n", "yaw.gains.k2", "a number > 0"),
    ("[pitch.current_gains]\nk2 = 0\n", "pitch.current_gains.k2", "a number > 0"),
    ("[motor]\nRs = 0.0\n", "motor.Rs", "a number > 0"),
    ("[pitch]\nfriction = -1e-4\n", "pitch.friction", "a number >= 0"),
    ("[noise]\ngyro_std_deg_s = -0.01\n", "noise.gyro_std_deg_s", "a number >= 0"),
    ("[plant]\ninertia_scale = 0\n", "plant.inertia_scale", "a number > 0"),
]  # fmt: skip


@pytest.mark.parametrize("text, key, expected", NOT_POSITIVE)
def test_negative_or_zero_gain(expect_error, text, key, expected):
    expect_error(text, key, expected)


def test_zero_derivative_gain_is_allowed():
    table = {"pitch": {"controller": "pid", "gains": {"kd": 0.0}}}
    assert float(jaxlos.params_from_dict(table).pitch.gains.kd) == 0.0


INERTIA = [
    ("[plant]\nJ_A_nominal = [[0.1, 0.01, 0], [0.02, 0.1, 0], [0, 0, 0.1]]\n",
     "plant.J_A_nominal", "a symmetric inertia matrix"),
    ("[plant]\nJ_K_nominal = [[0.1, 0.2, 0], [0.2, 0.1, 0], [0, 0, 0.1]]\n",
     "plant.J_K_nominal", "a positive definite inertia matrix"),
    ("[plant]\ndJ_A = [[0, 0, 0], [0, -0.2, 0], [0, 0, 0]]\n", "plant.dJ_A",
     "a positive definite inertia matrix"),
    ("[plant]\ndJ_K = [[0, 0.01, 0], [0, 0, 0], [0, 0, 0]]\n", "plant.dJ_K",
     "a symmetric inertia matrix"),
]  # fmt: skip


@pytest.mark.parametrize("text, key, expected", INERTIA)
def test_inertia_not_symmetric_positive_definite(expect_error, text, key, expected):
    expect_error(text, key, expected)


def test_case1_inertia_is_a_documented_acceptance_not_a_warning(tmp_path, compile_log):
    """The paper's J_AN + dJ_A is positive definite but no rigid body: the shipped Case 1
    accepts it in its config (a decision documented in docs/model.md) and loads without a
    warning; a config of one's own with the same inertia and no such key gets a warning
    naming the file and the key, and what to set; both load the same inertia."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        shipped = jaxlos.load_config(CASE1)
    table = jaxlos.read_toml(CASE1)
    assert table["plant"].pop("accept_non_rigid_inertia") is True
    own = tmp_path / "my_case1.toml"
    own.write_text(tomli_w.dumps(table))
    with pytest.warns(UserWarning) as record:
        p = jaxlos.load_config(own)
    msgs = [str(w.message) for w in record]
    assert any(
        str(own) in m and "'plant.dJ_A'" in m and "triangle inequality" in m
        and "plant.accept_non_rigid_inertia = true" in m for m in msgs
    ), msgs  # fmt: skip
    eig = np.linalg.eigvalsh(np.asarray(p.plant.J_A))
    assert eig[0] > 0 and eig[0] + eig[1] < eig[2]  # what the warning says is true
    np.testing.assert_array_equal(np.asarray(shipped.plant.J_A), np.asarray(p.plant.J_A))
    assert len(compile_log) == 0


def test_default_tuning_job_prepares_without_a_warning():
    """The main job's preparation (its scenarios' configs, Case 1 among them, drawn and
    loaded) warns of nothing: a shipped config's decisions are in the docs, not warnings."""
    from jaxlos import tuning

    job = tuning.load_job(tuning.DEFAULT_JOB)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        tuning.prepare(job)


SAMPLING = [
    ("[sim]\ncurrent_loop_hz = 20000\nrate_loop_hz = 3000\n", "sim.rate_loop_hz",
     "a whole multiple of the current-loop period"),
    ("[sim]\ncurrent_loop_hz = 10000\nrate_loop_hz = 20000\n", "sim.rate_loop_hz",
     "a whole multiple of the current-loop period"),
    ("[sim]\nhorizon = 5e-5\n", "sim.horizon", "at least one rate-loop period (0.0001 s)"),
    ("[sim]\nhorizon = 0.0\n", "sim.horizon", "a number > 0"),
    ("[sim]\nhorizon = 1.0\n[metrics]\nsteady_start = 1.0\n", "metrics.steady_start",
     "a time before the horizon"),
    ("[sim]\nrate_loop_hz = -5\n", "sim.rate_loop_hz", "a number > 0"),
]  # fmt: skip


@pytest.mark.parametrize("text, key, expected", SAMPLING)
def test_sample_periods_and_horizon(expect_error, text, key, expected):
    expect_error(text, key, expected)


def test_not_toml(expect_error):
    expect_error("this is = = not toml\n[sim\n", "<file>", "valid TOML")


def test_not_text(tmp_path, compile_log):
    path = tmp_path / "binary.toml"
    path.write_bytes(b"\xff\xfe\x00\x81 = 3\n")
    with pytest.raises(jaxlos.ConfigError) as info:
        jaxlos.load_config(path)
    assert str(path) in str(info.value) and "'<file>'" in str(info.value)
    assert len(compile_log) == 0


def test_missing_file_and_directory(tmp_path, compile_log):
    missing = tmp_path / "nope.toml"
    with pytest.raises(jaxlos.ConfigError, match="an existing TOML file") as info:
        jaxlos.load_config(missing)
    assert str(missing) in str(info.value) and info.value.key == "<file>"
    with pytest.raises(jaxlos.ConfigError, match="a readable TOML file") as info:
        jaxlos.load_config(tmp_path)
    assert str(tmp_path) in str(info.value)
    assert len(compile_log) == 0


def test_bad_override_names_the_file_and_key(compile_log):
    with pytest.raises(jaxlos.ConfigError) as info:
        jaxlos.load_config(CASE2, {"pitch.gains.k1": -5.0})
    msg = str(info.value)
    assert str(CASE2) in msg and "'pitch.gains.k1'" in msg and "a number > 0" in msg
    with pytest.raises(jaxlos.ConfigError, match="no such key"):
        jaxlos.load_config(CASE2, {"sim.horzon": 1.0})
    assert len(compile_log) == 0


def test_one_bad_variant_in_an_array_is_reported():
    table = jaxlos.merge(jaxlos.read_toml(CASE2), {"pitch.gains.k2": np.array([2.5, -1.0, 3.0])})
    with pytest.raises(jaxlos.ConfigError) as info:
        jaxlos.params_from_dict(table, "sweep.toml")
    msg = str(info.value)
    assert "sweep.toml" in msg and "'pitch.gains.k2'" in msg and "a number > 0" in msg


def test_commands_find_a_shipped_config_by_its_name(tmp_path, monkeypatch):
    """From any folder, a shipped config's bare name reaches it; a file of that name in
    the folder wins; an unknown name stays as given (its reader reports it missing)."""
    monkeypatch.chdir(tmp_path)
    assert jaxlos.find_config("sweep_load.toml") == jaxlos.shipped_configs() / "sweep_load.toml"
    (tmp_path / "case2.toml").write_text("[sim]\nhorizon = 0.1\n")
    assert jaxlos.find_config("case2.toml") == Path("case2.toml")
    assert jaxlos.find_config("nope.toml") == Path("nope.toml")


@pytest.mark.parametrize(
    "value", [0, -1, 3, 2**53, 2**53 + 1, 2**70, 0.5, -0.0, 1e-308, 1e308, math.nan, math.inf,
              -math.inf, 7.0, -2.5],
)  # fmt: skip
def test_one_python_number_is_checked_as_numpy_checks_it(value):
    """A plain int or float takes a short path past numpy: the same value or the same
    refusal as the value given as a numpy scalar, under every check."""
    from jaxlos.internal import ConfigReader

    def outcome(v, **checks):
        try:
            x = ConfigReader("f.toml", {"k": v}).number("k", **checks)
            return "nan" if math.isnan(x) else x.item()
        except jaxlos.ConfigError as e:
            return e.expected

    for checks in ({}, {"positive": True}, {"nonnegative": True}, {"integer": True}):
        assert outcome(value, **checks) == outcome(np.float64(value), **checks), checks
