"""`jaxlos fit`: the log format, the refusals of bad logs before compiling, and the fit
validated on logs made by `jaxlos simulate --log` with known true values (recovery,
honest standard errors over noise seeds, a product flagged as not identifiable)."""

import math

import numpy as np
import pytest

import jaxlos
from jaxlos import cli
from jaxlos.fit import _log, _problem, _run

CONFIG = jaxlos.shipped_configs() / "calibration.toml"
FRICTION = 7.403e-5
HORIZON = 0.5  # s: short logs keep the suite affordable (5000 samples)
SEEDS = 20

# True values a log is made with, and the keys fitted from the config's (nominal) values.
# The hardware effects' keys (Coulomb / Stribeck friction, resonance stiffness and
# damping, current-sensor noise) join this list as cases of their own once they exist.
CASES = [
    pytest.param(
        ({"plant.inertia_scale": 1.2, "pitch.friction": 3 * FRICTION},
         ["plant.inertia_scale=0.5:2", "pitch.friction=1e-5:1e-2",
          "pitch.load_torque.const=0:1:lin"]),
        id="paper_model",
    ),  # fmt: skip
]


def _simulate_log(tmp, truth, seed, suffix=".csv"):
    path = tmp / f"log_{seed}{suffix}"
    sets = [f"{k}={v!r}" for k, v in truth.items()]
    sets += [f"sim.seed={seed}", f"sim.horizon={HORIZON}", "metrics.steady_start=0.1"]
    argv = ["simulate", str(CONFIG), "--out", str(tmp / f"sim_{seed}"), "--log", str(path)]
    for s in sets:
        argv += ["--set", s]
    assert cli.run(argv) == 0
    return path


@pytest.fixture(scope="module", params=CASES)
def case(request, tmp_path_factory):
    """Logs of one case over ``SEEDS`` gyro-noise seeds, each its own closed-loop run."""
    truth, specs = request.param
    tmp = tmp_path_factory.mktemp("fitlogs")
    logs = [_simulate_log(tmp, truth, seed) for seed in range(SEEDS)]
    return truth, specs, logs, tmp


def _setup(log, specs, **kw):
    from jaxlos.fit._params import parse_param

    overrides = {"sim.horizon": HORIZON, "metrics.steady_start": 0.1}
    return _run.prepare(log, CONFIG, [parse_param(s) for s in specs], overrides=overrides,
                        window_s=0.25, **kw)  # fmt: skip


@pytest.fixture(scope="module")
def seed_fits(case):
    """All seeds' fits from the nominal values in one vmapped call: per seed the fitted
    values, standard errors and undetermined groups."""
    truth, specs, logs, _ = case
    setups = [_setup(log, specs, n_starts=1) for log in logs]
    prob = setups[0].problem
    arrays = [s.problem.arrays() for s in setups]
    batch = {k: np.stack([a[k] for a in arrays]) for k in arrays[0]}
    starts = np.stack([s.starts[0] for s in setups])
    y, r, steps, ok, jac = (np.asarray(a) for a in _problem.solve(prob, starts, logs=batch))
    out = []
    for i in range(len(logs)):
        values = np.asarray(prob.split(y[i])[0])
        se, _, undetermined, _ = _run.errors(prob, jac[i], r[i], values)
        out.append((values, se, undetermined, bool(ok[i])))
    return [p.key for p in prob.fitted], out


def test_fit_recovers_truth(case, seed_fits):
    """From nominal, every fitted value within 5% of its truth or within 2 standard
    errors (seed 0), every seed converged, nothing flagged undetermined."""
    truth, _, _, _ = case
    keys, fits = seed_fits
    values, se, undetermined, _ = fits[0]
    assert all(f[3] for f in fits)
    assert undetermined == []
    nominal = {"plant.inertia_scale": 1.0, "pitch.friction": FRICTION,
               "pitch.load_torque.const": 0.35}  # fmt: skip
    for k, key in enumerate(keys):
        true = truth.get(key, nominal.get(key))
        err = abs(values[k] - true)
        assert err <= 0.05 * abs(true) or err <= 2 * se[k], (key, values[k], true, se[k])


def test_standard_errors_honest(case, seed_fits):
    """Over the noise seeds about 95% of the 2-sigma intervals cover the truth, and the
    standardized errors' mean square is near 1 (neither too wide nor too narrow)."""
    truth, _, _, _ = case
    keys, fits = seed_fits
    nominal = {"pitch.load_torque.const": 0.35}
    z = np.array([
        [(v[k] - truth.get(key, nominal.get(key))) / se[k] for k, key in enumerate(keys)]
        for v, se, _, _ in fits
    ])  # fmt: skip
    covered = np.mean(np.abs(z) <= 2)
    print(f"2-sigma coverage {covered:.3f} of {z.size}; mean z^2 {np.mean(z**2):.3f}; "
          f"per key {np.mean(np.abs(z) <= 2, axis=0)}")  # fmt: skip
    # 60 intervals: 95% +- 2.8% (one binomial sd); 85% is 3.5 sd below
    assert covered >= 0.85, (covered, z)
    assert 0.4 < np.mean(z**2) < 2.0, np.mean(z**2)


def test_product_flagged_not_identifiable(case):
    """n_p and phi enter the replayed mechanics only as the torque constant 1.5 n_p phi:
    fitted together they are named as one undetermined group, and the others not."""
    _, _, logs, _ = case
    setup = _setup(logs[0], ["plant.inertia_scale=0.5:2", "motor.phi=0.02:0.5",
                             "motor.n_p=1:10"], n_starts=1)  # fmt: skip
    r = _run.run(setup)
    assert r.undetermined == [["motor.phi", "motor.n_p"]]
    assert np.isnan(r.se[1]) and np.isnan(r.se[2])
    # their product is still fitted: the torque constant over the inertia
    kt = r.values[1] * r.values[2] / r.values[0]
    assert kt == pytest.approx(0.0931 * 4.0 / 1.2, rel=0.01)


@pytest.mark.slow
def test_command_writes_report_and_a_config_simulate_takes(case, tmp_path):
    """`jaxlos fit` end to end: report.md/json, traces.png, fitted.toml that `simulate`
    loads with the fitted values, tune.toml that `jaxlos tune` parses."""
    _, specs, logs, _ = case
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


def test_decimated_log_matches_the_full_rate_one(case, tmp_path):
    """`simulate --log-every 4` keeps every 4th sample of the full-rate log of the same
    run, and the fit then takes 4 RK4 steps per log sample (the same compiled simulate
    as the case's logs: only the seed differs)."""
    truth, _, logs, _ = case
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
