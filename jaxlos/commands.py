"""``jaxlos simulate`` and ``jaxlos reproduce``: one scenario, or the paper's Cases 1-2."""

import time
import tomllib
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from . import _config, _io
from ._loop import simulate
from ._metrics import METRICS
from ._params import with_values
from ._resources import find_config, shipped_configs
from ._variants import common_signals
from .cli import HelpFormatter, warn_all_diverged, warn_all_saturated
from .controllers import CONTROLLERS

CONFIGS = shipped_configs()
# `reproduce` runs the paper's controllers, whatever else is registered: its claims and
# figures are the paper's.
PAPER_CONTROLLERS = ("pid", "smc", "ftc", "sosmc_ftdo")
REPRODUCE_SETS = ("pitch.controller", "yaw.controller")  # keys reproduce chooses itself


def parse_set(items, source="--set"):
    """``KEY=VALUE`` pairs (VALUE in TOML syntax) -> overrides dict."""
    out = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise _config.ConfigError(source, item, "KEY=VALUE")
        deep = f"a value nested at most {_config.MAX_DEPTH} tables or lists deep"
        try:
            out[key.strip()] = tomllib.loads(f"v = {value}")["v"]
        except tomllib.TOMLDecodeError:
            out[key.strip()] = value  # a bare word: a string
        except RecursionError:
            raise _config.ConfigError(source, key.strip(), deep) from None
        if _config.too_deep(out[key.strip()]) is not None:
            raise _config.ConfigError(source, key.strip(), deep)
    return out


def load_controllers(path, controllers, overrides=None) -> dict:
    """``path`` with each controller on both axes, validated: name -> `Params`. A name
    of None keeps the config's controllers (with ``overrides``, such as
    ``pitch.controller``), under the pitch axis' controller's name."""
    overrides = dict(overrides or {})
    params = {}
    for name in controllers:
        o = overrides
        if name is not None:
            o = dict(overrides, **{"pitch.controller": name, "yaw.controller": name})
        p = _config.load_config(path, o)
        params[name or p.pitch.controller] = p
    return params


def simulate_all(params: dict, dtype=jnp.float64) -> dict:
    # one traced run each: metrics.json keeps the sites' RMS (what widths are sized from)
    return {
        name: simulate(_cast(p, dtype), trace_every=1, sites=True) for name, p in params.items()
    }


def _cast(params, dtype):
    from ._params import cast

    return cast(params, dtype)


def _traces(result):
    tr = jax.tree_util.tree_map(np.asarray, result.traces)
    return {f: getattr(tr, f) for f in tr.__dataclass_fields__}


def metrics_table(metrics: dict) -> str:
    """Markdown table: one row per controller and axis."""
    names = [m for m in METRICS if any(m in a for c in metrics.values() for a in c.values())]
    lines = ["| controller | axis | " + " | ".join(names) + " |"]
    lines.append("|" + "---|" * (len(names) + 2))
    for ctrl, axes in metrics.items():
        for axis, m in axes.items():
            cells = [_fmt(m.get(k)) for k in names]
            lines.append(f"| {ctrl} | {axis} | " + " | ".join(cells) + " |")
    units = ", ".join(f"{k} [{METRICS[k][0]}]" for k in names if METRICS[k][0])
    return "\n".join(lines) + f"\n\nUnits: {units}.\n"


def _fmt(v):
    if v is None:
        return "-"
    v = float(v)
    if not np.isfinite(v):
        return "nan"
    return f"{v:.4g}"


def _floats(metrics):
    return {
        c: {a: {k: float(v) for k, v in m.items()} for a, m in axes.items()}
        for c, axes in metrics.items()
    }


def _count(results: dict, metric, test) -> int:
    """How many runs have ``test(metric)`` on some axis."""
    return sum(
        any(bool(np.any(test(np.asarray(m[metric])))) for m in r.metrics.values())
        for r in results.values()
    )


def _warn(command, results, what="run"):
    """Say so when every run diverged, or held its command at the limit throughout."""
    n = len(results)
    warn_all_diverged(command, _count(results, "diverged", lambda x: x > 0), n, what)
    warn_all_saturated(command, _count(results, "saturated_fraction", lambda x: x >= 1), n,
                       what)  # fmt: skip


