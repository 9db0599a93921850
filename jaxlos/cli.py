"""The ``jaxlos`` command. Subcommands are plugins found through the entry-point group
``jaxlos.commands`` (each a ``register(subparsers)`` function), so ``tuning`` can add
``jaxlos tune`` without jaxlos importing it."""

import argparse
import sys
from importlib.metadata import entry_points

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
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for ep in sorted(entry_points(group="jaxlos.commands"), key=lambda e: e.name):
        ep.load()(sub)
    return parser


def run(argv=None) -> int:
    """Parse and run a command in this process (jax config left as the caller set it)."""
    args = build_parser().parse_args(argv)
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
    XLA_FLAGS when its first backend starts, which no import does."""
    use_fast_cpu()
    import jax

    jax.config.update("jax_enable_x64", True)
    return run(argv)


if __name__ == "__main__":
    sys.exit(main())
