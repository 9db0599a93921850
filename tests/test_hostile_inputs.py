"""Hostile inputs, round two: each refused with one line naming the file, key or option
and what was expected (exit status 2), before anything compiles; a legal but suspicious
input warned about; the public Python functions checking their arguments as the config
loader does; a multi-process sweep whose peer never starts stopping in bounded time."""

import json
import os
import subprocess
import sys
import threading
import time

import jax
import numpy as np
import pytest
from _cli_checks import one_line_error as _err

import jaxlos
from jaxlos import _io, cli, commands
from jaxlos.sweep import _processes
from jaxlos.sweep._spec import spec_from_dict

CASE2 = jaxlos.shipped_configs() / "case2.toml"
SHORT = {"sim.horizon": 0.01, "metrics.steady_start": 0.005}
MAIN = "import sys; from jaxlos.cli import main; sys.exit(main())"  # `jaxlos ARGS`






@pytest.fixture(scope="module")
def short_params():
    return jaxlos.load_config(CASE2, SHORT)


# -- files nested thousands deep ------------------------------------------------------


@pytest.mark.parametrize(
    "text",
    ["x = " + "{a = " * 3000 + "1" + "}" * 3000,  # the parser itself would recurse
     "[" + ".".join(["a"] * 3000) + "]\nx = 1",  # parsed, but copying it would
     "x = " + "[" * 100 + "]" * 100],
)  # fmt: skip
def test_deeply_nested_toml_refused(text, tmp_path, capsys, no_simulate):
    deep = tmp_path / "deep.toml"
    deep.write_text(text)
    rc = cli.run(["simulate", str(deep), "--out", str(tmp_path / "o")])
    err = _err(capsys)
    assert rc == 2 and "deep.toml" in err and "nested at most 64" in err, err
    assert len(err) < 400


def test_deeply_nested_set_and_dict_refused(tmp_path, capsys, no_simulate):
    value = "{a = " * 3000 + "1" + "}" * 3000
    rc = cli.run(["simulate", str(CASE2), "--set", f"pitch.gains={value}",
                  "--out", str(tmp_path / "o")])  # fmt: skip
    assert rc == 2 and "pitch.gains" in _err(capsys)
    node = {}
    table = {"sim": node}
    for _ in range(3000):
        node["a"] = node = {}
    with pytest.raises(jaxlos.ConfigError, match="nested at most"):
        jaxlos.params_from_dict(table)
    with pytest.raises(jaxlos.ConfigError, match="nested at most"):
        jaxlos.merge({}, table)
    with pytest.raises(jaxlos.ConfigError, match="nested at most"):
        spec_from_dict({"config": table})


def test_a_deep_or_huge_job_value_gets_a_short_error():
    from _tuning_job import JOB
    from jaxlos.tuning import parse_job

    tiny = jaxlos.shipped_configs() / "tiny.toml"
    value = 1.0
    for i in range(5000):
        value = {"a": value} if i % 2 else [value]
    for key in ("name", "description"):
        with pytest.raises(jaxlos.ConfigError, match=rf"key '{key}\.a.*': expected TOML"):
            parse_job({**JOB, key: value}, tiny)
        with pytest.raises(jaxlos.ConfigError, match=f"key '{key}': expected a string") as e:
            parse_job({**JOB, key: list(range(100000))}, tiny)
        assert len(str(e.value)) < 1000


# -- sizes: frequency grids, reproduce, every controller ------------------------------


def test_freqresp_grid_size_refused(tmp_path, capsys):
    rc = cli.run(["freqresp", "case1.toml", "--freqs", "1:100:1e12", "--out",
                  str(tmp_path / "o")])  # fmt: skip
    err = _err(capsys)
    assert rc == 2 and "--freqs" in err and "at most 1e+08 frequencies" in err, err
    assert not (tmp_path / "o").exists()


