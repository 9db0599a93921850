"""jaxlos freqresp: the measured first harmonic against the analytic closed loop of the
linear model, linearity against amplitude, refusals before compiling, the files."""

import json

import numpy as np
import pytest

import jaxlos
from jaxlos import freqresp
from jaxlos.cli import run as cli_run

LINEAR = """
name = "linear"
[sim]
mode = "pitch"
horizon = 1.0
delay_samples = {delay}
[pitch]
controller = "{controller}"
reference_deg_s = {{ const = 0.0 }}
"""
FREQS = [2.0, 20.0, 100.0, 300.0]  # Hz; the match is held up to 300 Hz
FAST = dict(settle_s=0.05, measure_s=0.05)


def _config(tmp_path, controller="pid", delay=0):
    path = tmp_path / f"linear_{controller}_{delay}.toml"
    path.write_text(LINEAR.format(controller=controller, delay=delay))
    return path


def _analytic_tracking(params, freqs):
    """w / w_ref of the sampled loop, independently: the rate plant b/(s+a) discretized
    exactly under the zero-order hold, PID with its integral including the current
    sample and a backward-difference derivative, and the computation delay in samples."""
    J = float(params.plant.J_A_nominal[1, 1])
    m = params.pitch.motor
    a = float(params.pitch.friction) / J
    b = 1.5 * float(m.n_p) * float(m.phi) / J
    g = params.pitch.gains
    kp, ki, kd = float(g.kp), float(g.ki), float(g.kd)
    Ts = float(params.sim.rate_period)
    z = np.exp(2j * np.pi * np.asarray(freqs) * Ts)
    pole = np.exp(-a * Ts)
    plant = (b / a) * (1 - pole) / (z - pole) * z ** -int(params.sim.delay)
    pid = kp + ki * Ts * z / (z - 1) + kd * (1 - 1 / z) / Ts
    return pid * plant / (1 + pid * plant)


@pytest.mark.parametrize("delay", [0, 1])
def test_pid_matches_the_analytic_closed_loop(tmp_path, delay):
    """PID at 0.5 deg/s (no saturation; the STW current loop far faster): within 0.5 dB
    and 5 deg of the z-domain closed loop up to 300 Hz (0.3 of the Nyquist's 0.2 x 5 kHz
    limit is 1 kHz; the current loop's lag grows with frequency beyond)."""
    path = _config(tmp_path, delay=delay)
    r = freqresp.run_freqresp(path, input="reference", controllers=["pid"], freqs=FREQS,
                              amps=[0.5], **FAST)  # fmt: skip
    T = _analytic_tracking(jaxlos.load_config(path), FREQS)
    gain_db, phase = r.table["gain_db"], r.table["phase_deg"]
    want_db = 20 * np.log10(np.abs(T))
    want_phase = np.rad2deg(np.unwrap(np.angle(T)))
    np.testing.assert_allclose(gain_db, want_db, atol=0.5)
    np.testing.assert_allclose(phase, want_phase, atol=5.0)
    assert want_db[-1] < -5 and want_phase[-1] < -60  # far from a trivial T = 1
    # S = 1 - T from the same fit
    np.testing.assert_allclose(r.table["sensitivity_db"], 20 * np.log10(np.abs(1 - T)), atol=0.5)
    assert not r.table["diverged"].any() and np.all(r.table["saturated_fraction"] == 0)


def test_linear_loop_keeps_its_gain_over_amplitude_and_sosmc_does_not(tmp_path):
    """Load-torque sines of 0.01 and 0.1 N m at 5 and 20 Hz: PID on the linear plant
    gives the same rate error per N m (within 0.01 dB); SOSMC+FTDO, whose |s|^(1/2) and
    sign terms and observer act differently on small and large errors, does not (> 1 dB
    apart)."""
    spreads = {}
    for controller in ("pid", "sosmc_ftdo"):
        r = freqresp.run_freqresp(_config(tmp_path, controller), input="load",
                                  controllers=[controller], freqs=[5.0, 20.0],
                                  amps=[0.01, 0.1], **FAST)  # fmt: skip
        g = r.table["gain_db"].reshape(2, 2)  # amplitude x frequency
        spreads[controller] = np.max(np.abs(g[0] - g[1]))
    assert spreads["pid"] < 0.01, spreads
    assert spreads["sosmc_ftdo"] > 1.0, spreads


@pytest.mark.parametrize(
    "kwargs, key",
    [
        (dict(freqs=[10.0, 1500.0]), "--freqs"),  # above 0.2 x 5 kHz
        (dict(freqs="10:1:5"), "--freqs"),
        (dict(amps=[]), "--amps"),
        (dict(amps="0.5,-1"), "--amps"),
        (dict(axis="yaw"), "--axis"),  # pitch mode: the yaw motion is prescribed
        (dict(input="load", base_axis="q"), "--base-axis"),
        (dict(input="sideways"), "--input"),
        (dict(controllers=["lqr"]), "--controller"),
    ],
)
def test_bad_input_is_refused_before_compiling(tmp_path, kwargs, key, compile_log):
    with pytest.raises(jaxlos.ConfigError) as e:
        freqresp.plan(_config(tmp_path), **kwargs)
    assert e.value.key == key
    assert len(compile_log) == 0


def test_command_writes_tables_and_plots(tmp_path, capsys):
    out = tmp_path / "fr"
    argv = [
        "freqresp",
        str(_config(tmp_path)),
        "--input",
        "reference",
        "--freqs",
        "50,200",
        "--amps",
        "0.5",
        "--settle-s",
        "0.02",
        "--measure-s",
        "0.02",
        "--out",
        str(out),
    ]
    assert cli_run(argv) == 0
    names = {p.name for p in out.iterdir()}
    assert {"freqresp.csv", "freqresp.json", "freqresp.md", "bode_reference.png",
            "bode_reference_amp0.png"} <= names  # fmt: skip
    data = json.loads((out / "freqresp.json").read_text())
    assert data["summary"]["f_max_hz"] == pytest.approx(1000.0)
    assert np.isfinite(data["derived"][0]["peak_sensitivity_db"])
    assert cli_run(argv) == 2  # an existing --out is not overwritten
    assert "--overwrite" in capsys.readouterr().err
    assert cli_run(["freqresp", str(_config(tmp_path)), "--freqs", "2000", "--out",
                    str(tmp_path / "x")]) == 2  # fmt: skip
    assert "--freqs" in capsys.readouterr().err
