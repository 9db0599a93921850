"""The ``jaxlos`` command. Subcommands are plugins found through the entry-point group
``jaxlos.commands`` (each a ``register(subparsers)`` function), so ``tuning`` can add
``jaxlos tune`` without jaxlos importing it."""

import argparse
import os
import sys
from importlib.metadata import entry_points


def fast_xla_flags(environ) -> str:
    """``XLA_FLAGS`` for the command line: the caller's own flags plus three XLA CPU
    settings that together more than double the simulator's speed on a multi-core CPU
    (benchmarks/README.md):

    - each ``while`` loop of up to 1 GB of state compiled as one kernel, instead of one
      kernel launch (and thread hand-off) per fused operation of every step;
    - one jax device per core, so that `jaxlos.spread` splits a batch over the cores
      instead of every operation being split over a thread pool;
    - 512-bit vectors where the CPU has them (XLA prefers 256 by default; on CPUs
      without AVX-512 the code generator keeps to what the CPU has).

    A flag the caller set already is left as it is. Process-wide, so only the command
    line sets them; code that imports jaxlos chooses its own (README, "Performance")."""
    flags = environ.get("XLA_FLAGS", "")
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    wanted = {
        "--xla_backend_extra_options": "xla_cpu_small_while_loop_byte_threshold=1000000000",
        "--xla_force_host_platform_device_count": str(cores or 1),
        "--xla_cpu_prefer_vector_width": "512",
    }
    added = [f"{k}={v}" for k, v in wanted.items() if k not in flags]
    return " ".join([flags, *added]).strip()


class HelpFormatter(argparse.HelpFormatter):
    """Every subcommand's help: ``(default: X)`` after an option's help, unless the help
    already says its default or there is none to say (None, or a flag's False)."""

    def _get_help_string(self, action):
        text = action.help or ""
        d = action.default
        if "default" in text or d is None or d is False or d is argparse.SUPPRESS:
            return text
        if action.option_strings or action.nargs in (argparse.OPTIONAL, argparse.ZERO_OR_MORE):
            return text + " (default: %(default)s)"
        return text


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="jaxlos",
        description="Simulate, tune and sweep a two-axis LOS stabilized gimbal.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for ep in sorted(entry_points(group="jaxlos.commands"), key=lambda e: e.name):
        ep.load()(sub)
    return parser


def run(argv=None) -> int:
    """Parse and run a command in this process (jax config left as the caller set it)."""
    args = build_parser().parse_args(argv)
    try:
        return args.func(args) or 0
    except (FileExistsError, ValueError) as e:  # ConfigError is a ValueError
        print(f"jaxlos {args.command}: error: {e}", file=sys.stderr)
        return 2


def main(argv=None) -> int:
    """Console-script entry point. The command line is an application, so it runs in
    float64 unless a command casts down, with `fast_xla_flags` (jaxlos the library never
    touches jax.config or XLA_FLAGS). XLA reads XLA_FLAGS when its first backend starts,
    which no import does."""
    os.environ["XLA_FLAGS"] = fast_xla_flags(os.environ)
    import jax

    jax.config.update("jax_enable_x64", True)
    return run(argv)


if __name__ == "__main__":
    sys.exit(main())
