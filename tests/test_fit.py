"""`jaxlos fit`: the log format, the refusals of bad logs before compiling, and the fit
validated on logs made by `jaxlos simulate --log` with known true values (recovery,
honest standard errors over noise seeds, a product flagged as not identifiable)."""

import math

import numpy as np
import pytest

import jaxlos
from jaxlos import cli, commands
from jaxlos.fit import _log, _run

CONFIG = jaxlos.shipped_configs() / "calibration.toml"
HW_CONFIG = jaxlos.shipped_configs() / "calibration_hardware.toml"
FRICTION = 7.403e-5
HORIZON = 0.5  # s: short logs keep the suite affordable (5000 samples)
SEEDS = 20

# True values a log is made with (the config's value for a fitted key not named), and
# the keys fitted from the config's (nominal) values.
CASES = {
    "paper_model": (
        CONFIG, {"plant.inertia_scale": 1.2, "pitch.friction": 3 * FRICTION},
        ["plant.inertia_scale=0.5:2", "pitch.friction=1e-5:1e-2",
         "pitch.load_torque.const=0:1:lin"],
    ),
    # Coulomb friction with stiction, the two-mass resonance, the FOG model and the
    # current sensor's noise all on: the measured current is replayed with the Kalman
    # gain of its noise (docs/logs.md).
    "hardware": (
        HW_CONFIG,
        {"plant.inertia_scale": 1.2, "pitch.friction.viscous": 3 * FRICTION,
         "pitch.friction.coulomb": 0.0875, "pitch.resonance.stiffness": 0.8 * 9564.0,
         "pitch.resonance.damping": 1.5 * 0.3653},
        ["plant.inertia_scale=0.5:2", "pitch.friction.viscous=0:1e-2:lin",
         "pitch.friction.coulomb=0.01:0.1", "pitch.load_torque.const=0:1:lin",
         "pitch.resonance.stiffness=1000:50000", "pitch.resonance.damping=0.01:10"],
    ),
}  # fmt: skip
_LOGS = {}


def _simulate_log(tmp, config, truth, seed, suffix=".csv", extra=()):
    path = tmp / f"log_{seed}{suffix}"
    sets = [f"{k}={v!r}" for k, v in truth.items()]
    sets += [f"sim.seed={seed}", f"sim.horizon={HORIZON}", "metrics.steady_start=0.1"]
    argv = ["simulate", str(config), "--out", str(tmp / f"sim_{seed}"), "--log", str(path),
            *extra]  # fmt: skip
    for s in sets:
        argv += ["--set", s]
    assert cli.run(argv) == 0
    return path


def _batch_logs(tmp, config, truth, seeds):
    """The logs `_simulate_log` writes for ``seeds``, from one batched run of them all
    (each seed its own closed-loop run), written by the command's own log writer."""
    import jax

    overrides = {**truth, "sim.horizon": HORIZON, "metrics.steady_start": 0.1}
    params = jaxlos.load_batch(config, {"sim.seed": np.asarray(seeds)}, overrides)
    traces = commands._traces(jaxlos.simulate_batch(params, trace_every=1))
    paths = []
    for i, seed in enumerate(seeds):
        one, run = jax.tree_util.tree_map(lambda x, i=i: x[i], (params, traces))
        paths.append(tmp / f"log_{seed}.csv")
        commands.write_run_log(paths[-1], one, run, one.axes[-1])
    return paths


def _case_logs(name, tmp_path_factory):
    """Logs of case ``name`` over ``SEEDS`` noise seeds (made once per module)."""
    if name not in _LOGS:
        config, truth, _ = CASES[name]
        tmp = tmp_path_factory.mktemp(f"fitlogs_{name}")
        _LOGS[name] = _batch_logs(tmp, config, truth, list(range(SEEDS)))
    return _LOGS[name]


def test_batched_logs_are_the_commands_logs(paper, tmp_path):
    """The cases' logs, made in one batched run, are what `simulate --log` writes for
    each seed (checked on one)."""
    _, truth, _, logs = paper
    mine, theirs = _log.read_log(logs[3]), _log.read_log(_simulate_log(tmp_path, CONFIG, truth, 3))
    assert mine.axis == theirs.axis and list(mine.columns) == list(theirs.columns)
    import jax

    rtol, atol = (1e-9, 1e-12) if jax.config.jax_enable_x64 else (1e-4, 1e-6)
    for k, v in theirs.columns.items():
        np.testing.assert_allclose(mine.columns[k], v, rtol=rtol, atol=atol, err_msg=k)


