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

import jax

from .._config import ConfigError

POLL_S = 0.5  # how often a waiting process looks again (and can be interrupted)


class ProcessError(ValueError):
    """Another process of the sweep stopped: ``what happened; what to do``."""


def initialize(coordinator: str, processes: int, process_id: int, heartbeat_s: int = 100,
               timeout_s: int = 300):  # fmt: skip
    """Join the run of ``processes`` processes as ``process_id`` (before anything else
    uses JAX); ``coordinator`` is ``host:port`` of process 0. A process silent for
    ``heartbeat_s`` seconds counts as dead, and the coordinator stops the others; all
    must have joined within ``timeout_s``."""
    if not (isinstance(processes, int) and processes >= 1):
        raise ConfigError("--processes", "--processes", "a number of processes >= 1", processes)
    if not (isinstance(heartbeat_s, int) and heartbeat_s >= 1):
        raise ConfigError("--heartbeat-timeout", "--heartbeat-timeout", "seconds >= 1",
                          heartbeat_s)  # fmt: skip
    if not 0 <= process_id < processes:
        raise ConfigError(
            "--process-id", "--process-id", f"a process id in [0, {processes})", process_id
        )
    host, _, port = coordinator.rpartition(":")
    if not host or not port.isdigit():
        raise ConfigError("--coordinator", "--coordinator", "host:port", coordinator)
    jax.distributed.initialize(
        coordinator_address=coordinator, num_processes=processes, process_id=process_id,
        initialization_timeout=timeout_s, heartbeat_timeout_seconds=heartbeat_s,
    )  # fmt: skip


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
