"""Bad inputs and damaged state refused cleanly: one line naming the file, key
or path, exit status 2 (130 for Ctrl-C); one writer per output folder; size checks
before anything compiles; damaged checkpoints kept and refused, damaged chunks re-run."""

import json
import multiprocessing
import os
import stat
import subprocess
import sys
import time

import numpy as np
import pytest
from _cli_checks import one_line_error as _err
from _tuning_job import write_job
from jaxlos.tuning._tune import check_tune

import jaxlos
from jaxlos import _io, cli, commands, sweep
from jaxlos._sizes import SizeError
from jaxlos.sweep._spec import spec_from_dict

SHORT = ["--set", "sim.horizon=0.06", "--set", "metrics.steady_start=0.03"]
CASE2 = jaxlos.shipped_configs() / "case2.toml"
SPEC = f"""
config = "{CASE2}"
controllers = ["pid"]
chunk_size = 2
[overrides]
"sim.horizon" = 0.02
"metrics.steady_start" = 0.01
[[grid]]
key = "plant.inertia_scale"
values = [0.5, 1.0, 2.0, 1e-9]
"""






# -- --set pitch.controller ------------------------------------------------------------


def test_set_controller_is_the_one_run(tmp_path, capsys):
    out = tmp_path / "o"
    assert cli.run(["simulate", str(CASE2), *SHORT, "--set", "pitch.controller=pid",
                    "--set", "yaw.controller=pid", "--out", str(out)]) == 0  # fmt: skip
    assert set(json.loads((out / "metrics.json").read_text())) == {"pid"}


def test_set_controller_unknown_is_refused(tmp_path, capsys, no_simulate):
    rc = cli.run(["simulate", str(CASE2), *SHORT, "--set", "pitch.controller=foo",
                  "--out", str(tmp_path / "o")])  # fmt: skip
    err = _err(capsys)
    assert rc == 2 and "pitch.controller" in err and "foo" in err
    rc = cli.run(["simulate", str(CASE2), "--controller", "pid", "--set", "pitch.controller=smc"])
    assert rc == 2 and "--controller" in _err(capsys)


# -- --out checked first, unwritable --out ---------------------------------------------


def test_out_refused_before_simulating(tmp_path, capsys, no_simulate):
    afile = tmp_path / "afile"
    afile.write_text("x")
    full = tmp_path / "full"
    full.mkdir()
    (full / "keep.txt").write_text("x")
    for out, words in ((afile, "not a folder"), (full, "--overwrite"),
                       (afile / "sub", "cannot make")):  # fmt: skip
        rc = cli.run(["simulate", str(CASE2), *SHORT, "--out", str(out)])
        err = _err(capsys)
        assert rc == 2 and str(out) in err and words in err, err
    assert (full / "keep.txt").read_text() == "x" and afile.read_text() == "x"


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes in a read-only folder")
def test_read_only_out(tmp_path, capsys, no_simulate):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    rc = cli.run(["simulate", str(CASE2), *SHORT, "--out", str(ro)])
    assert rc == 2 and "cannot write" in _err(capsys)


def test_os_errors_are_one_line(monkeypatch, capsys):
    def fail(args):
        raise PermissionError(13, "Permission denied", "/some/file")

    monkeypatch.setattr(commands, "cmd_simulate", fail)
    parser = cli.build_parser()
    args = parser.parse_args(["simulate", str(CASE2)])
    args.func = fail
    monkeypatch.setattr(cli, "build_parser", lambda: _Fixed(args))
    assert cli.run([]) == 2
    assert _err(capsys) == "jaxlos simulate: error: /some/file: Permission denied"


class _Fixed:
    def __init__(self, args):
        self.args = args

    def parse_args(self, argv):
        return self.args


# -- Ctrl-C ----------------------------------------------------------------------------


def test_ctrl_c_exits_130_with_a_resume_hint(monkeypatch, capsys):
    def interrupted(args):
        raise KeyboardInterrupt

    args = cli.build_parser().parse_args(["sweep", "sweep_load.toml"])
    args.func = interrupted
    monkeypatch.setattr(cli, "build_parser", lambda: _Fixed(args))
    assert cli.run([]) == 130
    err = _err(capsys)
    assert "interrupted" in err and "--resume" in err


