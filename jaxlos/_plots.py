"""Figures of single runs: rate response, current, disturbance estimate (paper Figs. 2-7)."""

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ._io import atomic_write  # noqa: E402
from .controllers import color_of, label_of  # noqa: E402

DEG = 180.0 / np.pi


def _finite(x):
    """``x`` with inf as NaN: a diverged run's curve stops where it left the numbers."""
    x = np.asarray(x, dtype=float)
    return np.where(np.isfinite(x), x, np.nan)


def _set_ylim(ax, lo, hi):
    """Limits only where the data gave finite ones (else matplotlib's own)."""
    if np.isfinite(lo) and np.isfinite(hi) and hi > lo:
        ax.set_ylim(lo, hi)


def _save(fig, path):
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    atomic_write(path, buf.getvalue())


def rate_figure(traces: dict, axis_index: int, axis_name: str, title: str, path, steady_start):
    """Rate response of each controller: the whole run and a zoom on the steady error."""
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(8, 6.5), sharex=True)
    for name, tr in traces.items():
        t = tr["time"]
        style = dict(color=color_of(name), label=label_of(name))
        top.plot(t, _finite(DEG * tr["rate"][:, axis_index]), lw=1, **style)
        err = _finite(DEG * (tr["rate"][:, axis_index] - tr["rate_ref"][:, axis_index]))
        bottom.plot(t, err, lw=0.8, **style)
    first = next(iter(traces.values()))
    top.plot(first["time"], DEG * first["rate_ref"][:, axis_index], "k--", lw=1, label="reference")
    top.set_ylabel(f"{axis_name} rate (deg/s)")
    top.set_title(title)
    top.legend(loc="lower right", fontsize=8)
    steady = first["time"] >= steady_start
    errors = [
        _finite(DEG * (tr["rate"][steady, axis_index] - tr["rate_ref"][steady, axis_index]))
        for tr in traces.values()
    ]
    span = max((np.nanmax(np.abs(e)) for e in errors if np.any(np.isfinite(e))), default=np.nan)
    _set_ylim(bottom, -1.2 * span, 1.2 * span)
    bottom.axhline(0, color="k", lw=0.5)
    bottom.set_ylabel("rate error w - w_ref (deg/s)\n(zoom on the steady window)")
    bottom.set_xlabel("time (s)")
    fig.tight_layout()
    _save(fig, path)


def current_figure(traces: dict, axis_index: int, axis_name: str, title: str, path):
    """q-axis current under each controller, one panel each (paper Figs. 4 and 7)."""
    n = len(traces)
    fig, axes = plt.subplots(n, 1, figsize=(8, 1.9 * n + 0.8), sharex=True, squeeze=False)
    for ax, (name, tr) in zip(axes[:, 0], traces.items()):
        t = tr["time"]
        ax.plot(t, _finite(tr["iq_cmd"][:, axis_index]), color="0.6", lw=0.6, label="command iq*")
        ax.plot(t, _finite(tr["i_q"][:, axis_index]), color=color_of(name), lw=0.8,
                label="current iq")  # fmt: skip
        ax.set_ylabel(f"{label_of(name)}\niq (A)")
        ax.legend(loc="upper right", fontsize=7)
    axes[0, 0].set_title(title)
    axes[-1, 0].set_xlabel("time (s)")
    fig.tight_layout()
    _save(fig, path)


def disturbance_figure(tr: dict, axis_index: int, axis_name: str, title: str, path):
    """FTDO estimate against the smooth part of the lumped disturbance (paper Figs. 2, 5)."""
    fig, ax = plt.subplots(figsize=(8, 3.8))
    t = tr["time"]
    d_true = _finite(tr["d_true"][:, axis_index])
    ax.plot(t, d_true, "k", lw=1.2, label="d (smooth part, from the plant)")
    ax.plot(t, _finite(tr["d_hat"][:, axis_index]), "tab:red", lw=0.8, label="FTDO estimate d_hat")
    if np.any(np.isfinite(d_true)):
        lo, hi = np.nanpercentile(d_true, [1, 99])
        pad = 0.5 * (hi - lo) + 1.0
        _set_ylim(ax, lo - pad, hi + pad)
    ax.set_ylabel(f"{axis_name} disturbance (rad/s^2)")
    ax.set_xlabel("time (s)")
    ax.set_title(title)
    ax.legend(fontsize=8)
    fig.tight_layout()
    _save(fig, path)