def check_float32(params: dict, source="--float32"):
    """A finite value past float32's range would run as inf: refused, naming the field."""
    big = float(np.finfo(np.float32).max)
    for p in params.values():
        for path, x in jax.tree_util.tree_leaves_with_path(p):
            x = np.asarray(x)
            if x.dtype.kind == "f" and np.any(np.isfinite(x) & (np.abs(x) > big)):
                name = jax.tree_util.keystr(path, simple=True, separator=".")
                raise _config.ConfigError(
                    source, name, f"values float32 can hold (|x| <= {big:.3g}; the field's "
                    "SI value, from its config key)", float(np.max(np.abs(x))),
                )  # fmt: skip


def _write_run(out, results, params, title):
    from . import _plots  # here: matplotlib is slow to load, and each start imports this module

    for old in [*out.glob("rate_*.png"), *out.glob("iq_*.png"), *out.glob("dhat_*.png")]:
        old.unlink()  # --overwrite: no figure of an earlier run beside these metrics
    metrics = _floats({c: r.metrics for c, r in results.items()})
    _io.write_json(out / "metrics.json", metrics)
    _io.atomic_write(out / "metrics.md", f"# {title}\n\n" + metrics_table(metrics))
    traces = {c: _traces(r) for c, r in results.items()}
    _io.write_npz(
        out / "traces.npz", **{f"{c}.{k}": v for c, tr in traces.items() for k, v in tr.items()}
    )
    first = next(iter(params.values()))
    steady = float(first.sim.steady_start)
    for k, axis in enumerate(first.axes):
        _plots.rate_figure(
            traces, k, axis, f"{title}: {axis} rate", out / f"rate_{axis}.png", steady
        )
        _plots.current_figure(traces, k, axis, f"{title}: {axis} current", out / f"iq_{axis}.png")
        for c, tr in traces.items():
            if CONTROLLERS[c].has_observer:
                _plots.disturbance_figure(
                    tr, k, axis, f"{title}: {axis} disturbance estimate ({c})",
                    out / f"dhat_{axis}_{c}.png",
                )  # fmt: skip
    return metrics, traces


def cmd_simulate(args):
    path = find_config(args.config)
    overrides = parse_set(args.set)
    table = _config.read_toml(path)
    if args.controller:
        for key in ("pitch.controller", "yaw.controller"):
            if key in overrides:
                raise _config.ConfigError(
                    "--set", key, "one way to choose the controller: --controller or --set"
                )
    if args.controller == "all":
        controllers = list(CONTROLLERS)
    elif args.controller:
        controllers = [args.controller]
    else:
        controllers = [None]  # the config's, after --set
    out = Path(args.out or f"runs/simulate/{path.stem}")
    dtype = jnp.float32 if args.float32 else jnp.float64
    t0 = time.perf_counter()
    params = load_controllers(path, controllers, overrides)
    from ._sizes import check_simulate

    check_simulate(params, path, args.allow_large)
    if args.float32:
        check_float32(params)
    log_axis = _check_log_args(args, params)
    # the folder is claimed (checked, locked) before anything compiles
    with _io.claim_out_dir(out, overwrite=args.overwrite) as (out, _):
        results = simulate_all(params, dtype)
        metrics, traces = _write_run(out, results, params, table.get("name", path.stem))
        if args.log:
            first = next(iter(params.values()))
            write_run_log(args.log, first, next(iter(traces.values())), log_axis, args.log_every)
    print(metrics_table(metrics))
    _warn("simulate", results)
    log = f", {args.log}" if args.log else ""
    print(f"wrote {out}/ (metrics.json, metrics.md, traces.npz, *.png{log}) "
          f"in {time.perf_counter() - t0:.1f} s")  # fmt: skip


def _check_log_args(args, params):
    """--log's settings, checked before anything compiles; returns the logged axis."""
    if not args.log:
        return None
    from .fit._log import check_log_path

    check_log_path(args.log)
    if len(params) > 1:
        raise _config.ConfigError("--log", args.log, "one controller (a log holds one run)")
    p = next(iter(params.values()))
    axis = args.log_axis or p.axes[-1]
    if axis not in p.axes:
        raise _config.ConfigError("--log-axis", axis, "a simulated axis: " + ", ".join(p.axes))
    if args.log_every < 1 or p.sim.n_rate % args.log_every:
        raise _config.ConfigError(
            "--log-every", str(args.log_every),
            f"a whole number >= 1 dividing the {p.sim.n_rate} rate-loop samples",
        )  # fmt: skip
    return axis