def test_freqresp_variant_count_asks_for_allow_large(tmp_path, capsys):
    amps = ",".join(str(a) for a in range(1, 35))  # 3e6 x 34 > 1e8 variants
    rc = cli.run(["freqresp", "case1.toml", "--freqs", "0.1:1000:3000000", "--amps", amps,
                  "--out", str(tmp_path / "o")])  # fmt: skip
    err = _err(capsys)
    assert rc == 2 and "variants (frequencies x amplitudes" in err and "--allow-large" in err


def test_reproduce_long_horizon_refused(tmp_path, capsys, no_simulate):
    rc = cli.run(["reproduce", "--set", "sim.horizon=1e6", "--out", str(tmp_path / "o")])
    err = _err(capsys)
    assert rc == 2 and "sim.horizon" in err and "--allow-large" in err and "case1" in err, err
    assert not (tmp_path / "o").exists()


def test_simulate_every_controller_counts_all_their_traces(tmp_path, capsys, no_simulate):
    out = str(tmp_path / "o")
    rc = cli.run(["simulate", "case1.toml", "--controller", "all", "--set",
                  "sim.horizon=4000", "--out", out])  # fmt: skip
    err = _err(capsys)
    n = len(jaxlos.controllers.CONTROLLERS)
    assert rc == 2 and f"GB of traces ({n} controller(s)" in err and "--allow-large" in err
    # one controller's traces alone fit
    params = commands.load_controllers(CASE2, ["pid"], {"sim.horizon": 4000})
    jaxlos._sizes.check_simulate(params, CASE2)


def test_substeps_size_names_substeps(tmp_path, capsys, no_simulate):
    rc = cli.run(["simulate", str(CASE2), "--set", "sim.substeps=1000000000",
                  "--out", str(tmp_path / "o")])  # fmt: skip
    err = _err(capsys)
    assert rc == 2 and "key 'sim.substeps'" in err and "change 'sim.substeps'" in err, err
    rc = cli.run(["simulate", str(CASE2), "--set", "sim.horizon=1e9",
                  "--out", str(tmp_path / "o")])  # fmt: skip
    assert rc == 2 and "change 'sim.horizon'" in _err(capsys)


# -- reproduce: keys it sets itself, its --out lock ------------------------------------


@pytest.mark.parametrize("key", ["pitch.controller", "yaw.controller"])
def test_reproduce_refuses_keys_it_overrides(key, tmp_path, capsys, no_simulate):
    rc = cli.run(["reproduce", "--set", f"{key}=pid", "--out", str(tmp_path / "o")])
    err = _err(capsys)
    assert rc == 2 and f"key '{key}'" in err and "four controllers" in err, err


def test_reproduce_takes_the_out_lock(tmp_path, capsys, no_simulate):
    out = tmp_path / "o"
    with _io.claim_out_dir(out):
        rc = cli.run(["reproduce", "--set", "sim.horizon=0.02", "--set",
                      "metrics.steady_start=0.01", "--out", str(out)])  # fmt: skip
    err = _err(capsys)
    assert rc == 2 and f"pid {os.getpid()}" in err, err


# -- sweep: shipped config by name, option pairs ---------------------------------------


def test_sweep_spec_finds_a_shipped_config_by_name(tmp_path):
    spec = spec_from_dict({"config": "case2.toml", "controllers": ["pid"]}, "s.toml", tmp_path)
    assert spec.config_source == str(jaxlos.shipped_configs() / "case2.toml")
    with pytest.raises(jaxlos.ConfigError, match="shipped config's name"):
        spec_from_dict({"config": "nope.toml"}, "s.toml", tmp_path)
    with pytest.raises(jaxlos.ConfigError, match="config"):  # a path is not looked up
        spec_from_dict({"config": "sub/case2.toml"}, "s.toml", tmp_path)


@pytest.mark.parametrize(
    "extra, what",
    [(["--process-id=-1"], "--processes with it"),
     (["--process-id", "1"], "--processes with it"),
     (["--resume", "--overwrite"], "--resume and --overwrite exclude each other")],
)  # fmt: skip
def test_sweep_option_pairs_refused(extra, what, tmp_path, capsys):
    rc = cli.run(["sweep", "sweep_load.toml", "--out", str(tmp_path / "o"), *extra])
    err = _err(capsys)
    assert rc == 2 and what in err, err
    assert not (tmp_path / "o").exists()


