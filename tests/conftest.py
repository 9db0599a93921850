"""Test setup: float64 and strict rank promotion (dtype bugs surface in the tests, not in
a user's float32 run); shared compiled functions.

Set ``JAXLOS_TEST_X64=0`` to run the whole suite in float32.
"""

import os
import sys
from pathlib import Path

# The tests check the installed jaxlos, as a src/ layout would: `python -m pytest` at the
# root puts the checkout first on sys.path, and the checkout's jaxlos lacks the packages
# the wheel maps in from configs/ and tuning/. Under `pip install -e .` the installed
# copy is the checkout.
_ROOT = Path(__file__).resolve().parent.parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _ROOT]
# The same for the Python processes the tests start (python -c, python -m jaxlos.cli):
# their working folder is not put first on sys.path either.
os.environ["PYTHONSAFEPATH"] = "1"
try:
    import jaxlos  # noqa: E402, F401 (imported here, before any test puts the checkout back)
except ModuleNotFoundError as e:
    raise SystemExit(f"jaxlos is not installed ({e}): pip install -e '.[test]' first") from e

import atexit  # noqa: E402
import shutil  # noqa: E402
import tempfile  # noqa: E402

import jax  # noqa: E402

from jaxlos import _fast_cpu  # noqa: E402

# Every test process compiles as the `jaxlos` command does (`jaxlos.use_fast_cpu`: each
# while loop one kernel): the build users run, faster to compile and to run than XLA's
# defaults. One device per process, though (the command's device per core is tested in
# subprocesses: two workers on two cores); a user's own XLA_FLAGS are kept.
_DEVICES = "--xla_force_host_platform_device_count"
_flags = os.environ.get("XLA_FLAGS", "")
if _DEVICES not in _flags:
    _flags = f"{_flags} {_DEVICES}=1".strip()
os.environ["XLA_FLAGS"] = _fast_cpu.fast_xla_flags({"XLA_FLAGS": _flags})
jax.config.update("jax_enable_x64", os.environ.get("JAXLOS_TEST_X64", "1") != "0")
jax.config.update("jax_numpy_rank_promotion", "raise")

# One persistent compilation cache for the run, in a folder of its own (removed at the
# end): a test that builds the same loop as an earlier one, in this process, in another
# of the run's workers (pytest-xdist, which inherit the environment) or in a `jaxlos`
# command a test starts, loads the compiled kernel instead of compiling it again. Nothing
# outlives the run. JAXLOS_TEST_CACHE=0 turns it off (to compare).
_RUN_CACHE = "JAXLOS_TEST_RUN_CACHE"  # set by the first process of the run, for the rest
if os.environ.get("JAXLOS_TEST_CACHE", "1") != "0":
    if _RUN_CACHE not in os.environ:
        os.environ[_RUN_CACHE] = tempfile.mkdtemp(prefix="jaxlos-tests-xla-cache-")
        atexit.register(shutil.rmtree, os.environ[_RUN_CACHE], ignore_errors=True)
    _CACHE = os.environ[_RUN_CACHE]
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _CACHE
    os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0.2"
    jax.config.update("jax_compilation_cache_dir", _CACHE)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)
# The `jaxlos` commands the tests start keep their own cache (`jaxlos.cli.use_cache`) in
# the run's folder too, never in the user's (JAXLOS_CACHE_DIR set: that one).
if "JAXLOS_CACHE_DIR" not in os.environ:
    _COMMANDS = _CACHE if os.environ.get("JAXLOS_TEST_CACHE", "1") != "0" else tempfile.mkdtemp()
    atexit.register(shutil.rmtree, _COMMANDS, ignore_errors=True)
    os.environ["JAXLOS_CACHE_DIR"] = _COMMANDS


# --- shared fixtures (added by the core test suite) ---------------------------------

import pytest  # noqa: E402

_BACKEND_COMPILE_EVENT = "/jax/core/compile/backend_compile_duration"
_compiles = []


