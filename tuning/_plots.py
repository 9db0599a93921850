"""Figures of a tuning run: convergence, and held-out rate responses before / after."""

import io

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from jaxlos.internal import atomic_write  # noqa: E402

DEG = 180.0 / np.pi
STYLE = {"initial": dict(color="tab:gray", label="initial gains"),
         "tuned": dict(color="tab:red", label="tuned")}  # fmt: skip


def _save(fig, path):
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    atomic_write(path, buf.getvalue())


def _column(history, key):
    return np.array([np.nan if r.get(key, "") == "" else float(r[key]) for r in history])


def convergence(result, path):
    """Loss per step (smoothed surrogate for gradients, best candidate for CMA-ES) and the
    exact-model training objective, with the smoothing factor / sigma and the gradient norm."""
    h = result.history
    step = _column(h, "step")
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(8, 6.5), sharex=True)
    if result.method == "grad":
        top.plot(step, _column(h, "loss"), color="tab:blue", lw=1, label="smoothed objective")
    else:
        top.plot(step, _column(h, "loss"), color="tab:blue", lw=1, label="generation best")
        top.plot(step, _column(h, "mean_loss"), color="tab:cyan", lw=0.8, label="generation mean")
    exact = _column(h, "exact")
    ok = np.isfinite(exact)
    start = result.screen["best"] if result.screen else result.exact_initial
    top.plot(np.r_[0, step[ok]], np.r_[start, exact[ok]], "o-", color="tab:red", ms=3, lw=1,
             label="exact model")  # fmt: skip
    top.plot([0], [result.exact_initial], "D", color="tab:gray", ms=5, label="initial gains")
    if result.screen:
        label = f"start: best of {result.screen['candidates']} screened (exact)"
        top.plot([0], [result.screen["best"]], "s", color="tab:orange", ms=6, label=label)
    skipped = _column(h, "skipped") > 0
    if skipped.any():
        top.plot(step[skipped], np.zeros(skipped.sum()) + np.nanmin(exact), "x", color="k",
                 label="skipped (non-finite)")  # fmt: skip
    for i, r in enumerate(getattr(result, "restarts", [])):
        top.axvline(
            r[0],  # (step, the chains sent back)
            color="tab:red",
            ls=":",
            lw=0.8,
            label="worse: back to its best, optimizer restarted" if i == 0 else None,
        )
    top.set_yscale("log")
    top.set_ylabel("training objective")
    top.set_title(f"Convergence ({result.method}); result from step {result.selected_step}")
    top.legend(fontsize=8)
    if result.method == "grad":
        bottom.semilogy(step, _column(h, "grad_norm"), color="tab:purple", lw=1,
                        label="gradient norm")  # fmt: skip
        twin = bottom.twinx()
        twin.semilogy(step, _column(h, "factor"), color="tab:green", lw=1, label="factor (right)")
        twin.set_ylabel("smoothing factor", color="tab:green")
        lines = bottom.get_lines() + twin.get_lines()
        bottom.legend(lines, [ln.get_label() for ln in lines], loc="upper right", fontsize=8)
    else:
        bottom.semilogy(step, _column(h, "sigma"), color="tab:purple", lw=1, label="CMA-ES sigma")
        bottom.legend(loc="upper right", fontsize=8)
    bottom.set_xlabel("step" if result.method == "grad" else "generation")
    fig.tight_layout()
    _save(fig, path)


def rate_response(traces: dict, row: int, k: int, axis: str, title: str, path, steady_start):
    """Rate and rate error of one held-out variant (batch row ``row``, axis index ``k``),
    initial against tuned gains."""
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(8, 6.5), sharex=True)
    span = 0.0
    for label, tr in traces.items():
        t = np.asarray(tr.time[row])
        rate, ref = DEG * tr.rate[row][:, k], DEG * tr.rate_ref[row][:, k]
        top.plot(t, rate, lw=1, **STYLE[label])
        err = rate - ref
        bottom.plot(t, err, lw=0.7, **STYLE[label])
        steady = t >= steady_start
        span = max(span, float(np.max(np.abs(err[steady]))) if steady.any() else 0.0)
    top.plot(t, ref, "k--", lw=1, label="reference")
    top.set_ylabel(f"{axis} rate (deg/s)")
    top.set_title(title)
    top.legend(loc="lower right", fontsize=8)
    if span > 0 and np.isfinite(span):
        bottom.set_ylim(-1.2 * span, 1.2 * span)
    bottom.axvspan(steady_start, t[-1], color="0.93", zorder=-1, label="steady window")
    bottom.axhline(0, color="k", lw=0.5)
    bottom.set_ylabel("rate error w - w_ref (deg/s)\n(zoom on the steady window)")
    bottom.set_xlabel("time (s)")
    bottom.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    _save(fig, path)


def widths(history: list, sites: tuple, path):
    """The smoothing widths over the run (`tuning._runner.follow_widths`'s records): one
    panel per site, one line per scenario, log scale."""
    scenarios = list(history[0]["widths"])
    used = [k for k in sites if any(r["widths"][n][k] > 0 for r in history for n in scenarios)]
    cols = min(3, max(1, len(used)))
    rows = -(-max(1, len(used)) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 2.4 * rows), squeeze=False)
    step = np.arange(len(history))
    for ax, k in zip(axes.flat, used):
        for n in scenarios:
            ax.semilogy(step, [r["widths"][n][k] for r in history], ".-", lw=1, label=n)
        ax.set_title(k, fontsize=9)
        ax.set_xticks(step, [str(r["step"]) for r in history], fontsize=6)
    for ax in list(axes.flat)[len(used):]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=6)
    fig.supxlabel("step of each setting (0: initial gains, then the screen's best)", fontsize=8)
    fig.tight_layout()
    _save(fig, path)