# -- signal frequencies -----------------------------------------------------------------


@pytest.mark.parametrize(
    "key, table",
    [("pitch.load_torque.sines.0.freq_hz",
      {"pitch.load_torque": {"sines": [{"amp": 0.3, "freq_hz": 20000.5}]}}),
     ("pitch.load_torque.sines.1.freq_hz",
      {"pitch.load_torque": {"sines": [{"amp": 0.3, "freq_hz": 1.0},
                                       {"amp": 0.3, "freq_hz": 1e9}]}}),
     ("base.q_deg_s.chirps.0.f1_hz",
      {"base.q_deg_s": {"chirps": [{"amp": 1.0, "f0_hz": 1.0, "f1_hz": 10001.0,
                                    "duration": 1.0}]}})],
)  # fmt: skip
def test_signal_above_the_current_loop_nyquist_refused(key, table):
    with pytest.raises(jaxlos.ConfigError, match=f"key '{key}': expected a frequency up to "
                       "the current loop's Nyquist frequency, 10000 Hz"):  # fmt: skip
        jaxlos.load_config(CASE2, table)


def test_signal_above_the_rate_loop_nyquist_warned():
    table = {"pitch.load_torque": {"sines": [{"amp": 0.3, "freq_hz": 6000.0}]}}
    with pytest.warns(UserWarning, match="pitch.load_torque.sines.0.freq_hz.*rate loop's "
                      "Nyquist frequency \\(5000 Hz\\)"):  # fmt: skip
        jaxlos.load_config(CASE2, table)
    with pytest.raises(jaxlos.ConfigError, match="sines.0.freq_hz"):  # one variant too high
        jaxlos.load_batch(CASE2, {"pitch.load_torque.sines.0.freq_hz": np.array([1.0, 2e4])})


def test_signal_below_the_rate_loop_nyquist_is_quiet(recwarn):
    jaxlos.load_config(CASE2, {"pitch.load_torque.sines.0.freq_hz": 5000.0})
    assert not [w for w in recwarn if "Nyquist" in str(w.message)]


# -- every run diverged: said on the console -------------------------------------------


@pytest.mark.parametrize(
    "extra",
    [["--set", "pitch.gains.k1=1e300"],
     ["--float32", "--set", "noise.gyro_std_deg_s=1e30"]],
)  # fmt: skip
def test_every_run_saturated_is_said(extra, tmp_path, capsys):
    """Gains and noise so large that the current command sits at its limit throughout:
    the run is finite (saturation bounds it), so the console says what happened."""
    rc = cli.run(["simulate", str(CASE2), "--controller", "sosmc_ftdo", "--set",
                  "sim.horizon=0.01", "--set", "metrics.steady_start=0.005", *extra,
                  "--out", str(tmp_path / "o")])  # fmt: skip
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    assert "warning: every run held its current command at the limit at every sample (1 of " \
        "1, saturated_fraction = 1)" in captured.err, captured.err
    m = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert m["sosmc_ftdo"]["pitch"]["saturated_fraction"] == 1.0


def test_a_value_past_float32_refused_with_float32(tmp_path, capsys, no_simulate):
    rc = cli.run(["simulate", str(CASE2), "--float32", "--set", "pitch.gains.k1=1e300",
                  "--out", str(tmp_path / "o")])  # fmt: skip
    err = _err(capsys)
    assert rc == 2 and "key 'pitch.gains.k1'" in err and "float32 can hold" in err, err
    assert not (tmp_path / "o").exists()


def test_freqresp_every_variant_diverged_is_said(tmp_path, capsys):
    rc = cli.run(["freqresp", "case1.toml", "--controller", "pid", "--amps", "1e30",
                  "--freqs", "10,20", "--settle-s", "0.05", "--measure-s", "0.05",
                  "--no-plots", "--out", str(tmp_path / "o")])  # fmt: skip
    err = capsys.readouterr().err
    assert rc == 0 and "every variant diverged or overflowed (2 of 2" in err, err


