"""A sweep over several processes (`jax.distributed`): process ``i`` of ``N`` runs the
chunks whose index is ``i`` modulo ``N`` on its own devices and saves each in
``out/chunks/``; process 0 holds the folder's lock, writes ``sweep.json`` before the
others start and, once each has said it is done, gathers their chunks and writes the
table. ``out`` must be one folder every process can read and write (a shared file
system), as for ``--resume``.

The processes talk only through the coordinator's key-value store (a few short
messages: "set up", "done"); the metrics go through the files, so a chunk saved is kept
whatever happens to the run. When a process dies, JAX's coordination service stops every
other one within its heartbeat timeout; ``--resume`` then runs only the missing chunks,
with any number of processes.
"""

import math
import socket
import time

import jax

from .._config import ConfigError

POLL_S = 0.5  # how often a waiting process looks again (and can be interrupted)


class ProcessError(ValueError):
    """Another process of the sweep stopped: ``what happened; what to do``."""


def initialize(coordinator: str, processes: int, process_id: int, heartbeat_s: int = 100,
               timeout_s: float = 300):  # fmt: skip
    """Join the run of ``processes`` processes as ``process_id`` (before anything else
    uses JAX); ``coordinator`` is ``host:port`` of process 0. All must have joined within
    ``timeout_s`` (else a `ProcessError` naming those that did not, nothing written); a
    process silent for ``heartbeat_s`` seconds after that counts as dead, and the
    coordinator stops the others."""
    if not (isinstance(processes, int) and processes >= 1):
        raise ConfigError("--processes", "--processes", "a number of processes >= 1", processes)
    if not (isinstance(heartbeat_s, int) and heartbeat_s >= 1):
        raise ConfigError("--heartbeat-timeout", "--heartbeat-timeout", "seconds >= 1",
                          heartbeat_s)  # fmt: skip
    if not (isinstance(timeout_s, (int, float)) and 0 < timeout_s < math.inf):
        raise ConfigError("--join-timeout", "--join-timeout", "seconds > 0", timeout_s)
    if not 0 <= process_id < processes:
        raise ConfigError(
            "--process-id", "--process-id", f"a process id in [0, {processes})", process_id
        )
    host, _, port = coordinator.rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ConfigError("--coordinator", "--coordinator", "host:port", coordinator)
    if processes > 1:
        join(host.strip("[]"), int(port), processes, process_id, timeout_s)
    jax.distributed.initialize(
        coordinator_address=coordinator, num_processes=processes, process_id=process_id,
        initialization_timeout=max(math.ceil(timeout_s), 30), heartbeat_timeout_seconds=heartbeat_s,
    )  # fmt: skip


def join(host: str, port: int, processes: int, process_id: int, timeout_s: float):
    """Meet every process within ``timeout_s`` before `jax.distributed.initialize`, whose
    own timeout ends the process with a C++ abort and names nobody. Process 0 listens on
    the coordinator's port until each other process has sent its id, then tells them to
    go; each closes first (so the port is free again at once for JAX's coordinator)."""
    deadline = time.monotonic() + timeout_s
    where = f"coordinator {host}:{port}"
    if process_id == 0:
        _gather(port, processes, deadline, where, timeout_s)
    else:
        _report(host, port, processes, process_id, deadline, where, timeout_s)


def _line(conn, deadline) -> str:
    """One line from ``conn`` ("" if it closed or the deadline passed first)."""
    data = b""
    while not data.endswith(b"\n") and time.monotonic() < deadline:
        conn.settimeout(min(POLL_S, max(deadline - time.monotonic(), 0.01)))
        try:
            chunk = conn.recv(256)
        except TimeoutError:
            continue
        if not chunk:
            break
        data += chunk
    return data.decode(errors="replace").strip()


