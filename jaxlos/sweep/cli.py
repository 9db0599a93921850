"""``jaxlos sweep SPEC [--out DIR] [--resume] [--overwrite]``."""

import json
from pathlib import Path

from .._config import ConfigError
from .._resources import find_config
from ..cli import HelpFormatter, warn_all_diverged


def cmd_sweep(args):
    from ._run import run_sweep
    from ._spec import load_spec

    if args.resume and args.overwrite:
        raise ValueError("--resume and --overwrite exclude each other")
    if args.processes is None and args.process_id is not None:
        raise ConfigError("--process-id", "--process-id", "--processes with it (the number "
                          "of processes of the run)", args.process_id)  # fmt: skip
    if args.processes is not None:  # before anything starts JAX's backend
        from ._processes import initialize

        initialize(args.coordinator, args.processes, args.process_id or 0,
                   args.heartbeat_timeout, args.join_timeout)  # fmt: skip
    overrides = {}
    if args.memory_budget_gb is not None:
        overrides["memory_budget_gb"] = args.memory_budget_gb
    spec = load_spec(find_config(args.spec), overrides, allow_large=args.allow_large)
    out = Path(args.out or f"runs/{spec.name}")
    result = run_sweep(
        spec,
        out=out,
        resume=args.resume,
        overwrite=args.overwrite,
        progress=not args.quiet,
        plots=not args.no_plots,
        allow_large=args.allow_large,
    )
    s = result.summary
    if result.table is None:  # a process other than 0: process 0 gathers and writes
        print(f"process {s['process']} of {s['process_count']}: ran {s['chunks_run_here']} "
              f"of {s['chunks']} chunks in {s['wall_s']:.1f} s into {out}/chunks "
              "(process 0 writes the table)")  # fmt: skip
        return
    if s["chunks_damaged_rerun"]:
        print(f"{len(s['chunks_damaged_rerun'])} damaged chunk(s) in {out}/chunks run again: "
              + ", ".join(f"chunk_{i:05d}.npz" for i in s["chunks_damaged_rerun"]))  # fmt: skip
    if s["lock_taken_over_from_pid"]:
        print(f"took over the lock of {out} left by pid {s['lock_taken_over_from_pid']} "
              "(no longer running)")  # fmt: skip
    warn_all_diverged("sweep", s["diverged"], s["variants"], "variant")
    rate = s["variant_steps_per_s"]
    print(
        f"{s['variants']} variants ({s['diverged']} diverged) in {s['wall_s']:.1f} s "
        f"(compile {s['compile_s']:.1f} s, run {s['run_s']:.1f} s"
        + (f", {rate:.3g} variant-steps/s" if rate else "")
        + f", {s['chunks_run']} chunks run, {s['chunks_resumed']} resumed, "
        f"{s['device_count']} device(s))"
    )
    print(
        f"wrote {out}/ (results.csv, results.npz, summary.json"
        + "".join(f", {p}" for p in s.get("pictures", []))
        + ")"
    )
    if args.verbose:
        print(json.dumps(s, indent=2, default=str))


def register(sub):
    p = sub.add_parser(
        "sweep",
        help="robustness sweep: grids / Monte Carlo over config keys, maps per controller",
        formatter_class=HelpFormatter,
    )
    p.add_argument(
        "spec", help="sweep spec TOML, e.g. configs/sweep_load.toml (a shipped one by its name)"
    )
    p.add_argument("--out", help="output folder (default: runs/<spec name>)")
    p.add_argument(
        "--resume",
        action="store_true",
        help="keep the finished chunks in --out (same spec only), run the rest",
    )
    p.add_argument("--overwrite", action="store_true", help="replace files in an existing --out")
    p.add_argument(
        "--memory-budget-gb",
        type=float,
        help="memory per device for one chunk (default: the spec's, else 4)",
    )
    p.add_argument("--no-plots", action="store_true", help="write the table only")
    p.add_argument(
        "--allow-large",
        action="store_true",
        help="run past the size limits (variants, variant-steps, table size)",
    )
    p.add_argument(
        "--processes",
        type=int,
        help="run over this many processes (jax.distributed; one command per process, "
        "all with the same arguments and an --out every one can reach); each runs its "
        "share of the chunks, process 0 writes the files",
    )
    p.add_argument("--process-id", type=int,
                   help="this process, 0 .. --processes - 1 (default: 0)")  # fmt: skip
    p.add_argument(
        "--coordinator",
        default="127.0.0.1:12355",
        help="host:port of process 0, where the processes meet (with --processes)",
    )
    p.add_argument(
        "--heartbeat-timeout",
        type=int,
        default=100,
        help="seconds after which a silent process counts as dead and the others stop "
        "(with --processes, once all have joined: see --join-timeout; the chunks saved are "
        "kept for --resume)",
    )
    p.add_argument(
        "--join-timeout",
        type=float,
        default=300,
        help="seconds every process waits for all the others to join (with --processes); "
        "past it, each says which processes never joined and stops, having written nothing",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--verbose", action="store_true", help="print the run summary")
    p.set_defaults(func=cmd_sweep)
