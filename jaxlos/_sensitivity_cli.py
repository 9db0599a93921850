"""``jaxlos sensitivity CONFIG [--set k=v] [--keys K,..] [--metrics M,..] [--out DIR]``:
which parameters a metric depends on most, ranked, with a tornado plot."""

import time
from pathlib import Path

from .cli import HelpFormatter


def _list(items):
    """``--keys a,b --keys c`` -> ``[a, b, c]`` (None if not given)."""
    if not items:
        return None
    return [k.strip() for item in items for k in item.split(",") if k.strip()]


def _draws(items, source="--draw"):
    from ._config import ConfigError

    out = {}
    for item in items or []:
        key, sep, bounds = item.partition("=")
        lo, comma, hi = bounds.partition(",")
        try:
            out[key.strip()] = [float(lo), float(hi)]
        except ValueError:
            raise ConfigError(source, item, "KEY=LOW,HIGH (a uniform draw)") from None
        if not (sep and comma and key.strip()):
            raise ConfigError(source, item, "KEY=LOW,HIGH (a uniform draw)")
    return out


def cmd_sensitivity(args):
    import jax.numpy as jnp

    from . import _io, _sensitivity, _sensitivity_report
    from ._config import ConfigError, read_toml
    from ._resources import find_config
    from ._variants import draw_values
    from .commands import parse_set

    t0 = time.perf_counter()
    path = find_config(args.config)
    table = read_toml(path)
    draws = _draws(args.draw)
    if draws and args.samples < 1:
        raise ConfigError("--samples", "--samples", "at least one variant", args.samples)
    variants = draw_values(draws, args.samples, args.seed, "--draw") if draws else None
    plan = _sensitivity.prepare(
        table, metrics=_list(args.metrics) or _sensitivity.DEFAULT_METRICS,
        keys=_list(args.keys), overrides=parse_set(args.set), variants=variants,
        aggregate=args.aggregate, cvar_level=args.cvar_level, step=args.step, floor=args.floor,
        width_factor=args.width_factor,
        source=str(path), allow_large=args.allow_large,
    )  # fmt: skip
    out = Path(args.out or f"runs/sensitivity/{path.stem}")
    with _io.claim_out_dir(out, overwrite=args.overwrite) as (out, _):
        r = _sensitivity.run(plan, jnp.float32 if args.float32 else jnp.float64)
        title = table.get("name", path.stem) if isinstance(table.get("name"), str) else path.stem
        extra = {"config": str(path), "set": args.set or [], "draws": draws,
                 "samples": args.samples if draws else 1, "seed": args.seed}  # fmt: skip
        _sensitivity_report.write(r, out, title, extra)
    print(_sensitivity_report.markdown(r, title, top=args.top))
    t = r.timing
    print(f"{len(r.parameters)} parameters x {len(r.metrics)} metrics, {r.variants} variant(s): "
          f"{t['run_s']:.1f} s (compile {t['exact_compile_s'] + t['forward_compile_s']:.1f} s, "
          f"run {t['exact_run_s'] + t['forward_run_s']:.1f} s); whole command "
          f"{time.perf_counter() - t0:.1f} s")  # fmt: skip
    print(f"wrote {out}/ (sensitivity.md, sensitivity.csv, sensitivity.json, tornado.png)")


def register(sub):
    from ._metrics import METRICS
    from ._sensitivity import AGGREGATES, DEFAULT_FLOOR, DEFAULT_METRICS, DEFAULT_STEP

    p = sub.add_parser(
        "sensitivity",
        help="normalized sensitivities d ln(metric) / d ln(p) of a scenario's metrics to its "
        "parameters (forward mode, smoothed; checked against exact-model differences)",
        formatter_class=HelpFormatter,
    )
    p.add_argument("config", help="scenario TOML (a shipped one by its name, e.g. case1.toml)")
    p.add_argument("--keys", action="append", metavar="K1,K2",
                   help="dotted config keys of the parameters (default: every numeric "
                   "parameter: plant, motor, gains, disturbances, noise)")  # fmt: skip
    p.add_argument("--metrics", action="append", metavar="M1,M2",
                   help="metrics, NAME (every simulated axis) or AXIS.NAME, of: "
                   + ", ".join(m for m in METRICS if m != "diverged")
                   + f" (default: {','.join(DEFAULT_METRICS)})")  # fmt: skip
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a config value, e.g. --set sim.horizon=1")  # fmt: skip
    p.add_argument("--draw", action="append", metavar="KEY=LOW,HIGH",
                   help="a variant set: uniform draws at KEY; the sensitivities are then of "
                   "the metrics' --aggregate over the --samples variants")  # fmt: skip
    p.add_argument("--samples", type=int, default=8, help="variants drawn with --draw")
    p.add_argument("--seed", type=int, default=0, help="seed of the --draw draws")
    p.add_argument("--aggregate", choices=AGGREGATES, default="mean",
                   help="over a variant set: the mean, or the CVaR (mean of the worst "
                   "--cvar-level fraction)")  # fmt: skip
    p.add_argument("--cvar-level", type=float, default=0.2, help="the CVaR's fraction")
    p.add_argument("--step", type=float, default=DEFAULT_STEP,
                   help="the exact-model central differences' step in ln p")  # fmt: skip
    p.add_argument("--width-factor", type=float, default=1.0,
                   help="smoothing widths of the forward pass: each site's steady RMS times "
                   "this")  # fmt: skip
    p.add_argument("--floor", type=float, default=DEFAULT_FLOOR,
                   help="sensitivities below this both ways are not flagged")  # fmt: skip
    p.add_argument("--top", type=int, default=20, help="rows printed (the files hold all)")
    p.add_argument("--out", help="output folder (default: runs/sensitivity/<config name>)")
    p.add_argument("--overwrite", action="store_true", help="replace files in an existing --out")
    p.add_argument("--float32", action="store_true", help="run in float32")
    p.add_argument("--allow-large", action="store_true", help="run past the size limits")
    p.set_defaults(func=cmd_sensitivity)