def test_a_run_that_does_not_diverge_says_nothing(capsys):
    cli.warn_all_diverged("simulate", 3, 4)
    cli.warn_all_diverged("sweep", 0, 0)
    cli.warn_all_saturated("simulate", 1, 2)
    assert capsys.readouterr().err == ""
    cli.warn_all_diverged("sweep", 5, 5, "variant")
    assert "jaxlos sweep: warning: every variant diverged" in capsys.readouterr().err


# -- the Python API ----------------------------------------------------------------------


@pytest.mark.parametrize(
    "call, error, match",
    [(lambda p: jaxlos.simulate({}), TypeError, "expected params of type jaxlos.Params"),
     (lambda p: jaxlos.simulate(None), TypeError, "got NoneType"),
     (lambda p: jaxlos.simulate(p, trace_every=0), ValueError, "trace_every = None or an "
      "integer >= 1, got 0"),
     (lambda p: jaxlos.simulate(p, trace_every=-1), ValueError, "got -1"),
     (lambda p: jaxlos.simulate(p, trace_every=2.5), TypeError, "got 2.5"),
     (lambda p: jaxlos.simulate(p, trace_every=True), TypeError, "got True"),
     (lambda p: jaxlos.simulate(p, trace_every=3), ValueError, "dividing the 100"),
     (lambda p: jaxlos.simulate(p, window=-3), ValueError, "window = an integer >= 0"),
     (lambda p: jaxlos.simulate(p, window=2.5), TypeError, "window"),
     (lambda p: jaxlos.simulate(p, checkpoint="yes"), TypeError, "checkpoint = True or"),
     (lambda p: jaxlos.simulate_batch(jaxlos.batch(p, 2), sites=1), TypeError,
      "sites = True or False, got 1"),
     (lambda p: jaxlos.simulate_batch(p), ValueError, "leading batch axis.*sim.dt of shape"),
     (lambda p: jaxlos.simulate_batch(None), TypeError, "simulate_batch: expected params"),
     (lambda p: jaxlos.simulate(jaxlos.batch(p, 3)), ValueError, "one variant's params"),
     (lambda p: jaxlos.simulate(jaxlos.with_values(p, {"pitch.gains.k1": np.ones(3)})),
      ValueError, "pitch.gains.k1 of shape \\(3,\\)"),
     (lambda p: jaxlos.simulate_batch(jaxlos.with_values(jaxlos.batch(p, 3),
      {"pitch.gains.k1": np.ones(4)})), ValueError, "3 variants in sim.dt and 4 in pitch"),
     (lambda p: jaxlos.with_values(p, {"pitch.gains.k1": -100.0}), ValueError,
      "'pitch.gains.k1' >= 0"),
     (lambda p: jaxlos.with_values(p, {"pitch.gains.k1": np.nan}), ValueError, "finite"),
     (lambda p: jaxlos.with_values(p, {"pitch.motor.L": 0.0}), ValueError, "> 0"),
     (lambda p: jaxlos.with_values(p, {"sim.gyro_std": -1.0}), ValueError, ">= 0"),
     (lambda p: jaxlos.with_values(p, {"smoothing.stw_q": -0.5}), ValueError, ">= 0"),
     (lambda p: jaxlos.with_values(p, {"plant.inertia_scale": np.array([1.0, -1.0])}),
      ValueError, "> 0"),
     (lambda p: jaxlos.with_values(p, {1: 2.0}), TypeError, "dotted field paths"),
     (lambda p: jaxlos.batch(p, 0), ValueError, "size = an integer >= 1"),
     (lambda p: jaxlos.batch(p, 2.5), TypeError, "size = an integer >= 1"),
     (lambda p: jaxlos.load_batch(None, {}), TypeError, "config path or table"),
     (lambda p: jaxlos.load_batch(CASE2, [1.0]), TypeError, "values as a dict"),
     (lambda p: jaxlos.load_batch(CASE2, {}, size=2.5), TypeError, "size = None or an")],
)  # fmt: skip
def test_python_api_checks_its_arguments(call, error, match, short_params, compile_log):
    with pytest.raises(error, match=match):
        call(short_params)
    assert len(compile_log) == 0, compile_log.names()  # refused before anything compiled


