"""``jaxlos fit LOG CONFIG --param KEY=LO:HI[:log|:lin] ... [--out DIR]``."""

import time
from pathlib import Path

from .._resources import find_config
from ..cli import HelpFormatter


def cmd_fit(args):
    from .. import _io
    from ..commands import parse_set
    from . import _params, _report, _run

    t0 = time.perf_counter()
    config = find_config(args.config)
    specs = [_params.parse_param(s) for s in args.param or []]
    setup = _run.prepare(
        args.log, config, specs, axis=args.axis, window_s=args.window_s, n_starts=args.starts,
        overrides=parse_set(args.set), seed=args.seed, max_steps=args.max_steps,
        current="voltage" if args.replay == "voltage" else "iq_a",
    )  # fmt: skip
    name = Path(args.log).stem
    out = Path(args.out or f"runs/fit/{name}")
    with _io.claim_out_dir(out, overwrite=args.overwrite) as (out, _):
        result = _run.run(setup)
        result.timing["wall_s"] = time.perf_counter() - t0
        d = _report.write(out, result, config.stem)
    print(_report.markdown(d))
    print(f"wrote {out}/ (report.md, report.json, fitted.toml, tune.toml, traces.png) in "
          f"{d['timing']['wall_s']:.1f} s")  # fmt: skip
    print(f"next: jaxlos simulate {out}/fitted.toml; jaxlos tune {out}/tune.toml")


def register(sub):
    p = sub.add_parser(
        "fit",
        help="estimate config values (inertia, friction, loads, ...) from a measured log",
        formatter_class=HelpFormatter,
        description="Fit config values to a measured log (docs/logs.md): the logged current "
        "is replayed into the mechanics and the simulated gyro rate matched to the logged "
        "one (Levenberg-Marquardt, several starts in one batched call).",
    )
    p.add_argument("log", help="the log, .csv or .npz (docs/logs.md)")
    p.add_argument("config", help="scenario TOML the log was taken in (a shipped one by name)")
    p.add_argument(
        "--param", action="append", metavar="KEY=LO:HI[:log|:lin]",
        help="a fitted config key with its bounds and scale (log: fitted in log(value); "
        "default log for positive bounds), e.g. plant.inertia_scale=0.5:2; repeat per key",
    )  # fmt: skip
    p.add_argument("--axis", help="the logged axis, where the file does not name it")
    p.add_argument("--replay", choices=("current", "voltage"), default="current",
                   help="what drives the model: the logged q current into the mechanics, or "
                   "the logged dq voltages into motor and mechanics (fits Rs, L, phi; "
                   "matches the currents too; needs the log at the current-loop rate)")  # fmt: skip
    p.add_argument("--window-s", type=float, default=0.5,
                   help="multiple-shooting window: the rate restarts (fitted) every this many "
                   "seconds; 0: one window")  # fmt: skip
    p.add_argument("--starts", type=int, default=1,
                   help="starts: the config's values, then random in the bounds, all in one "
                   "batched call (each costs about a start's run time; far starts may need "
                   "more --max-steps)")  # fmt: skip
    p.add_argument("--seed", type=int, default=0, help="seed of the random starts")
    p.add_argument("--max-steps", type=int, default=100, help="Levenberg-Marquardt steps")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a config value before the fit")  # fmt: skip
    p.add_argument("--out", help="output folder (default: runs/fit/<log name>)")
    p.add_argument("--overwrite", action="store_true", help="replace files in an existing --out")
    p.set_defaults(func=cmd_fit)
