"""The XLA CPU settings the simulator is fast with, and the one call that sets them.

XLA reads ``XLA_FLAGS`` once, when JAX's backend starts (the first computation, not an
import), so the settings can only be chosen before that: the ``jaxlos`` command does it
in `jaxlos.cli.main`, a user's script with `use_fast_cpu`. Code that runs the loop under
XLA's defaults on a CPU gets one `SlowSettingsWarning` per process (`warn_if_slow`).
The measurements are in benchmarks/README.md ("XLA settings", "In the user's own process").
"""

import os
import sys
import warnings

# The option that makes each while loop of up to 1 GB of state one kernel; the other
# modules ask for it by this name (`loops_are_one_kernel`).
ONE_KERNEL = "xla_cpu_small_while_loop_byte_threshold"
EXTRA_OPTIONS = "--xla_backend_extra_options"


class SlowSettingsWarning(UserWarning):
    """jaxlos runs on a CPU under XLA's default settings, several times slower than
    after `jaxlos.use_fast_cpu()`; or that call came too late to change them. Silence it
    with ``warnings.filterwarnings("ignore", category=jaxlos.SlowSettingsWarning)``."""


def _cores() -> int:
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0)) or 1
    return os.cpu_count() or 1


def fast_xla_flags(environ) -> str:
    """``environ``'s ``XLA_FLAGS`` with four XLA CPU settings merged in, which together
    make the simulator several times faster on a multi-core CPU:

    - each ``while`` loop of up to 1 GB of state compiled as one kernel, instead of one
      kernel launch (and thread hand-off) per fused operation of every step;
    - one jax device per core, so that `jaxlos.map_variants` splits a batch over the
      cores instead of every operation being split over a thread pool;
    - 512-bit vectors where the CPU has them (XLA prefers 256 by default; on CPUs
      without AVX-512 the code generator keeps to what the CPU has);
    - the fusions around the loops emitted by XLA's older emitter, which compiles them
      faster (a one-kernel loop is the same code under either).

    A flag already there is left as it is; the one-kernel option joins any
    ``--xla_backend_extra_options`` list already there."""
    tokens = environ.get("XLA_FLAGS", "").split()
    wanted = {
        "--xla_force_host_platform_device_count": str(_cores()),
        "--xla_cpu_prefer_vector_width": "512",
        "--xla_cpu_use_fusion_emitters": "false",
    }
    one_kernel = f"{ONE_KERNEL}=1000000000"
    for i, token in enumerate(tokens):
        if token.startswith(EXTRA_OPTIONS + "=") and ONE_KERNEL not in token:
            sep = "," if token.split("=", 1)[1] else ""
            tokens[i] = f"{token}{sep}{one_kernel}"
    if not any(t.startswith(EXTRA_OPTIONS + "=") for t in tokens):
        tokens.append(f"{EXTRA_OPTIONS}={one_kernel}")
    for flag, value in wanted.items():
        if not any(t == flag or t.startswith(flag + "=") for t in tokens):
            tokens.append(f"{flag}={value}")
    return " ".join(tokens)


def loops_are_one_kernel() -> bool:
    """Whether XLA compiles each simulation loop into one kernel: the CPU backend with the
    ``xla_cpu_small_while_loop_byte_threshold`` option that `use_fast_cpu` sets.
    XLA reads ``XLA_FLAGS`` when its backend starts."""
    import jax

    return jax.default_backend() == "cpu" and ONE_KERNEL in os.environ.get("XLA_FLAGS", "")


def multi_output_fusion() -> bool:
    """Whether ``XLA_FLAGS`` turns on XLA's multi-output fusion, which the command leaves
    off (`_fast.computed_together` then steps aside)."""
    return "xla_cpu_use_multi_output_fusion=true" in os.environ.get("XLA_FLAGS", "").lower()


def backend_started() -> bool:
    """Whether JAX has started a backend in this process (after which XLA_FLAGS is read)."""
    from jax._src import xla_bridge  # no public API says this; it has been stable

    return bool(xla_bridge.backends_are_initialized())


def use_fast_cpu() -> str:
    """Give this process the XLA settings the ``jaxlos`` command runs with (see
    `fast_xla_flags`), merged into any ``XLA_FLAGS`` it has. Call it before the first
    JAX computation; it is process-wide, and the options are the CPU backend's (a GPU
    ignores them).

    Returns:
        the new ``XLA_FLAGS``, or ``""`` where nothing changed: the settings were there
        already, or JAX's backend has started, which the `SlowSettingsWarning` it then
        gives says (XLA has read its flags and would not see new ones).
    """
    flags = fast_xla_flags(os.environ)
    if flags == os.environ.get("XLA_FLAGS", ""):
        return ""
    if backend_started():
        warnings.warn(
            "jaxlos.use_fast_cpu() changed nothing: JAX's backend has already started and "
            "XLA has read its flags; call it before the first JAX computation (or set "
            f'XLA_FLAGS="{flags}" before starting Python)',
            SlowSettingsWarning,
            stacklevel=2,
        )
        return ""
    os.environ["XLA_FLAGS"] = flags
    return flags


_warned = []  # one warning per process, whatever the user's warning filters


def _outside_libraries() -> int:
    """The ``stacklevel`` of the first caller outside jaxlos and jax (a batch warns while
    jax traces it, deep inside both), so that the warning names the user's line."""
    import contextlib

    import jax

    inside = tuple(os.path.dirname(f) + os.sep for f in (jax.__file__, __file__))
    inside += (contextlib.__file__,)  # jax's context-manager decorators
    frame, level = sys._getframe(1), 1
    while frame is not None and frame.f_code.co_filename.startswith(inside):
        frame, level = frame.f_back, level + 1
    return level


def warn_if_slow() -> None:
    """Warn, once per process, that a batch runs on a CPU under XLA's defaults."""
    import jax

    if _warned or jax.default_backend() != "cpu" or loops_are_one_kernel():
        return
    _warned.append(True)
    warnings.warn(
        "jaxlos runs this batch on a CPU under XLA's default settings, several times "
        "slower than with the settings the jaxlos command uses: call jaxlos.use_fast_cpu() "
        "before the first JAX computation (benchmarks/README.md, 'In the user's own "
        "process'). Silence with warnings.filterwarnings('ignore', "
        "category=jaxlos.SlowSettingsWarning).",
        SlowSettingsWarning,
        stacklevel=_outside_libraries(),
    )
