"""What a fit writes: report.md / report.json, the fitted scenario config, a tuning job on
it, and the figure of logged against simulated traces with residuals."""

import copy

import numpy as np
import tomli_w

from .. import _config, _io
from .._resources import shipped_configs
from ._run import FitResult

# A fitted value whose std. error exceeds this fraction of it is named as poorly determined.
POORLY_DETERMINED = 0.5


def summary(r: FitResult) -> dict:
    prob, s = r.setup.problem, r.setup
    params = []
    undetermined = {k for g in r.undetermined for k in g}
    for k, p in enumerate(prob.fitted):
        v, se = float(r.values[k]), float(r.se[k])
        params.append(dict(
            key=p.key, start=p.init, value=v, se=None if np.isnan(se) else se,
            rel_se=None if np.isnan(se) or v == 0 else abs(se / v),
            lower=p.lower, upper=p.upper, scale="log" if p.log else "lin",
            determined=p.key not in undetermined,
            at_bound=bool(np.isclose(v, p.lower, rtol=1e-6) or np.isclose(v, p.upper, rtol=1e-6)),
        ))  # fmt: skip
    keys = [p.key for p in prob.fitted]
    data = prob.data
    if data.voltage:
        formulation = (f"replay of the logged dq voltages into the {data.axis} axis' motor "
                       "and mechanics, gyro and currents matched (each over its noise std: "
                       + ", ".join(f"{v:.3g}" for v in data.sigma) + " deg/s, A, A), "
                       "multiple shooting over windows")  # fmt: skip
    else:
        formulation = (f"replay of the logged current ({data.current}) into the {data.axis} "
                       "axis' mechanics, multiple shooting over windows")  # fmt: skip
    if data.gain:
        formulation += (f", the rate corrected by the Kalman gain {data.gain:.3g} of the "
                        "current sensor's noise")  # fmt: skip
    _, rates, fast = prob.split(r.y)
    return dict(
        log=s.log.source, config=str(s.config), axis=s.log.axis,
        formulation=formulation, replayed_current=data.current, kalman_gain=data.gain,
        samples=len(s.log), sample_period_s=s.log.dt, windows=prob.n_windows,
        params=params, correlation=dict(keys=keys, matrix=r.corr.tolist()),
        undetermined=r.undetermined, residual_sigma_deg_s=r.sigma,
        residual_rms_start_deg_s=r.rms_start, residual_rms_fit_deg_s=r.rms_fit,
        starts=r.starts, best_start=r.best,
        window_rates_deg_s=[float(x) for x in rates],
        first_window_fast_states=[float(x) for x in fast], timing=r.timing,
    )  # fmt: skip


def _g(x):
    return "-" if x is None else f"{x:.6g}"


