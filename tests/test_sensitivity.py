"""jaxlos sensitivity: PID on the linear one-axis plant against its closed-form
sensitivities, zeros where the metric cannot depend on a parameter, refusals before
compiling, the forward pass against central differences on Case 1, the command's files.

Compiles are shared: each fixture runs one shape of batch, and later calls of that shape
(other values, another aggregate, the command) reuse it."""

import json

import numpy as np
import pytest

import jaxlos
from jaxlos import ConfigError
from jaxlos import _sensitivity as sens
from jaxlos.cli import run as cli_run

KP, KI, AMP, FREQ = 6.0, 300.0, 0.1, 4.0
PID = {
    "sim": {"mode": "pitch", "horizon": 1.0},
    "metrics": {"steady_start": 0.5},  # two whole periods of the 4 Hz load in the window
    "pitch": {"controller": "pid", "gains": {"kp": KP, "ki": KI, "kd": 0.0},
              "reference_deg_s": {"const": 0.0},
              "load_torque": {"sines": [{"amp": AMP, "freq_hz": FREQ}]}},
}  # fmt: skip
# J_K: in pitch mode the yaw motion is prescribed, and the pitch row of the dynamics
# holds no yaw-gimbal inertia: the metric cannot depend on it.
PID_KEYS = ["pitch.gains.kp", "pitch.gains.ki", "plant.inertia_scale",
            "pitch.load_torque.sines.0.amp", "plant.J_K_nominal.1.1"]  # fmt: skip
SCALES = [0.8, 1.0, 1.25]  # inertia_scale of the variant set


def analytic(scale=1.0):
    """Steady RMS rate error (deg/s) and d ln RMS / d ln p of the continuous loop
    ``J dw/dt = Kt iq - B w - d``, ``iq = kp e + ki int e``, ``e = -w``, under the load
    ``d = A sin(wt)``: ``|E| = A w / |D|``, ``D = Kt ki - J w^2 + j w (B + Kt kp)``, so
    ``d ln RMS / d ln p = -Re(p dD/dp / D)`` (1 for the amplitude)."""
    p = jaxlos.params_from_dict(PID)
    J = scale * float(p.plant.J_A_nominal[1, 1])
    m = p.pitch.motor
    Kt, B = 1.5 * float(m.n_p) * float(m.phi), float(p.pitch.friction)
    w = 2 * np.pi * FREQ
    D = Kt * KI - J * w**2 + 1j * w * (B + Kt * KP)
    rms = np.degrees(AMP * w / abs(D) / np.sqrt(2))
    s = {"pitch.gains.kp": -np.real(KP * 1j * w * Kt / D), "pitch.gains.ki": -np.real(KI * Kt / D),
         "plant.inertia_scale": -np.real(-J * w**2 / D), "pitch.load_torque.sines.0.amp": 1.0,
         "plant.J_K_nominal.1.1": 0.0}  # fmt: skip
    return rms, np.array([s[k] for k in PID_KEYS])


@pytest.fixture(scope="module")
def pid_set():
    return sens.sensitivity(PID, metrics="rms_error_deg_s", keys=PID_KEYS, step=0.02,
                            variants={"plant.inertia_scale": SCALES})  # fmt: skip


def test_pid_matches_the_closed_form(pid_set):
    """Each variant's forward-mode and exact-model sensitivities within 0.01 of the
    continuous loop's (the 10 kHz sampling and the current loop's lag are far faster
    than the 4 Hz load), and its RMS within 0.3%."""
    for v, scale in enumerate(SCALES):
        _, expected = analytic(scale)
        np.testing.assert_allclose(pid_set.each_forward[v, :, 0], expected, atol=1e-2)
        np.testing.assert_allclose(pid_set.each_fd[v, :, 0], expected, atol=1e-2)
    rms = np.array([analytic(s)[0] for s in SCALES])
    np.testing.assert_allclose(pid_set.value[0], rms.mean(), rtol=3e-3)