# -- sizes -----------------------------------------------------------------------------


@pytest.mark.parametrize(
    "setting, key",
    [("sim.horizon=1e9", "sim.horizon"), ("sim.delay_samples=1000000000", "sim.delay_samples")],
)
def test_simulate_size_refused(setting, key, tmp_path, capsys, no_simulate):
    rc = cli.run(["simulate", str(CASE2), "--set", setting, "--out", str(tmp_path / "o")])
    err = _err(capsys)
    assert rc == 2 and key in err and "case2.toml" in err
    assert not (tmp_path / "o").exists()


def test_allow_large_lifts_the_limit(monkeypatch):
    params = commands.load_controllers(CASE2, [None], {"sim.horizon": 1e7})
    with pytest.raises(SizeError, match="estimate of 2e\\+11"):
        jaxlos._sizes.check_simulate(params, CASE2)
    jaxlos._sizes.check_simulate(params, CASE2, allow_large=True)


@pytest.mark.parametrize(
    "grid",
    [
        [{"key": "plant.inertia_scale", "start": 1.0, "stop": 2.0, "num": 1e12}],
        [{"key": f"plant.inertia_scale{i}", "start": 1.0, "stop": 2.0, "num": 10}
         for i in range(10)],
        [{"key": "plant.inertia_scale", "start": 1.0, "stop": 2.0, "num": 100000},
         {"key": "pitch.load_torque.const", "start": 0.0, "stop": 1.0, "num": 100000}],
    ],
)  # fmt: skip
def test_sweep_variant_count_refused_before_the_grid_is_built(grid):
    t0 = time.perf_counter()
    with pytest.raises(SizeError, match="variants"):
        spec_from_dict({"config": str(CASE2), "grid": grid})
    assert time.perf_counter() - t0 < 1.0


def test_sweep_horizon_axis_refused(tmp_path):
    spec = {"config": str(CASE2), "controllers": ["pid"],
            "overrides": {"metrics.steady_start": 0.05},
            "grid": [{"key": "sim.horizon", "values": [0.15, 1e9]}]}  # fmt: skip
    with pytest.raises(SizeError, match="variant-steps"):
        sweep.run_sweep(spec_from_dict(spec), out=tmp_path / "o", progress=False)
    assert not (tmp_path / "o").exists()


def test_tune_variants_refused_before_drawing(tmp_path):
    from jaxlos.tuning import load_job

    job = load_job(write_job(tmp_path / "job.toml", train={"variants": 1_000_000_000}))
    with pytest.raises(SizeError, match="train.variants"):
        check_tune(job)


# -- wording ---------------------------------------------------------------------------


def test_numpy_values_read_as_numbers():
    e = jaxlos.ConfigError("f.toml", "k", "a number > 0", np.asarray(0.05))
    assert str(e).endswith("got 0.05")


def test_negative_grid_value_names_the_value(tmp_path):
    spec = {"config": str(CASE2), "overrides": {"sim.horizon": 0.02,
            "metrics.steady_start": 0.01},
            "grid": [{"key": "pitch.gains.k1", "values": [-5.0, 10.0]}]}  # fmt: skip
    with pytest.raises(jaxlos.ConfigError, match=r"got -5\.0"):
        sweep.run_sweep(spec_from_dict(spec), progress=False)


# -- a sweep: locks, damaged chunks, modes, diverged rows -------------------------------


@pytest.fixture(scope="module")
def swept(tmp_path_factory):
    spec = tmp_path_factory.mktemp("spec") / "spec.toml"
    spec.write_text(SPEC)
    out = tmp_path_factory.mktemp("sweep") / "out"
    result = sweep.run_sweep(spec, out=out, progress=False, plots=False)
    return spec, out, result


def test_results_csv_has_the_mode_of_other_files(swept):
    _, out, _ = swept
    umask = os.umask(0)
    os.umask(umask)
    for name in ("results.csv", "results.npz", "summary.json"):
        assert stat.S_IMODE((out / name).stat().st_mode) == 0o666 & ~umask, name
    assert not (out / _io.LOCK).exists()  # released


