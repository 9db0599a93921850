"""``jaxlos tune [JOB] [--out DIR] [--resume] [--method grad|cmaes] [--overwrite]``.

Registered through the ``jaxlos.commands`` entry point (the simulator never imports the tuner)."""

from jaxlos import find_config
from jaxlos.cli import HelpFormatter

from ._check import describe_dict
from ._job import DEFAULT_JOB, load_job


def register(subparsers):
    p = subparsers.add_parser(
        "tune",
        help="tune controller gains robustly over scenario variants (the main job)",
        description="Tune a controller's gains robustly over training variants of the job's "
        "scenarios, by CMA-ES on the exact model or gradient descent through the smoothed "
        "simulator; report initial vs tuned gains on a held-out set, on the exact model.",
        formatter_class=HelpFormatter,
    )
    p.add_argument("job", nargs="?", default=None,
                   help=f"tuning job TOML (default: {DEFAULT_JOB.name} in configs/)")  # fmt: skip
    p.add_argument("--out", default=None, help="output folder (default: runs/<job name>)")
    p.add_argument("--resume", action="store_true",
                   help="continue from the checkpoint in --out (same job only)")  # fmt: skip
    p.add_argument("--method", choices=("grad", "cmaes"), default=None,
                   help="CMA-ES on the exact model or Adam on the smoothed model's gradient "
                   "(default: the job's [tune] method)")  # fmt: skip
    p.add_argument("--overwrite", action="store_true", help="replace the files in --out")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--allow-large", action="store_true",
                   help="run past the size limits (variants, variant-steps)")  # fmt: skip
    p.add_argument("--check-gradient", action="store_true",
                   help="also run the float64 chaos test in the gradient checks (one more "
                   "compile); the checks are printed and go to report.md")  # fmt: skip
    p.set_defaults(func=cmd_tune)


def cmd_tune(args):
    from ._tune import tune

    job = load_job(None if args.job is None else find_config(args.job))
    _, report = tune(job, args.out, args.method, resume=args.resume, overwrite=args.overwrite,
                     progress=not args.no_progress, allow_large=args.allow_large,
                     check_gradient=args.check_gradient)  # fmt: skip
    _print_summary(job, report)


def _print_summary(job, report):
    obj = report["heldout"]["objective"]
    v, c, t = report["verdicts"], report["cost"], report["timing"]
    print(f"job {job.name} ({c['method']}): held-out objective (exact model) "
          f"initial {obj['initial']:.4g} -> tuned {obj['tuned']:.4g} "
          f"({100 * v['reduction']:.1f}% lower)")  # fmt: skip
    others = ", ".join(f"{k} {obj[k]:.4g}" for k in job.compare)
    print(f"tuned {job.controller} keeps its lead: {'yes' if v['keeps_lead'] else 'no'} "
          f"({others})")  # fmt: skip
    print("gains: " + ", ".join(f"{k}={x:.4g}" for k, x in report["gains"]["tuned"].items()))
    print(f"tuning {c['wall_clock_s']:.1f} s + compile {c['compile_s']:.1f} s, "
          f"{c['variant_steps']:.3g} variant-steps; whole job {t['total_s']:.1f} s")  # fmt: skip
    if c["skipped_steps"]:
        print(f"skipped steps (non-finite loss or gradient): {c['skipped_steps']}")
    for check in report["cost"].get("gradient", {}).get("checks", []):
        print("gradient check, " + describe_dict(check))
    print(f"wrote {report['out']}/")