def markdown(d: dict) -> str:
    lines = [
        f"# Fit of `{d['config']}` to `{d['log']}` ({d['axis']} axis)\n",
        f"{d['samples']} samples at {d['sample_period_s']:.6g} s; {d['formulation']} "
        f"({d['windows']} windows). Residual (simulated - logged gyro rate): RMS "
        f"{d['residual_rms_start_deg_s']:.4g} deg/s at the config's values, "
        f"{d['residual_rms_fit_deg_s']:.4g} deg/s fitted (s = {d['residual_sigma_deg_s']:.4g}).\n",
        "| key | start | fitted | std. error | rel. | bounds | scale | |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for p in d["params"]:
        note = "not determined by this log" if not p["determined"] else (
            "at a bound" if p["at_bound"] else "")
        if not note and p["rel_se"] is not None and p["rel_se"] > POORLY_DETERMINED:
            note = "poorly determined: its std. error is over half its value"
        rel = "-" if p["rel_se"] is None else f"{100 * p['rel_se']:.2g}%"
        lines.append(
            f"| {p['key']} | {p['start']:.6g} | {p['value']:.6g} | {_g(p['se'])} | {rel} | "
            f"[{p['lower']:g}, {p['upper']:g}] | {p['scale']} | {note} |"
        )
    white = ("the residuals are the Kalman filter's innovations, white" if d["kalman_gain"]
             else "white-noise residuals assumed")  # fmt: skip
    lines.append("\nStandard errors: `cov = s^2 (J^T J)^-1` at the fit (the windows' initial "
                 f"rates and first states fitted too); {white}.\n")  # fmt: skip
    if d["undetermined"]:
        lines.append("**Not determined by this log** (J^T J near-singular along these keys; "
                     "fix all but one of each group, or log a run that moves them apart):\n")
        lines += [f"- {', '.join(g)}" for g in d["undetermined"]]
        lines.append("")
    keys = d["correlation"]["keys"]
    lines += ["## Correlations\n", "| | " + " | ".join(keys) + " |",
              "|---|" + "---|" * len(keys)]  # fmt: skip
    for k, row in zip(keys, d["correlation"]["matrix"]):
        lines.append(f"| {k} | " + " | ".join(f"{v:+.3f}" for v in row) + " |")
    lines += ["\n## Starts\n", "| start | cost | steps | converged | inside bounds |",
              "|---|---|---|---|---|"]  # fmt: skip
    for i, s in enumerate(d["starts"]):
        mark = " (best)" if i == d["best_start"] else ""
        lines.append(f"| {i}{mark} | {s['cost']:.6g} | {s['steps']} | {s['converged']} | "
                     f"{s['inside_bounds']} |")  # fmt: skip
    return "\n".join(lines) + "\n"


def fitted_table(r: FitResult, name: str) -> dict:
    """The config table with the fitted values in place: a scenario config as any."""
    table = copy.deepcopy(r.setup.table)
    for p, v in zip(r.setup.problem.fitted, r.values):
        _config.set_key(table, p.key, float(v))
    old = table.get("description", "")
    table["name"] = f"{name}"
    table["description"] = (f"Fitted by jaxlos fit to {r.setup.log.source}: "
                            + ", ".join(f"{p.key} = {v:.6g}" for p, v in
                                        zip(r.setup.problem.fitted, r.values))
                            + (f". From: {old}" if old else ""))  # fmt: skip
    return table


def tune_job(scenario: str, name: str) -> dict:
    """The default tuning job with its scenarios replaced by the fitted config alone
    (stress scenarios dropped: they are other configs)."""
    job = _config.read_toml(shipped_configs() / "tune_default.toml")
    job["name"] = name
    job["description"] = f"The default tuning job on the fitted scenario {scenario}."
    job["scenario"] = [dict(config=scenario, train={
        "sim.seed": dict(low=0, high=1000000, dist="integers")})]  # fmt: skip
    job.pop("stress", None)
    job.pop("frequency", None)
    return job


def write(out, r: FitResult, name: str) -> dict:
    d = summary(r)
    _io.write_json(out / "report.json", d)
    _io.atomic_write(out / "report.md", markdown(d))
    _io.atomic_write(out / "fitted.toml", tomli_w.dumps(fitted_table(r, f"{name}_fitted")))
    _io.atomic_write(out / "tune.toml", tomli_w.dumps(tune_job("fitted.toml", f"tune_{name}")))
    figure(r, out / "traces.png")
    return d


def figure(r: FitResult, path):
    from .._plots import _save, plt

    data = r.setup.problem.data
    t = data.t
    fig, (a, b, c) = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
    a.plot(t, data.gyro, color="0.6", lw=1.5, label="logged gyro")
    a.plot(t, r.simulated_start, color="tab:orange", lw=0.8, label="simulated, config's values")
    a.plot(t, r.simulated, color="tab:blue", lw=0.8, ls="--", label="simulated, fitted")
    a.set_ylabel("rate (deg/s)")
    a.legend(fontsize=8, loc="upper right")
    a.set_title(f"{r.setup.config.name} fitted to {r.setup.log.source}")
    b.plot(t, r.simulated - data.gyro, color="tab:blue", lw=0.5)
    b.axhline(0, color="k", lw=0.5)
    b.set_ylabel("residual, fitted\n(sim - log, deg/s)")
    c.plot(t, data.iq, color="tab:green", lw=0.8)
    c.set_ylabel("logged iq (A)" if data.voltage else "replayed iq (A)")
    c.set_xlabel("time (s)")
    for ax in (a, b, c):
        for s in data.starts[1:]:
            ax.axvline(t[s], color="k", lw=0.4, ls=":")
    fig.tight_layout()
    _save(fig, path)