def test_diverged_rows_carry_no_settling_time(swept):
    table = swept[2].table
    bad = table["diverged"]
    assert bad.any() and (~bad).any()
    for k in ("pitch.settling_time_s", "pitch.saturated_fraction"):
        assert np.all(np.isnan(table[k][bad])) and np.all(np.isfinite(table[k][~bad])), k


def test_damaged_chunk_is_run_again(swept, tmp_path, capsys):
    spec, out, first = swept
    copy = tmp_path / "copy"
    subprocess.run(["cp", "-r", str(out), str(copy)], check=True)
    chunk = copy / "chunks" / "chunk_00000.npz"
    chunk.write_bytes(chunk.read_bytes()[:100])  # truncated
    rc = cli.run(["sweep", str(spec), "--out", str(copy), "--resume", "--no-plots", "--quiet"])
    assert rc == 0
    assert "1 damaged chunk(s)" in capsys.readouterr().out
    summary = json.loads((copy / "summary.json").read_text())
    assert summary["chunks_damaged_rerun"] == [0] and summary["chunks_resumed"] == 1
    assert (copy / "results.csv").read_bytes() == (out / "results.csv").read_bytes()


def test_corrupt_sweep_json_names_the_file(swept, tmp_path, capsys):
    spec, out, _ = swept
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "sweep.json").write_text('{"spec_hash": ')
    rc = cli.run(["sweep", str(spec), "--out", str(bad), "--resume", "--quiet"])
    err = _err(capsys)
    assert rc == 2 and str(bad / "sweep.json") in err


def test_lock_refuses_a_second_writer_and_names_the_holder(tmp_path, capsys):
    with _io.claim_out_dir(tmp_path / "o"):
        with pytest.raises(_io.OutDirError, match=f"pid {os.getpid()}"):
            with _io.claim_out_dir(tmp_path / "o"):
                pass
    with _io.claim_out_dir(tmp_path / "o", overwrite=True):
        pass  # released: free again


@pytest.mark.slow
def test_stale_lock_of_a_killed_run_is_taken_over(tmp_path):
    out = tmp_path / "o"
    code = f"from jaxlos import _io; import os; _io.OutDirLock({str(out)!r}).acquire(); os._exit(0)"
    out.mkdir()
    proc = subprocess.run([sys.executable, "-c", code], check=True)
    assert proc.returncode == 0 and (out / _io.LOCK).exists()  # left behind
    dead = int((out / _io.LOCK).read_text().split()[0])
    with _io.claim_out_dir(out) as (_, lock):
        assert lock.stale_pid == dead
        assert (out / _io.LOCK).read_text().split()[0] == str(os.getpid())


def _racer(out, barrier, queue):
    barrier.wait()
    try:
        with _io.claim_out_dir(out) as (path, _):
            time.sleep(0.3)
            (path / f"results_{os.getpid()}.csv").write_text("done")
        queue.put("ok")
    except _io.OutDirError as e:
        queue.put(f"refused: {e}")


def test_two_runs_racing_into_one_new_folder(tmp_path):
    """Of two runs started at once into one new --out, one is refused and the
    other's results stay."""
    ctx = multiprocessing.get_context("spawn")
    for attempt in range(3):
        out = tmp_path / f"race{attempt}"
        barrier, queue = ctx.Barrier(2), ctx.Queue()
        procs = [ctx.Process(target=_racer, args=(out, barrier, queue)) for _ in range(2)]
        for p in procs:
            p.start()
        for p in procs:
            p.join(60)
        got = sorted(queue.get(timeout=5) for _ in procs)
        assert got[0] == "ok" and got[1].startswith("refused"), got
        assert len(list(out.glob("results_*.csv"))) == 1


# -- damaged checkpoint, diverging simulate --------------------------------------------