def write_run_log(path, params, traces, axis, every=1):
    """The log `simulate --log` writes: one run's traces (`StepOutputs` fields as arrays)
    on ``axis``, with the base rates of ``params``, every ``every``-th sample."""
    from ._signals import value
    from .fit._log import DEG, log_columns, write_log

    t = jnp.asarray(traces["time"])
    base = np.stack(
        [np.asarray(jax.vmap(lambda tt, s=s: value(s, tt))(t)) for s in
         (params.base.p, params.base.q, params.base.r)], axis=1,
    ) * DEG  # fmt: skip
    cols = log_columns(traces, params.axes.index(axis), base, every)
    write_log(path, cols, axis)


CLAIMS = """\
| claim of the paper | case | measured here | holds |
|---|---|---|---|
"""


def claims(metrics_by_case: dict, extra: dict) -> str:
    """The paper's claims, checked as comparisons on this run's metrics."""
    rows = []
    for case, metrics in metrics_by_case.items():
        rms = {c: m["pitch"]["rms_error_deg_s"] for c, m in metrics.items()}
        best = min(rms, key=rms.get)
        rows.append(
            ("SOSMC+FTDO has the lowest steady RMS rate error", case,
             ", ".join(f"{c} {v:.4g}" for c, v in rms.items()) + " deg/s",
             best == "sosmc_ftdo")
        )  # fmt: skip
        for key, what, unit in (
            ("chattering", "total variation of iq* per s", "A/s"),
            ("rate_ripple_deg_s", "RMS sample-to-sample change of the rate error", "deg/s"),
        ):
            chat = {c: m["pitch"][key] for c, m in metrics.items()}
            rows.append(
                (f"SMC ripples most ({key} = {what})", case,
                 ", ".join(f"{c} {v:.4g}" for c, v in chat.items()) + f" {unit}",
                 max(chat, key=chat.get) == "smc")
            )  # fmt: skip
    for case, (l15, lbig, L) in extra.items():
        rows.append(
            (f"FTDO estimates the disturbance (Table I L = 15 vs L = {L:g})", case,
             f"steady RMS of d_hat - d: {l15:.3g} (L=15), {lbig:.3g} (L={L:g}) rad/s^2",
             lbig < l15)
        )  # fmt: skip
    body = "".join(f"| {a} | {b} | {c} | {'yes' if d else 'no'} |\n" for a, b, c, d in rows)
    return CLAIMS + body


def cmd_reproduce(args):
    out = Path(args.out)
    cases = {"case1": CONFIGS / "case1.toml", "case2": CONFIGS / "case2.toml"}
    overrides = parse_set(args.set)
    for key in REPRODUCE_SETS:  # reproduce sets these itself: a --set would be ignored
        if key in overrides:
            raise _config.ConfigError(
                "--set", key, "a key that reproduce leaves to the configs (it runs the "
                f"paper's four controllers: {', '.join(PAPER_CONTROLLERS)})", overrides[key],
            )  # fmt: skip
    from ._sizes import check_simulate

    runs = _reproduce_runs(cases, overrides)  # loaded and checked: nothing compiled yet
    for case, path in cases.items():
        # each case runs its four controllers twice (noisy, noise-free), then one again
        check_simulate(runs[case, "noisy"], path, args.allow_large, repeats=2.25)
    with _io.claim_out_dir(out, overwrite=args.overwrite) as (out, _):
        _reproduce(out, runs)


# Observer with Table I's L against an L that bounds d's second derivative.
OBSERVER_L = 60.0


def _reproduce_runs(cases, overrides) -> dict:
    """``(case, run)`` -> controller -> `Params`: each case noisy, noise-free, and the
    observer's run at `OBSERVER_L`, all on one compiled loop per controller. The
    noise-free runs are the noisy ones with the gyro's std set to 0 (its draws times
    zero: the numbers of a run without draws), and the cases' disturbances, which have
    different terms, are padded to common ones (terms that add nothing)."""
    loaded = {case: load_controllers(path, PAPER_CONTROLLERS, overrides)
              for case, path in cases.items()}  # fmt: skip
    for name in PAPER_CONTROLLERS:
        for case, p in zip(cases, common_signals([loaded[c][name] for c in cases])):
            loaded[case][name] = p
    runs = {}
    for case, noisy in loaded.items():
        quiet = {n: with_values(p, {"sim.gyro_std": 0.0}) for n, p in noisy.items()}
        runs[case, "noisy"], runs[case, "noise_free"] = noisy, quiet
        runs[case, "observer"] = {
            "sosmc_ftdo": with_values(quiet["sosmc_ftdo"], {"pitch.gains.L": OBSERVER_L})
        }
    return runs