@pytest.fixture(scope="module", params=[
    "paper_model", pytest.param("hardware", marks=pytest.mark.slow)])  # fmt: skip
def case(request, tmp_path_factory):
    config, truth, specs = CASES[request.param]
    return config, truth, specs, _case_logs(request.param, tmp_path_factory)


@pytest.fixture(scope="module")
def paper(tmp_path_factory):
    config, truth, specs = CASES["paper_model"]
    return config, truth, specs, _case_logs("paper_model", tmp_path_factory)


def _setup(log, specs, config=CONFIG, **kw):
    from jaxlos.fit._params import parse_param

    overrides = {"sim.horizon": HORIZON, "metrics.steady_start": 0.1}
    return _run.prepare(log, config, [parse_param(s) for s in specs], overrides=overrides,
                        window_s=0.25, **kw)  # fmt: skip


def _truth(setup, truth):
    """Each fitted key's true value: the case's, else the config's (the start)."""
    return np.array([truth.get(p.key, p.init) for p in setup.problem.fitted])


@pytest.fixture(scope="module")
def seed_fits(case):
    """All seeds' fits from the nominal values in one vmapped call: per seed the fitted
    values, standard errors and undetermined groups; and the true values."""
    config, truth, specs, logs = case
    setups = [_setup(log, specs, config, n_starts=1) for log in logs]
    keys = [p.key for p in setups[0].problem.fitted]
    return keys, _run.run_logs(setups), _truth(setups[0], truth)


def test_fit_recovers_truth(seed_fits):
    """From nominal, every fitted value within 5% of its truth or within 2 standard
    errors (seed 0), every seed converged, nothing flagged undetermined."""
    keys, fits, true = seed_fits
    values, se, undetermined, _ = fits[0]
    assert all(f[3] for f in fits)
    assert undetermined == []
    for k, key in enumerate(keys):
        err = abs(values[k] - true[k])
        assert err <= 0.05 * abs(true[k]) or err <= 2 * se[k], (key, values[k], true[k], se[k])


def test_standard_errors_honest(seed_fits):
    """Over the noise seeds about 95% of the 2-sigma intervals cover the truth, and the
    standardized errors' mean square is near 1 (neither too wide nor too narrow)."""
    keys, fits, true = seed_fits
    z = np.array([(v - true) / se for v, se, _, _ in fits])
    covered = np.mean(np.abs(z) <= 2)
    print(f"2-sigma coverage {covered:.3f} of {z.size}; mean z^2 {np.mean(z**2):.3f}; "
          f"per key {np.mean(np.abs(z) <= 2, axis=0)}")  # fmt: skip
    # 60 intervals: 95% +- 2.8% (one binomial sd); 85% is 3.5 sd below; 120: 88% is 3.5 sd
    assert covered >= (0.85 if z.size <= 60 else 0.88), (covered, z)
    assert 0.4 < np.mean(z**2) < 2.0, np.mean(z**2)


def test_product_flagged_not_identifiable(paper):
    """n_p and phi enter the replayed mechanics only as the torque constant 1.5 n_p phi:
    fitted together they are named as one undetermined group, and the others not."""
    _, _, _, logs = paper
    setup = _setup(logs[0], ["plant.inertia_scale=0.5:2", "motor.phi=0.02:0.5",
                             "motor.n_p=1:10"], n_starts=1)  # fmt: skip
    r = _run.run(setup)
    assert r.undetermined == [["motor.phi", "motor.n_p"]]
    assert np.isnan(r.se[1]) and np.isnan(r.se[2])
    # their product is still fitted: the torque constant over the inertia
    kt = r.values[1] * r.values[2] / r.values[0]
    assert kt == pytest.approx(0.0931 * 4.0 / 1.2, rel=0.01)