@pytest.mark.parametrize("damage", [b"", b"PK\x03\x04garbled", None])
def test_damaged_checkpoint_is_refused_and_kept(tmp_path, damage):
    from jaxlos.tuning import _checkpoint, load_job

    job = load_job(write_job(tmp_path / "job.toml"))
    out = tmp_path / "out"
    _checkpoint.save(out, job, "grad", {"step": 1}, x=np.arange(1000.0))
    path = out / _checkpoint.NAME
    data = path.read_bytes()[:200] if damage is None else damage
    path.write_bytes(data)
    with pytest.raises(jaxlos.ConfigError, match="checkpoint.npz.*kept"):
        _checkpoint.load(out, job, "grad", {})
    assert path.read_bytes() == data


def test_diverging_simulate_writes_figures_and_no_stale_ones(tmp_path, capsys):
    out = tmp_path / "o"
    out.mkdir()
    (out / "dhat_yaw_smc.png").write_bytes(b"old")
    rc = cli.run(["simulate", str(CASE2), *SHORT, "--set", "plant.inertia_scale=1e-9",
                  "--out", str(out), "--overwrite"])  # fmt: skip
    assert rc == 0, capsys.readouterr().err
    m = json.loads((out / "metrics.json").read_text())["sosmc_ftdo"]["pitch"]
    assert m["diverged"] == 1 and m["settling_time_s"] is None
    assert not (out / "dhat_yaw_smc.png").exists()
    assert (out / "rate_pitch.png").read_bytes()[:4] == b"\x89PNG"


# -- log = false bounds ----------------------------------------------------------------


@pytest.mark.parametrize("lower", [0.0, -5.0])
def test_linear_bounds_keep_gains_the_loader_accepts(tmp_path, lower):
    from jaxlos.tuning import load_job

    gains = {"k1": {"lower": lower, "upper": 2000.0, "init": 10.0, "log": False}}
    with pytest.raises(jaxlos.ConfigError, match=r"gains\.k1\.lower.*> 0"):
        load_job(write_job(tmp_path / "job.toml", gains=gains))


def test_linear_bounds_may_reach_zero_where_the_controller_allows_it(tmp_path):
    from jaxlos.tuning import load_job

    job = {
        "tune": {"controller": "pid", "compare": []},
        "gains": {"kd": {"lower": 0.0, "upper": 1.0, "init": 0.5, "log": False}},
    }
    assert load_job(write_job(tmp_path / "job.toml", **job)).gains[0].lower == 0.0
    job["gains"]["kd"]["lower"] = -0.1
    with pytest.raises(jaxlos.ConfigError, match=r"gains\.kd\.lower.*>= 0"):
        load_job(write_job(tmp_path / "job.toml", **job))


# -- a tune job that diverges at the initial gains -------------------------------------


@pytest.mark.parametrize("method", ["grad", "cmaes"])
def test_tune_diverging_at_the_start_is_refused_before_the_loop(tmp_path, capsys, method):
    from _tuning_job import JOB

    scenario = [dict(JOB["scenario"][0], train={"pitch.load_torque.sines.0.amp": [0.2, 0.5]})]
    scenario[0]["overrides"] = {**scenario[0]["overrides"], "plant.inertia_scale": 1e-9}
    job = write_job(tmp_path / "job.toml", scenario=scenario)
    out = tmp_path / "out"
    rc = cli.run(["tune", str(job), "--out", str(out), "--method", method, "--no-progress"])
    err = _err(capsys)
    assert rc == 2, err
    assert "job.toml: key 'scenario.0'" in err and "3 of 3 diverge in 'case2'" in err, err
    assert "plant.inertia_scale = 1e-09" in err, err
    assert _io.entries(out) == []  # no step ran: no checkpoint, history or report


def test_diverging_variants_named_by_the_draw_that_sets_them_apart():
    from jaxlos.tuning._problem import _separating_draw

    draws = {"a": np.array([1.0, 2.0, 3.0, 4.0]), "b": np.array([0.5, 0.1, 0.9, 0.2])}
    assert _separating_draw(draws, np.array([False, True, False, True])) == (
        "they are those with b <= 0.2")  # fmt: skip
    assert _separating_draw(draws, np.array([False, False, True, True])) == (
        "they are those with a >= 3")  # fmt: skip
    assert _separating_draw(draws, np.array([True, False, False, True])) is None
    assert _separating_draw(draws, np.array([True] * 4)) is None