def test_robust_aggregates_match_the_closed_form(pid_set):
    """The mean's sensitivity is the RMS-weighted mean of the variants' own; CVaR at
    1/3 of three variants is the worst variant's."""
    rms = np.array([analytic(s)[0] for s in SCALES])
    each = np.array([analytic(s)[1] for s in SCALES])
    expected = (rms[:, None] * each).sum(0) / rms.sum()
    np.testing.assert_allclose(pid_set.forward[:, 0], expected, atol=1e-2)
    np.testing.assert_allclose(pid_set.fd[:, 0], expected, atol=1e-2)
    worst = sens.sensitivity(PID, metrics="rms_error_deg_s", keys=PID_KEYS, step=0.02,
                             variants={"plant.inertia_scale": SCALES}, aggregate="cvar",
                             cvar_level=1 / 3)  # fmt: skip
    k = int(np.argmax(rms))
    np.testing.assert_allclose(worst.forward[:, 0], each[k], atol=1e-2)
    np.testing.assert_allclose(worst.value[0], rms[k], rtol=3e-3)


def test_a_parameter_the_metric_cannot_depend_on_gives_zero(pid_set):
    i = pid_set.keys.index("plant.J_K_nominal.1.1")
    assert np.all(pid_set.forward[i] == 0.0) and np.all(pid_set.fd[i] == 0.0)
    assert not pid_set.disagree[i].any()


def test_zero_valued_parameters_are_left_out():
    plan = sens.prepare(PID, keys=["pitch.gains.kd", "pitch.gains.kp"])
    assert [p.key for p in plan.parameters] == ["pitch.gains.kp"]
    assert "pitch.gains.kd" in plan.skipped


def test_the_parameters_of_case1():
    """About 40, from every group, with the simulated axis' gains and not the other's."""
    table = jaxlos.read_toml(jaxlos.shipped_configs() / "case1.toml")
    params = [p for p in sens.scenario_parameters(table) if p.value != 0.0]
    keys = {p.key for p in params}
    assert 35 <= len(params) <= 45
    assert {"pitch.gains.k1", "pitch.current_gains.k2", "motor.Rs", "plant.dJ_A.0.1",
            "base.r_deg_s.sines.0.phase_deg", "noise.gyro_std_deg_s",
            "yaw.prescribed_rate_deg_s.steps.0.amp"} <= keys  # fmt: skip
    assert not any(k.startswith("yaw.gains") for k in keys)
    assert {p.group for p in params} == {"plant", "motor", "gains", "disturbance", "reference",
                                         "noise"}  # fmt: skip


@pytest.fixture
def no_compile(monkeypatch):
    """Compiling fails the test: bad input is refused before."""

    def refuse(*args, **kwargs):
        raise AssertionError("compiled before the input was checked")

    monkeypatch.setattr(sens, "_compiled", refuse)
    monkeypatch.setattr(sens, "simulate_batch", refuse)


@pytest.mark.parametrize(
    "kwargs, named",
    [
        (dict(keys=["pitch.gains.k9"]), "pitch.gains.k9"),
        (dict(keys=["sim.horizon"]), "sim.horizon"),
        (dict(keys=["yaw.gains.k1"]), "yaw.gains.k1"),  # not simulated in pitch mode
        (dict(keys=["pitch.gains[0]"]), "pitch.gains[0]"),
        (dict(metrics=["rms_err"]), "rms_err"),
        (dict(metrics=["yaw.rms_error_deg_s"]), "yaw.rms_error_deg_s"),
        (dict(metrics=["diverged"]), "diverged"),
        (dict(overrides={"pitch.controller": "pid"}, metrics=["dhat_rms_error"]), "observer"),
        (dict(aggregate="max"), "aggregate"),
        (dict(step=0.0), "step"),
        (dict(variants={"sim.horizon": [1.0, 2.0]}), "sim.horizon"),
        (dict(variants={"pitch.gains.k1": [1.0, 2.0], "motor.Rs": [1.0]}), "one length"),
    ],
)
def test_bad_input_is_refused_before_compiling(no_compile, kwargs, named):
    with pytest.raises(ConfigError, match=None) as e:
        sens.sensitivity(jaxlos.shipped_configs() / "case1.toml", **kwargs)
    assert named in str(e.value) and "case1.toml" in str(e.value)


