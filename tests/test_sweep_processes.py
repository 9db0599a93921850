"""A sweep over two real processes (`jax.distributed` on CPU, coordinator on localhost):
the table equals a one-process run's, process 0 alone writes the files, and after one
process is killed ``--resume`` finishes the sweep. Every wait is bounded: a
stuck process is killed and the test fails instead of hanging."""

import json
import os
import signal
import socket
import subprocess
import sys
import time

import pytest

import jaxlos

pytestmark = pytest.mark.slow

CASE2 = jaxlos.shipped_configs() / "case2.toml"
# 8 chunks of 4 variants, each a few tenths of a second: a process can be killed mid-run.
# 4 variants are split over the devices of one process (2 or 4 on CI), not of both:
# spread over all of them, a chunk would need devices of another process.
SPEC = f"""
config = "{CASE2}"
controllers = ["pid"]
chunk_size = 4
[overrides]
"sim.horizon" = 0.3
"metrics.steady_start" = 0.1
[[grid]]
key = "plant.inertia_scale"
start = 0.5
stop = 2.0
num = 31
[monte_carlo]
samples = 1
[[monte_carlo.draw]]
key = "pitch.load_torque.const"
low = 0.1
high = 0.3
"""
TIMEOUT_S = 240
MAIN = "import sys; from jaxlos.cli import main; sys.exit(main())"  # `jaxlos ARGS`


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _sweep(spec, out, *extra, process=None, port=None):
    cmd = [sys.executable, "-c", MAIN, "sweep", str(spec), "--out", str(out), "--quiet",
           "--no-plots", *extra]  # fmt: skip
    if process is not None:
        cmd += ["--processes", "2", "--process-id", str(process),
                "--coordinator", f"127.0.0.1:{port}", "--heartbeat-timeout", "5"]  # fmt: skip
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=env)  # fmt: skip


def _finish(procs, timeout=TIMEOUT_S):
    """``[(returncode, output)]``, killing whatever is still running at the deadline."""
    deadline = time.monotonic() + timeout
    out = []
    try:
        for p in procs:
            text, _ = p.communicate(timeout=max(deadline - time.monotonic(), 1))
            out.append((p.returncode, text))
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.communicate()
    return out


def _two(spec, out, *extra):
    port = _free_port()
    return [_sweep(spec, out, *extra, process=i, port=port) for i in (0, 1)]


@pytest.fixture(scope="module")
def spec(tmp_path_factory):
    path = tmp_path_factory.mktemp("spec") / "spec.toml"
    path.write_text(SPEC)
    return path


@pytest.fixture(scope="module")
def reference(spec, tmp_path_factory):
    out = tmp_path_factory.mktemp("one") / "out"
    [(rc, text)] = _finish([_sweep(spec, out)])
    assert rc == 0, text
    return out


def test_two_processes_give_the_one_process_table(spec, reference, tmp_path):
    out = tmp_path / "two"
    (rc0, text0), (rc1, text1) = _finish(_two(spec, out))
    assert rc0 == 0 and rc1 == 0, text0 + text1
    assert "process 1 of 2: ran 4 of 8 chunks" in text1, text1
    assert (out / "results.csv").read_bytes() == (reference / "results.csv").read_bytes()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["process_count"] == 2 and summary["chunks_run_here"] == 4
    assert summary["chunks_run"] == 8
    assert sorted(p.name for p in (out / "chunks").iterdir()) == [
        f"chunk_{i:05d}.npz" for i in range(8)
    ]


def test_a_killed_process_stops_the_run_and_resume_finishes_it(spec, reference, tmp_path):
    out = tmp_path / "two"
    procs = _two(spec, out)
    try:
        deadline = time.monotonic() + TIMEOUT_S
        while not (out / "chunks" / "chunk_00001.npz").exists():  # process 1's first
            assert time.monotonic() < deadline and procs[1].poll() is None, "no chunk saved"
            time.sleep(0.02)
        procs[1].send_signal(signal.SIGKILL)
    finally:
        (rc0, text0), (rc1, _) = _finish(procs)
    # JAX's coordination service stops process 0 when process 1 is gone
    assert rc1 == -signal.SIGKILL and rc0 != 0, text0
    assert not (out / "results.csv").exists()
    saved = len(list((out / "chunks").glob("chunk_*.npz")))
    assert 1 <= saved < 8, saved

    (rc0, text0), (rc1, text1) = _finish(_two(spec, out, "--resume"))
    assert rc0 == 0 and rc1 == 0, text0 + text1
    assert (out / "results.csv").read_bytes() == (reference / "results.csv").read_bytes()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["chunks_resumed"] == saved and summary["chunks_run"] == 8 - saved


def test_a_refused_start_stops_every_process(spec, tmp_path):
    out = tmp_path / "full"
    out.mkdir()
    (out / "keep.txt").write_text("x")  # process 0 refuses the folder
    (rc0, text0), (rc1, text1) = _finish(_two(spec, out), timeout=120)
    assert rc0 == 2 and "not empty" in text0, text0
    assert rc1 == 2 and "process 0 stopped before the sweep started" in text1, text1
    assert sorted(p.name for p in out.iterdir()) == ["keep.txt"]