def test_python_api_still_runs_what_it_checks(short_params):
    """The checks pass what they should: numpy integers, a zero gain, traced values under
    grad (`with_values` does not look at a tracer)."""
    p = jaxlos.with_values(short_params, {"pitch.gains.k1": 0.0})
    r = jaxlos.simulate(p, trace_every=np.int64(50), window=np.int32(0))
    assert np.shape(r.traces.rate) == (2, 1)

    def rms(k1):
        q = jaxlos.with_values(short_params, {"pitch.gains.k1": k1})
        return jaxlos.simulate(q).metrics["pitch"]["rms_error_deg_s"]

    k1 = jax.numpy.asarray(float(short_params.pitch.gains.k1))
    assert jax.make_jaxpr(jax.grad(rms))(k1).eqns  # traced through both checks


# -- a multi-process sweep whose peer never starts ---------------------------------------


def test_join_names_the_processes_that_never_joined():
    """Process 0 of 3 with only process 1 started: after the bounded wait, process 0 names
    process 2, and process 1 hears that not everyone joined."""
    port = _free_port()
    errors = {}

    def worker():
        try:
            _processes.join("127.0.0.1", port, 3, 1, 3.0)
        except _processes.ProcessError as e:
            errors[1] = str(e)

    t = threading.Thread(target=worker)
    t.start()
    t0 = time.monotonic()
    with pytest.raises(_processes.ProcessError, match="process\\(es\\) 2 of 3 never joined "
                       "within 2 s"):  # fmt: skip
        _processes.join("127.0.0.1", port, 3, 0, 2.0)
    assert time.monotonic() - t0 < 10
    t.join(10)
    assert "not every process joined" in errors[1] or "never answered" in errors[1], errors


def test_join_lets_every_process_go(tmp_path):
    port = _free_port()
    done = []
    threads = [threading.Thread(target=lambda q=q: done.append(
        _processes.join("127.0.0.1", port, 3, q, 20.0) or q)) for q in (1, 2)]  # fmt: skip
    for t in threads:
        t.start()
    _processes.join("127.0.0.1", port, 3, 0, 20.0)
    for t in threads:
        t.join(20)
    assert sorted(done) == [1, 2]


def test_join_refuses_a_process_of_another_run():
    port = _free_port()
    errors = []

    def stranger():
        try:
            _processes.join("127.0.0.1", port, 5, 1, 10.0)  # says 5 processes, not 2
        except _processes.ProcessError as e:
            errors.append(str(e))

    t = threading.Thread(target=stranger)
    t.start()
    with pytest.raises(_processes.ProcessError, match="process\\(es\\) 1 of 2 never joined"):
        _processes.join("127.0.0.1", port, 2, 0, 2.0)
    t.join(15)
    assert errors and "expects ids 1..1 of --processes 2" in errors[0], errors


@pytest.mark.parametrize("process", [0, 1])
def test_sweep_with_a_process_that_never_starts(process, tmp_path):
    """The command: exit 2 after --join-timeout with one line naming who never came, and
    nothing written to --out (no chunk, no lock, no folder)."""
    out = tmp_path / "o"
    cmd = [sys.executable, "-c", MAIN, "sweep", "sweep_load.toml", "--out", str(out),
           "--quiet", "--processes", "2", "--process-id", str(process), "--coordinator",
           f"127.0.0.1:{_free_port()}", "--join-timeout", "2",
           "--heartbeat-timeout", "10"]  # fmt: skip
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=180)
    assert r.returncode == 2, r.stdout + r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "--join-timeout" in lines[0], r.stderr
    who = "process(es) 1 of 2 never joined within 2 s" if process == 0 else "process 0 never"
    assert who in lines[0], lines
    assert not out.exists()


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