def _count_compiles(event, duration_secs, **kwargs):
    if event == _BACKEND_COMPILE_EVENT:
        _compiles.append(kwargs.get("fun_name", "?"))


def _count_cache_hits(event, **kwargs):
    # a kernel loaded from the run's compilation cache was still asked for: it counts as a
    # compile, so that "compiles once" and "never recompiles" check the same as uncached
    if event == _CACHE_HIT_EVENT:
        _compiles.append(_FROM_CACHE)


_FROM_CACHE = "(from the compilation cache)"
_CACHE_HIT_EVENT = "/jax/compilation_cache/cache_hits"
jax.monitoring.register_event_duration_secs_listener(_count_compiles)
jax.monitoring.register_event_listener(_count_cache_hits)


@pytest.fixture
def x64():
    """True when the suite runs in float64 (the default), False with JAXLOS_TEST_X64=0."""
    return bool(jax.config.jax_enable_x64)


@pytest.fixture
def compile_log():
    """A list that grows by one name per XLA backend compile from now on (a fresh list
    per test: ``len(compile_log)`` counts the compiles a block of code triggered)."""
    start = len(_compiles)

    class _View:
        def __len__(self):
            return len(_compiles) - start

        def names(self):
            return _compiles[start:]

        def count(self, part):
            """The compiles of functions whose name holds ``part``; a kernel read from the
            run's cache counts as one (its name is not known)."""
            return sum(part in n or n == _FROM_CACHE for n in self.names())

    return _View()


@pytest.fixture
def no_tuning_compile(monkeypatch):
    """Tuning's compiler and jaxlos' simulator fail the test if called: bad input must be
    refused before anything compiles."""
    from jaxlos.tuning import _grad, _report

    import jaxlos

    def refuse(*args, **kwargs):
        raise AssertionError("compiled before the input was checked")

    monkeypatch.setattr(_grad, "_compile", refuse)
    monkeypatch.setattr(jaxlos, "simulate_batch", refuse)
    monkeypatch.setattr(_report, "simulate_batch", refuse)


def pytest_sessionfinish(session):
    # a pytest-xdist worker hands its counts to the process that prints the summary
    if hasattr(session.config, "workeroutput"):
        session.config.workeroutput["jaxlos_compiles"] = list(_compiles)


@pytest.hookimpl(optionalhook=True)  # pytest-xdist's hook
def pytest_testnodedown(node, error):
    _compiles.extend(getattr(node, "workeroutput", {}).get("jaxlos_compiles", []))


def pytest_terminal_summary(terminalreporter):
    # the suite's time is mostly compiles: their count says whether a change shared them
    hits = _compiles.count(_FROM_CACHE)
    terminalreporter.write_line(
        f"XLA compiles: {len(_compiles) - hits}, kernels loaded from the run's cache: {hits}"
    )


@pytest.fixture
def no_simulate(monkeypatch):
    """The command refuses before anything runs: running a simulation fails the test."""
    from jaxlos import commands

    def boom(*a, **k):
        raise AssertionError("simulated before refusing")

    monkeypatch.setattr(commands, "simulate_all", boom)


# pytest-xdist hands out whole files (`--dist loadfile`), and left to itself the files
# with the most tests first; the longest files first instead (measured, 2 cores: over
# 25 s each) leave the short ones to fill in at the end, so both workers end together.
# A file not named keeps its place after them; a stale list only costs balance.
LONGEST_FIRST = (
    "test_fit.py", "test_tuning.py", "test_frequency_terms.py", "test_install.py",
    "test_cli.py", "test_sensitivity.py", "test_hardware.py", "test_loop.py",
    "test_sweep_processes.py", "test_hostile_inputs.py", "test_perf_equivalence.py",
    "test_reliability.py", "test_controllers.py", "test_fast_cpu.py",
)  # fmt: skip


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: files stay whole