def _gather(port, processes, deadline, where, timeout_s):
    family = socket.AF_INET6 if socket.has_dualstack_ipv6() else socket.AF_INET
    try:
        server = socket.create_server(("", port), family=family,
                                      dualstack_ipv6=family == socket.AF_INET6)  # fmt: skip
    except OSError as e:
        raise ProcessError(f"--coordinator: cannot listen on port {port} ({e.strerror})") from None
    joined = {}
    try:
        server.settimeout(POLL_S)
        while len(joined) < processes - 1:
            if time.monotonic() >= deadline:
                missing = [q for q in range(1, processes) if q not in joined]
                raise ProcessError(
                    f"--join-timeout: process(es) {', '.join(map(str, missing))} of "
                    f"{processes} never joined within {timeout_s:g} s ({where}); nothing was "
                    "written: start every process with the same --processes and "
                    "--coordinator, or allow longer with --join-timeout"
                )
            try:
                conn, _ = server.accept()
            except TimeoutError:
                continue
            words = _line(conn, min(deadline, time.monotonic() + 5)).split()
            q = int(words[0]) if len(words) == 2 and words[0].isdigit() else None
            if q is None or words[1] != str(processes) or q in joined or not 0 < q < processes:
                why = f"process 0 expects ids 1..{processes - 1} of --processes {processes}"
                conn.sendall(f"error: {why}, got {' '.join(words) or 'nothing'}\n".encode())
                conn.close()
                continue
            joined[q] = conn
        for conn in joined.values():
            conn.sendall(b"go\n")
        for conn in joined.values():
            _line(conn, time.monotonic() + 5)  # until it closes its end
    finally:
        for conn in joined.values():
            conn.close()
        server.close()


def _report(host, port, processes, process_id, deadline, where, timeout_s):
    said = None
    while time.monotonic() < deadline:
        try:
            conn = socket.create_connection((host, port), timeout=POLL_S)
        except OSError:  # process 0 not listening yet
            time.sleep(POLL_S)
            continue
        with conn:
            conn.sendall(f"{process_id} {processes}\n".encode())
            said = _line(conn, deadline)
        if said == "go":
            return
        if said.startswith("error: "):
            raise ProcessError(f"--process-id: {said[7:]} ({where})")
        break  # closed without a word: process 0 gave up waiting
    if said is None:
        why = f"process 0 never answered within {timeout_s:g} s"
    else:
        why = f"process 0 answered, but not every process joined within {timeout_s:g} s"
    raise ProcessError(
        f"--join-timeout: {why} ({where}); nothing was written: start every process with "
        "the same --processes and --coordinator, or allow longer with --join-timeout"
    )


def _client():
    from jax._src import distributed  # the coordinator's key-value store (no public name)

    return distributed.global_state.client


def share(chunks, done: set) -> list:
    """The chunks this process runs: those not done whose index is its own modulo the
    process count (the same split on every process, resumed or not)."""
    n, me = jax.process_count(), jax.process_index()
    return [c for c in chunks if c.index not in done and c.index % n == me]


def tell(key: str, value: str):
    if jax.process_count() > 1:
        _client().key_value_set(key, value)


def wait_for(key: str) -> str:
    """The value another process set at ``key`` (waiting as long as it takes: a dead
    process ends the whole run through the coordination service)."""
    client = _client()
    while True:
        try:
            return client.blocking_key_value_get(key, int(POLL_S * 1000))
        except Exception as e:  # DEADLINE_EXCEEDED: not there yet
            if "DEADLINE_EXCEEDED" not in str(e) and "timed out" not in str(e).lower():
                raise


def namespace(spec) -> str:
    return f"jaxlos/sweep/{spec.hash[:16]}"


def _set_once(key: str, value: str):
    try:
        _client().key_value_set(key, value)
    except Exception:  # already set (the run's first word stands)
        pass


def failed(ns: str, error: BaseException):
    """Tell the others that this process stopped, so that none waits for it."""
    why = " ".join(f"{type(error).__name__}: {error}".split())
    if jax.process_index() == 0:
        _set_once(f"{ns}/setup", f"error: {why}")
    else:
        _set_once(f"{ns}/done/{jax.process_index()}", f"error: {why}")


def wait_setup(ns: str):
    """Processes other than 0: wait until process 0 has prepared the output folder."""
    msg = wait_for(f"{ns}/setup")
    if msg != "ok":
        raise ProcessError(f"process 0 stopped before the sweep started ({msg[7:]})")


def wait_done(ns: str, q: int, out):
    """Process 0: wait until process ``q`` has saved its chunks."""
    msg = wait_for(f"{ns}/done/{q}")
    if msg != "ok":
        raise ProcessError(
            f"{out}: process {q} stopped ({msg[7:]}); the chunks saved are kept: run the "
            "same command again with --resume"
        )