@pytest.mark.slow
def test_command_writes_report_and_a_config_simulate_takes(paper, tmp_path):
    """`jaxlos fit` end to end: report.md/json, traces.png, fitted.toml that `simulate`
    loads with the fitted values, tune.toml that `jaxlos tune` parses."""
    _, _, specs, logs = paper
    out = tmp_path / "fit"
    argv = ["fit", str(logs[1]), str(CONFIG), "--out", str(out), "--starts", "2",
            "--set", f"sim.horizon={HORIZON}", "--set", "metrics.steady_start=0.1",
            "--window-s", "0.25"]  # fmt: skip
    for s in specs:
        argv += ["--param", s]
    assert cli.run(argv) == 0
    import json

    d = json.loads((out / "report.json").read_text())
    assert {p["key"] for p in d["params"]} == {s.split("=")[0] for s in specs}
    assert (out / "traces.png").stat().st_size > 10000
    assert "| plant.inertia_scale |" in (out / "report.md").read_text()
    # a value whose std. error is over half of it is named as such, and only that one
    from jaxlos.fit import _report

    d["params"][0] = {**d["params"][0], "rel_se": 2.0, "at_bound": False, "determined": True}
    rows = [r for r in _report.markdown(d).splitlines() if r.startswith("| pitch.")
            or r.startswith("| plant.")]  # fmt: skip
    assert ["poorly determined" in r for r in rows] == [True] + [False] * (len(rows) - 1)
    fitted = jaxlos.load_config(out / "fitted.toml")
    value = {p["key"]: p["value"] for p in d["params"]}
    assert float(fitted.plant.inertia_scale) == pytest.approx(value["plant.inertia_scale"])
    assert float(fitted.pitch.friction) == pytest.approx(value["pitch.friction"])
    from jaxlos.tuning._job import load_job

    job = load_job(out / "tune.toml")
    assert job.scenarios[0].config == out / "fitted.toml"
    # the existing folder is refused without --overwrite
    assert cli.run(argv) == 2


# --- the log format and its refusals -------------------------------------------------


def _good_columns(n=2000, dt=1e-4):
    t = np.arange(n) * dt
    ref = 30 * np.sin(2 * np.pi * t) + 10 * np.sin(2 * np.pi * 3.7 * t)
    return {"t": t, "rate_ref_deg_s": ref, "gyro_deg_s": ref + 0.01, "iq_a": 1 + 0 * t,
            "base_p_deg_s": 0 * t, "base_q_deg_s": 0 * t, "base_r_deg_s": 0 * t}  # fmt: skip


def _bad(case_name):
    c = _good_columns()
    if case_name == "rate":
        c["t"] = c["t"] * 1.5
    elif case_name == "monotonic":
        c["t"][[100, 101]] = c["t"][[101, 100]]
    elif case_name == "uniform":
        c["t"][500:] += 3e-5
    elif case_name == "nan":
        c["iq_a"][700] = math.nan
    elif case_name == "missing":
        del c["iq_a"]
    elif case_name == "gyro_rad":
        c["gyro_deg_s"] = c["gyro_deg_s"] / _log.DEG
    elif case_name == "ref_rad":
        c["rate_ref_deg_s"] = c["rate_ref_deg_s"] / _log.DEG
    elif case_name == "unknown":
        c["gyro_rad_s"] = c["gyro_deg_s"]
    return c


@pytest.mark.parametrize("suffix", [".csv", ".npz"])
@pytest.mark.parametrize(
    "case_name, column",
    [("rate", "t"), ("monotonic", "t"), ("uniform", "t"), ("nan", "iq_a"),
     ("missing", "iq_a"), ("gyro_rad", "gyro_deg_s"), ("ref_rad", "rate_ref_deg_s"),
     ("unknown", "gyro_rad_s")],
)  # fmt: skip
def test_bad_log_refused_naming_the_column(tmp_path, capsys, compile_log, case_name, column,
                                           suffix):  # fmt: skip
    path = tmp_path / f"bad{suffix}"
    _log.write_log(path, _bad(case_name), "pitch")
    rc = cli.run(["fit", str(path), str(CONFIG), "--param", "plant.inertia_scale=0.5:2",
                  "--out", str(tmp_path / "out")])  # fmt: skip
    err = capsys.readouterr().err
    assert rc == 2
    assert f"key '{column}'" in err and str(path) in err, err
    assert len(compile_log) == 0, compile_log.names()
    assert not (tmp_path / "out").exists()


