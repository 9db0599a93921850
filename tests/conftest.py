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
try:
    import jaxlos  # noqa: E402, F401 (imported here, before any test puts the checkout back)
except ModuleNotFoundError as e:
    raise SystemExit(f"jaxlos is not installed ({e}): pip install -e '.[test]' first") from e

import jax  # noqa: E402

jax.config.update("jax_enable_x64", os.environ.get("JAXLOS_TEST_X64", "1") != "0")
jax.config.update("jax_numpy_rank_promotion", "raise")


# --- shared fixtures (added by the core test suite) ---------------------------------

import pytest  # noqa: E402

_BACKEND_COMPILE_EVENT = "/jax/core/compile/backend_compile_duration"
_compiles = []


def _count_compiles(event, duration_secs, **kwargs):
    if event == _BACKEND_COMPILE_EVENT:
        _compiles.append(kwargs.get("fun_name", "?"))


jax.monitoring.register_event_duration_secs_listener(_count_compiles)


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
