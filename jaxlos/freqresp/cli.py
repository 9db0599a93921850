"""``jaxlos freqresp CONFIG [--input base|load|reference] [--controller NAME|all]
[--freqs LO:HI:N] [--amps A1,A2,..] [--out DIR]``."""

from pathlib import Path

from .._resources import find_config
from ..cli import HelpFormatter, warn_all_diverged
from ..controllers import CONTROLLERS


def cmd_freqresp(args):
    from ..commands import parse_set
    from ._run import DEFAULT_FREQS, run_freqresp

    path = find_config(args.config)
    if args.controller == "all":
        controllers = list(CONTROLLERS)
    elif args.controller:
        controllers = [args.controller]
    else:
        controllers = [None]
    out = Path(args.out or f"runs/freqresp/{path.stem}_{args.input}")
    r = run_freqresp(
        path,
        out=out,
        overwrite=args.overwrite,
        plots=not args.no_plots,
        input=args.input,
        axis=args.axis,
        base_axis=args.base_axis,
        controllers=controllers,
        freqs=args.freqs or DEFAULT_FREQS,
        amps=args.amps,
        settle_s=args.settle_s,
        measure_s=args.measure_s,
        still=args.still,
        overrides=parse_set(args.set),
        allow_large=args.allow_large,
    )
    from ._run import markdown

    print(markdown(r.plan, r.derived, r.summary))
    s = r.summary
    bad = r.table["diverged"]
    warn_all_diverged("freqresp", int(bad.sum()), len(bad), "variant")
    print(
        f"{s['variants']} variants, horizon {s['horizon_s']:.3g} s, in {s['wall_s']:.1f} s "
        f"(compile {s['compile_s']:.1f} s, run {s['run_s']:.1f} s, {s['groups']} compiled "
        f"structure(s), {s['devices']} device(s))"
    )
    print(
        f"wrote {out}/ (freqresp.csv, freqresp.json, freqresp.md"
        + "".join(f", {p}" for p in s.get("pictures", []))
        + ")"
    )


def register(sub):
    p = sub.add_parser(
        "freqresp",
        help="frequency responses of the loop (isolation, load sensitivity, tracking) over "
        "frequency x amplitude, first harmonic measured in the scan",
        formatter_class=HelpFormatter,
    )
    p.add_argument("config", help="scenario TOML (a shipped one by its name, e.g. case1.toml)")
    p.add_argument(
        "--input",
        choices=("base", "load", "reference"),
        default="base",
        help="base: a base-rate sine, isolation |w/base| at the LOS; load: a load-torque "
        "sine, rate error per N m; reference: a rate-reference sine, tracking |w/w_ref| and "
        "sensitivity |e/w_ref|",
    )
    p.add_argument("--axis", default="pitch", help="the measured axis, pitch or yaw")
    p.add_argument(
        "--base-axis", help="p, q or r, for --input base (default: q for pitch, r for yaw)"
    )
    p.add_argument(
        "--controller",
        choices=[*CONTROLLERS, "all"],
        help="rate controller on every axis, or all (default: the config's)",
    )
    p.add_argument(
        "--freqs",
        help="LO:HI:N log-spaced or F1,F2,.. in Hz, up to 0.2 x the rate "
        "loop's Nyquist frequency (default: 0.1:1000:40)",
    )
    p.add_argument(
        "--amps",
        help="probe amplitudes A1,A2,..: deg/s for base and reference, "
        "N m for load (default: 0.5,2,8 deg/s; 0.02,0.1,0.5 N m)",
    )
    p.add_argument(
        "--settle-s",
        type=float,
        default=0.3,
        help="settling time before the window (one probe period at least)",
    )
    p.add_argument(
        "--measure-s",
        type=float,
        default=0.2,
        help="measuring window: whole probe cycles lasting this long (one at least)",
    )
    p.add_argument(
        "--still",
        action="store_true",
        help="drop the config's base motion, prescribed yaw motion, rate references and "
        "the sines and chirps of its loads: the response to the probe alone",
    )
    p.add_argument(
        "--set",
        action="append",
        metavar="KEY=VALUE",
        help="override a config value, e.g. --set noise.gyro_std_deg_s=0",
    )
    p.add_argument("--out", help="output folder (default: runs/freqresp/<config>_<input>)")
    p.add_argument("--overwrite", action="store_true", help="replace files in an existing --out")
    p.add_argument("--no-plots", action="store_true", help="write the tables only")
    p.add_argument("--allow-large", action="store_true", help="run past the size limits")
    p.set_defaults(func=cmd_freqresp)