def test_good_log_accepted_and_round_trips(tmp_path):
    c = _good_columns()
    for suffix in (".csv", ".npz"):
        _log.write_log(tmp_path / f"log{suffix}", c, "pitch")
        log = _log.read_log(tmp_path / f"log{suffix}")
        assert log.axis == "pitch" and log.dt == pytest.approx(1e-4)
        for k, v in c.items():
            np.testing.assert_allclose(log.columns[k], v, rtol=1e-11, atol=1e-14)
    setup = _setup(tmp_path / "log.csv", ["plant.inertia_scale=0.5:2"], n_starts=4)
    assert setup.problem.n_windows == 1 and len(setup.starts) == 4


@pytest.mark.parametrize(
    "param, key",
    [("sim.horizon=0.1:1", "sim.horizon"), ("pitch.controller=1:2", "pitch.controller"),
     ("plant.inertia_scale=2:5", "plant.inertia_scale"), ("plant.nope=1:2", "nope"),
     ("plant.inertia_scale=1", "plant.inertia_scale=1")],
)  # fmt: skip
def test_bad_param_refused(tmp_path, capsys, compile_log, param, key):
    _log.write_log(tmp_path / "log.csv", _good_columns(), "pitch")
    rc = cli.run(["fit", str(tmp_path / "log.csv"), str(CONFIG), "--param", param,
                  "--out", str(tmp_path / "out")])  # fmt: skip
    assert rc == 2
    assert key in capsys.readouterr().err
    assert len(compile_log) == 0


def test_simulate_log_refuses_before_compiling(tmp_path, capsys, compile_log):
    rc = cli.run(["simulate", str(CONFIG), "--controller", "all", "--log",
                  str(tmp_path / "x.csv"), "--out", str(tmp_path / "o")])  # fmt: skip
    assert rc == 2 and "one controller" in capsys.readouterr().err
    rc = cli.run(["simulate", str(CONFIG), "--log", str(tmp_path / "x.txt"),
                  "--out", str(tmp_path / "o")])  # fmt: skip
    assert rc == 2 and ".csv or .npz" in capsys.readouterr().err
    assert len(compile_log) == 0


def test_decimated_log_matches_the_full_rate_one(paper, tmp_path):
    """`simulate --log-every 4` keeps every 4th sample of the full-rate log of the same
    run, and the fit then takes 4 RK4 steps per log sample (the same compiled simulate
    as the case's logs: only the seed differs)."""
    _, truth, _, logs = paper
    path = tmp_path / "dec.npz"
    argv = ["simulate", str(CONFIG), "--out", str(tmp_path / "sim"), "--log", str(path),
            "--log-every", "4", "--set", f"sim.horizon={HORIZON}",
            "--set", "metrics.steady_start=0.1", "--set", "sim.seed=0"]  # fmt: skip
    for k, v in truth.items():
        argv += ["--set", f"{k}={v!r}"]
    assert cli.run(argv) == 0
    full, dec = _log.read_log(logs[0]), _log.read_log(path)
    assert dec.dt == pytest.approx(4e-4)
    for k, v in full.columns.items():
        np.testing.assert_allclose(dec.columns[k], v[::4], rtol=1e-10, atol=1e-12)
    setup = _setup(path, ["plant.inertia_scale=0.5:2"])
    assert setup.problem.data.substeps == 4 and len(setup.problem.data.t) == len(full) // 4


@pytest.fixture(scope="module")
def two_axis(tmp_path_factory):
    """A two-axis identification config (both axes able to track calibration.toml's two
    sines, base still) and a log of each axis from a run where only that axis moves (the
    other's sines at 0: its loop holds its joint still), one compiled loop for both."""
    import tomli_w

    from jaxlos import _config

    tmp = tmp_path_factory.mktemp("two_axis")
    table = _config.read_toml(CONFIG)
    table["name"] = "calibration_two_axis"
    table["sim"]["mode"] = "two_axis"
    ref = table["pitch"]["reference_deg_s"]
    table["yaw"] = dict(controller="sosmc_ftdo", reference_deg_s=ref, load_torque={"const": 0.2})
    config = tmp / "two_axis.toml"
    config.write_text(tomli_w.dumps(table))
    truth = {"plant.inertia_scale": 1.2, "yaw.friction": 3 * FRICTION,
             "pitch.friction": 3 * FRICTION}  # fmt: skip
    logs = {}
    for axis, other in (("yaw", "pitch"), ("pitch", "yaw")):
        still = [a for i in (0, 1) for a in ("--set", f"{other}.reference_deg_s.sines.{i}.amp=0")]
        out = tmp / axis
        out.mkdir()
        log = _simulate_log(out, config, truth, 0, extra=["--log-axis", axis, *still])
        # the axis left for the command line to name
        text = log.read_text().splitlines()
        log.write_text("\n".join(line for line in text if not line.startswith("#")) + "\n")
        logs[axis] = log
    return config, truth, logs