def test_the_command_refuses_a_bad_key_before_compiling(no_compile, tmp_path, capsys):
    out = tmp_path / "out"
    code = cli_run(["sensitivity", "case1.toml", "--keys", "motor.Rs,pitch.gains.kk",
                    "--out", str(out)])  # fmt: skip
    assert code == 2
    assert "pitch.gains.kk" in capsys.readouterr().err
    assert not out.exists()  # refused before the folder was claimed


def test_the_command_writes_its_tables_and_plot(pid_set, tmp_path, capsys):
    """The point PID through the command: the files, and their numbers the closed form's."""
    config = tmp_path / "pid.toml"
    import tomli_w

    config.write_bytes(tomli_w.dumps(PID).encode())
    out = tmp_path / "out"
    argv = ["sensitivity", str(config), "--keys", ",".join(PID_KEYS), "--metrics",
            "rms_error_deg_s", "--step", "0.02", "--out", str(out)]  # fmt: skip
    assert cli_run(argv) == 0
    printed = capsys.readouterr().out
    assert "pitch.gains.kp" in printed and "wrote" in printed
    names = {p.name for p in out.iterdir()}
    assert {"sensitivity.md", "sensitivity.csv", "sensitivity.json", "tornado.png"} <= names
    assert (out / "tornado.png").stat().st_size > 10_000
    data = json.loads((out / "sensitivity.json").read_text())
    got = {row["key"]: row["pitch.rms_error_deg_s.forward"] for row in data["rows"]}
    _, expected = analytic()
    np.testing.assert_allclose([got[k] for k in PID_KEYS], expected, atol=1e-2)
    assert data["rows"][0]["key"] == "pitch.load_torque.sines.0.amp"  # ranked: |1| first
    csv_rows = (out / "sensitivity.csv").read_text().splitlines()
    assert len(csv_rows) == 1 + len(PID_KEYS) and csv_rows[0].startswith("rank,key,value")
    assert cli_run(argv) == 2  # the folder holds files: not without --overwrite
    assert "--overwrite" in capsys.readouterr().err


@pytest.fixture(scope="module")
def case1():
    return sens.sensitivity(jaxlos.shipped_configs() / "case1.toml",
                            overrides={"sim.horizon": 1.0})  # fmt: skip


def test_case1_forward_agrees_with_the_exact_model_at_the_top(case1):
    """For the LOS jitter and the chattering, the five parameters with the largest
    forward-mode sensitivity agree with the exact model's central differences in sign
    and within a factor of 2. (The RMS rate error is not held to it: the smoothing at
    the site RMS moves it by -25%, and with it its sensitivities; docs/model.md.)"""
    assert len(case1.parameters) >= 35
    for metric in ("pitch.los_jitter_urad", "pitch.chattering"):
        j = case1.metrics.index(metric)
        top = np.argsort(-np.abs(case1.forward[:, j]))[:5]
        assert not case1.disagree[top, j].any(), [case1.keys[i] for i in top]
        assert np.all(np.abs(case1.forward[top, j]) > 0.3)


def test_case1_forward_is_the_derivative_of_the_smoothed_model(case1, x64):
    """Central differences of the smoothed model itself (same widths) match the forward
    pass within 1% (+0.01): the pass differentiates the model it claims to. The yaw
    slew's start at t0 = 1 s, the horizon's end, is the one exception: moved earlier
    it enters the window, which no derivative at t0 sees."""
    smooth = sens.sensitivity(jaxlos.shipped_configs() / "case1.toml",
                              overrides={"sim.horizon": 1.0}, widths=case1.widths[0],
                              check="smoothed", step=0.01)  # fmt: skip
    assert smooth.keys == case1.keys
    t0 = smooth.keys.index("yaw.prescribed_rate_deg_s.steps.0.t0")
    rest = [i for i in range(len(smooth.keys)) if i != t0]
    # the same pass again (its directions from loads at another step): float32 rounds
    np.testing.assert_allclose(smooth.forward, case1.forward, rtol=1e-9 if x64 else 1e-4,
                               atol=1e-12 if x64 else 1e-6)  # fmt: skip
    np.testing.assert_allclose(smooth.fd[rest], smooth.forward[rest], rtol=1e-2, atol=1e-2)
    assert np.all(smooth.forward[t0] == 0.0) and smooth.disagree[t0].any()