def _reproduce(out, runs):
    from . import _plots  # as in _write_run

    t0 = time.perf_counter()
    figs = {"case1": (2, 3, 4), "case2": (5, 6, 7)}
    all_metrics, noise_free, observer = {}, {}, {}
    cases = list(dict.fromkeys(case for case, _ in runs))
    for case in cases:
        params = runs[case, "noisy"]
        results = simulate_all(params)
        sub = out / case
        sub.mkdir(exist_ok=True)
        metrics, traces = _write_run(sub, results, params, f"Paper {case}")
        _warn("reproduce", results, f"run of {case}")
        all_metrics[case] = metrics
        fd, fr, fi = figs[case]
        steady = float(params["pid"].sim.steady_start)
        _plots.disturbance_figure(
            traces["sosmc_ftdo"], 0, "pitch",
            f"Fig. {fd} ({case}): disturbance estimate d_hat (SOSMC+FTDO)", out / f"fig{fd}.png",
        )  # fmt: skip
        _plots.rate_figure(
            traces, 0, "pitch", f"Fig. {fr} ({case}): pitch rate q_a, four controllers",
            out / f"fig{fr}.png", steady,
        )  # fmt: skip
        _plots.current_figure(
            traces, 0, "pitch", f"Fig. {fi} ({case}): q-axis current, four controllers",
            out / f"fig{fi}.png",
        )  # fmt: skip
        clean = simulate_all(runs[case, "noise_free"])
        noise_free[case] = _floats({c: r.metrics for c, r in clean.items()})
        obs = simulate_all(runs[case, "observer"])
        observer[case] = (
            noise_free[case]["sosmc_ftdo"]["pitch"]["dhat_rms_error"],
            float(obs["sosmc_ftdo"].metrics["pitch"]["dhat_rms_error"]),
            OBSERVER_L,
        )
    report = ["# Reproduction of the paper's Cases 1 and 2\n"]
    for case in cases:
        report.append(f"## {case}, gyro noise as configured\n\n" + metrics_table(all_metrics[case]))
        report.append(f"## {case}, noise-free\n\n" + metrics_table(noise_free[case]))
    report.append("## The paper's claims, noise as configured\n\n" + claims(all_metrics, observer))
    report.append("## The paper's claims, noise-free\n\n" + claims(noise_free, observer))
    text = "\n".join(report)
    _io.atomic_write(out / "metrics.md", text)
    _io.write_json(out / "metrics.json", {"noisy": all_metrics, "noise_free": noise_free})
    print(text)
    print(f"wrote {out}/ (fig2..fig7.png, metrics.md, metrics.json, case1/, case2/) "
          f"in {time.perf_counter() - t0:.1f} s")  # fmt: skip


def register_simulate(sub):
    p = sub.add_parser(
        "simulate", help="run one scenario config for one controller or every registered one",
        formatter_class=HelpFormatter,
    )  # fmt: skip
    p.add_argument(
        "config", help="scenario TOML, e.g. configs/case2.toml (a shipped one by its name)"
    )
    p.add_argument(
        "--controller", choices=[*CONTROLLERS, "all"],
        help="rate controller on every axis, or all of them (default: the config's)",
    )  # fmt: skip
    p.add_argument("--out", help="output folder (default: runs/simulate/<config name>)")
    p.add_argument("--overwrite", action="store_true", help="replace files in an existing --out")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a config value, e.g. --set noise.gyro_std_deg_s=0")  # fmt: skip
    p.add_argument("--float32", action="store_true", help="simulate in float32")
    p.add_argument("--log", metavar="FILE",
                   help="also write the run as a measured log (.csv or .npz, docs/logs.md), "
                   "for jaxlos fit")  # fmt: skip
    p.add_argument("--log-axis", help="the logged axis (default: pitch)")
    p.add_argument("--log-every", type=int, default=1,
                   help="keep every n-th rate-loop sample in the log")  # fmt: skip
    p.add_argument("--allow-large", action="store_true",
                   help="run past the size limits (steps, traces, delay line)")  # fmt: skip
    p.set_defaults(func=cmd_simulate)


def register_reproduce(sub):
    p = sub.add_parser(
        "reproduce", help="all four controllers on the paper's Cases 1 and 2: Figs. 2-7 + table",
        formatter_class=HelpFormatter,
    )  # fmt: skip
    p.add_argument("--out", default="runs/reproduce", help="output folder")
    p.add_argument("--overwrite", action="store_true", help="replace files in an existing --out")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a value of both cases' configs (not the controllers: "
                   "reproduce runs the paper's four)")  # fmt: skip
    p.add_argument("--allow-large", action="store_true",
                   help="run past the size limits (steps, traces, delay line)")  # fmt: skip
    p.set_defaults(func=cmd_reproduce)