@pytest.mark.parametrize("axis", ["yaw", "pitch"])
def test_one_axis_of_a_two_axis_config_fitted_with_the_other_held(two_axis, axis):
    """Each axis' log of a two-axis run fitted on that axis alone, the other joint held:
    inertia, the axis' friction and load recovered; the axis named on the command line
    (the CSV names none)."""
    config, truth, logs = two_axis
    with pytest.raises(_run._config.ConfigError, match="axis"):
        _setup(logs[axis], ["plant.inertia_scale=0.5:2"], config)
    specs = ["plant.inertia_scale=0.5:2", f"{axis}.friction=1e-5:1e-2",
             f"{axis}.load_torque.const=0:1:lin"]  # fmt: skip
    setup = _setup(logs[axis], specs, config, axis=axis)
    r = _run.run(setup)
    true = _truth(setup, truth)
    assert r.undetermined == []
    for k, p in enumerate(setup.problem.fitted):
        err = abs(r.values[k] - true[k])
        assert err <= 0.05 * true[k] or err <= 2 * r.se[k], (p.key, r.values[k], true[k], r.se[k])
    assert r.rms_fit < 0.02  # the gyro noise (0.01 deg/s) and no model error beyond it


def test_voltage_replay_fits_resistance_and_inductance(tmp_path):
    """`--replay voltage`: the logged dq voltages drive motor and mechanics, the gyro and
    the (noisy) measured currents are matched, so Rs, L and phi are fitted beside the
    mechanics; the weighted residual's s is the noise's 1."""
    truth = {"plant.inertia_scale": 1.2, "motor.Rs": 1.7, "motor.L": 0.0045}
    noise = "pitch.current_sensor.noise_std=0.01"
    log = _simulate_log(tmp_path, CONFIG, truth, 0, extra=["--set", noise])
    out = tmp_path / "fit"
    argv = ["fit", str(log), str(CONFIG), "--replay", "voltage", "--out", str(out),
            "--set", f"sim.horizon={HORIZON}", "--set", "metrics.steady_start=0.1",
            "--set", noise, "--window-s", "0.25"]  # fmt: skip
    for s in ["plant.inertia_scale=0.5:2", "pitch.load_torque.const=0:1:lin",
              "motor.Rs=0.5:5", "motor.L=0.001:0.02", "motor.phi=0.02:0.5"]:  # fmt: skip
        argv += ["--param", s]
    assert cli.run(argv) == 0
    import json

    d = json.loads((out / "report.json").read_text())
    assert d["undetermined"] == [] and d["replayed_current"] == "voltage"
    true = dict(truth, **{"pitch.load_torque.const": 0.35, "motor.phi": 0.0931})
    for p in d["params"]:
        err = abs(p["value"] - true[p["key"]])
        assert err <= 0.05 * true[p["key"]] or err <= 2 * p["se"], p
        assert err <= 3 * p["se"], p  # the errors' size is what the standard errors say
    assert 0.9 < d["residual_sigma_deg_s"] < 1.1
    # the voltage replay holds a voltage over one current-loop period: a decimated log or
    # one without noise figures is refused, naming the column
    with pytest.raises(_run._config.ConfigError, match="iq_a"):
        _setup(log, ["motor.Rs=0.5:5"], current="voltage")


@pytest.mark.slow
def test_log_holds_the_current_sensors_reading(tmp_path_factory):
    """`simulate --log` writes the current as the config's sensor reports it (12-bit
    quantized, noisy), as a drive logs it, and the voltages the loop applied."""
    log = _log.read_log(_case_logs("hardware", tmp_path_factory)[0])
    iq, lsb = log.columns["iq_a"], 0.0049
    np.testing.assert_allclose(iq / lsb, np.round(iq / lsb), atol=1e-6)
    uq = log.columns["uq_v"]
    assert np.ptp(uq) > 1.0 and np.all(np.abs(uq) <= 200 / np.sqrt(3) + 1e-9)  # Udc / sqrt 3
