"""The command line as a user runs it: files written, contracts kept, bad input refused."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from jaxlos import cli, commands

SHORT = ["--set", "sim.horizon=0.06", "--set", "metrics.steady_start=0.03"]


@pytest.fixture(scope="module")
def sim_all(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "case2"
    rc = cli.run(
        ["simulate", "configs/case2.toml", "--controller", "all", "--out", str(out), *SHORT]
    )
    return rc, out


def test_simulate_writes_the_contract(sim_all):
    rc, out = sim_all
    assert rc == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(metrics) == {"pid", "smc", "ftc", "sosmc_ftdo"}
    for name, axes in metrics.items():
        m = axes["pitch"]
        for key in ("rms_error_deg_s", "max_error_deg_s", "chattering"):
            assert np.isfinite(m[key])
        assert ("dhat_rms_error" in m) == (name == "sosmc_ftdo")
    traces = np.load(out / "traces.npz")
    n = int(round(0.06 * 10000))
    assert traces["sosmc_ftdo.rate"].shape == (n, 1)
    # The table's RMS error is the traces' RMS error over the steady window.
    tr_t = traces["pid.time"]
    e = np.degrees(traces["pid.rate_ref"][:, 0] - traces["pid.rate"][:, 0])[tr_t >= 0.03 - 1e-12]
    assert metrics["pid"]["pitch"]["rms_error_deg_s"] == pytest.approx(np.sqrt(np.mean(e**2)))
    for png in ("rate_pitch.png", "iq_pitch.png", "dhat_pitch_sosmc_ftdo.png"):
        assert (out / png).read_bytes()[:4] == b"\x89PNG"


CONSOLE = """
import sys, jax
from jaxlos import cli
cli.build_parser()  # every command registered, as at each start
print("AT_START", [m for m in ("matplotlib", "optax") if m in sys.modules])
rc = cli.main(sys.argv[1:])
print("DEVICES", jax.device_count())
sys.exit(rc)
"""


@pytest.mark.slow
def test_console_entry_point_runs_with_its_xla_settings(sim_all, tmp_path, x64):
    """`jaxlos simulate` as the console script runs it (a fresh process: float64, one CPU
    device per core, whole-loop kernels) gives the in-process numbers. Its start loads
    neither matplotlib nor optax (slow imports): the figures and the tuner do."""
    out = tmp_path / "console"
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    args = ["simulate", "configs/case2.toml", "--controller", "all", "--out", str(out), *SHORT]
    proc = subprocess.run([sys.executable, "-c", CONSOLE, *args], env=env, check=True,
                          capture_output=True, text=True, timeout=600)  # fmt: skip
    assert f"DEVICES {len(os.sched_getaffinity(0))}" in proc.stdout
    assert "AT_START []" in proc.stdout  # each loaded where it is used
    theirs = json.loads((out / "metrics.json").read_text())
    mine = json.loads((sim_all[1] / "metrics.json").read_text())
    assert theirs.keys() == mine.keys()
    for name in mine:
        # in float32 test runs only the RMS error is compared (the command runs float64)
        keys = mine[name]["pitch"] if x64 else ["rms_error_deg_s"]
        for key in keys:
            value, got = mine[name]["pitch"][key], theirs[name]["pitch"][key]
            assert got == pytest.approx(value, rel=1e-9 if x64 else 2e-2, abs=1e-9), (name, key)


def test_simulate_refuses_to_overwrite(sim_all, capsys):
    _, out = sim_all
    before = (out / "metrics.json").read_bytes()
    rc = cli.run(["simulate", "configs/case2.toml", "--out", str(out), *SHORT])
    assert rc == 2
    assert "--overwrite" in capsys.readouterr().err
    assert (out / "metrics.json").read_bytes() == before


def test_simulate_bad_config_names_file_and_key(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[pitch.gains]\nk1 = -3.0\n")
    rc = cli.run(["simulate", str(bad), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 2
    assert "bad.toml" in err and "pitch.gains.k1" in err and "> 0" in err
    assert not (tmp_path / "o").exists()  # refused before any output or compile


def test_set_override_syntax_errors(tmp_path, capsys):
    rc = cli.run(["simulate", "configs/case2.toml", "--set", "novalue", "--out", str(tmp_path)])
    assert rc == 2 and "KEY=VALUE" in capsys.readouterr().err


@pytest.mark.slow
def test_reproduce_writes_figures_and_claims(tmp_path, compile_log):
    out = tmp_path / "repro"
    rc = cli.run(["reproduce", "--out", str(out), *SHORT])
    assert rc == 0
    # both cases, noisy and noise-free, share each controller's loop: one compile per
    # controller (or its kernel read from the cache)
    assert compile_log.count("_simulate") == len(commands.PAPER_CONTROLLERS)
    for k in range(2, 8):
        assert (out / f"fig{k}.png").read_bytes()[:4] == b"\x89PNG"
    data = json.loads((out / "metrics.json").read_text())
    assert set(data) == {"noisy", "noise_free"}
    assert set(data["noise_free"]["case1"]) == {"pid", "smc", "ftc", "sosmc_ftdo"}
    text = (out / "metrics.md").read_text()
    assert "lowest steady RMS rate error" in text


CACHED = """
import sys, jax
from jaxlos import cli
rc = cli.main(sys.argv[1:])
print("CACHE", jax.config.jax_enable_compilation_cache and jax.config.jax_compilation_cache_dir)
sys.exit(rc)
"""


@pytest.mark.slow
def test_the_command_keeps_its_compiles_unless_no_cache(tmp_path):
    """The `jaxlos` command keeps compiled kernels in its cache folder (JAXLOS_CACHE_DIR
    here), so a second run reads them back; ``--no-cache`` neither reads nor writes it.
    A cache the environment asks JAX for is off too under ``--no-cache``."""
    assert cli.cache_dir().name  # a folder of its own, from the environment
    cache = tmp_path / "cache"
    env = {**os.environ, "JAXLOS_CACHE_DIR": str(cache)}
    for name in ("XLA_FLAGS", "JAX_COMPILATION_CACHE_DIR"):  # the suite's own cache: not here
        env.pop(name, None)
    args = ["simulate", "configs/case2.toml", "--controller", "pid", *SHORT]

    def run(*flags, out):
        cmd = [sys.executable, "-c", CACHED, *flags, *args, "--out", str(out)]
        proc = subprocess.run(cmd, env=env, check=True, capture_output=True, text=True,
                              timeout=600)  # fmt: skip
        return proc.stdout

    env["JAX_COMPILATION_CACHE_DIR"] = str(cache)  # JAX's own switch, as a user may set it
    assert "CACHE False" in run("--no-cache", out=tmp_path / "a")
    del env["JAX_COMPILATION_CACHE_DIR"]
    assert not cache.exists() or not any(cache.iterdir())
    assert f"CACHE {cache}" in run(out=tmp_path / "b")
    kept = sorted(p.name for p in cache.iterdir())
    assert kept  # the loop's kernel among them
    run(out=tmp_path / "c")  # read back: nothing new to keep
    assert sorted(p.name for p in cache.iterdir()) == kept
