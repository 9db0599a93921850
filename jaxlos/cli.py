"""The ``jaxlos`` command. Subcommands are plugins found through the entry-point group
``jaxlos.commands`` (each a ``register(subparsers)`` function), so ``tuning`` can add
``jaxlos tune`` without jaxlos importing it."""

import argparse
import os
import sys
from importlib.metadata import entry_points
from pathlib import Path

from ._fast_cpu import use_fast_cpu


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


def warn_every(command: str, count: int, total: int, what: str, happened: str, hint: str):
    """One console line when every run of a command went wrong the same way: a legal
    input whose results mean nothing should not pass as a table of numbers."""
    if total and count == total:
        print(f"jaxlos {command}: warning: every {what} {happened} ({count} of {total}"
              f"{hint}", file=sys.stderr)  # fmt: skip


def warn_all_diverged(command: str, diverged: int, total: int, what="run"):
    warn_every(command, diverged, total, what, "diverged or overflowed",
               ": a rate past metrics.diverge_rate_deg_s, or inf/NaN); its metrics are NaN: "
               "check the gains, amplitudes and noise levels")  # fmt: skip


def warn_all_saturated(command: str, saturated: int, total: int, what="run"):
    warn_every(command, saturated, total, what, "held its current command at the limit at "
               "every sample", ", saturated_fraction = 1): the loop never controlled the rate; "
               "check the gains, amplitudes and noise levels")  # fmt: skip


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="jaxlos",
        description="Simulate, tune and sweep a two-axis LOS stabilized gimbal.",
    )
    parser.add_argument(
        "--no-cache", action="store_true",
        help="compile everything afresh: do not read or write the compilation cache "
        f"({cache_dir()}, or $JAXLOS_CACHE_DIR), which lets a second run skip compiling",
    )  # fmt: skip
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for ep in sorted(entry_points(group="jaxlos.commands"), key=lambda e: e.name):
        ep.load()(sub)
    return parser


def cache_dir() -> Path:
    """Where the command keeps compiled kernels between runs: ``$JAXLOS_CACHE_DIR``, else
    ``jaxlos`` in the user's cache folder (``$XDG_CACHE_HOME`` or ``~/.cache``)."""
    if os.environ.get("JAXLOS_CACHE_DIR"):
        return Path(os.environ["JAXLOS_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "jaxlos"


def use_cache(path: Path):
    """JAX's persistent compilation cache in ``path``: a kernel compiled once, for this
    machine, jax version and XLA settings, is read back instead of compiled again. Every
    kernel is kept (the loop's take seconds; the small ones cost little to keep)."""
    import jax

    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def run(argv=None) -> int:
    """Parse and run a command in this process (jax config left as the caller set it:
    no compilation cache unless the caller turned it on)."""
    return _run(build_parser().parse_args(argv))


def _run(args) -> int:
    try:
        return args.func(args) or 0
    except ValueError as e:  # ConfigError and OutDirError are ValueErrors
        print(f"jaxlos {args.command}: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # a file that cannot be read or written: the system's reason
        where = f"{e.filename}: " if e.filename else ""
        print(f"jaxlos {args.command}: error: {where}{e.strerror or e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        # 130 = 128 + SIGINT, what a shell reports for a run stopped by Ctrl-C
        again = "run the same command with --resume to continue from the last saved step"
        hint = again if hasattr(args, "resume") else "run it again with --overwrite"
        print(f"jaxlos {args.command}: interrupted; {hint}", file=sys.stderr)
        return 130


def main(argv=None) -> int:
    """Console-script entry point. The command line is an application, so it runs in
    float64 unless a command casts down, with the fast XLA settings (`jaxlos.use_fast_cpu`;
    jaxlos the library changes neither jax.config nor XLA_FLAGS unless asked). XLA reads
    XLA_FLAGS when its first backend starts, which no import does. Compiled kernels are
    kept between runs (`use_cache`) unless ``--no-cache``."""
    use_fast_cpu()
    import jax

    jax.config.update("jax_enable_x64", True)
    args = build_parser().parse_args(argv)  # imports the commands; computes nothing
    if args.no_cache:  # off, even where the environment asks JAX for a cache
        jax.config.update("jax_enable_compilation_cache", False)
    else:
        use_cache(cache_dir())
    return _run(args)


if __name__ == "__main__":
    sys.exit(main())
