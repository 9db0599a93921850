"""Bode plots of a frequency response: per controller one family of curves over the
probe amplitudes, and all controllers overlaid at each amplitude."""

import io

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .. import _io  # noqa: E402
from ..controllers import color_of, label_of  # noqa: E402


def _save(fig, path):
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, bbox_inches="tight")  # no clipped axis labels
    plt.close(fig)
    _io.atomic_write(path, buf.getvalue())
    return path


def _curve(table, controller, amp):
    sel = (table["controller"] == controller) & (table["amp"] == amp)
    order = np.argsort(table["freq_hz"][sel])
    return (table["freq_hz"][sel][order], table["gain_db"][sel][order],
            table["phase_deg"][sel][order])  # fmt: skip


def _axes(fig_cols, title):
    fig, ax = plt.subplots(2, fig_cols, figsize=(4.2 * fig_cols + 1, 6), sharex=True,
                           squeeze=False)  # fmt: skip
    fig.suptitle(title)
    return fig, ax


def _finish(ax, ylabel):
    for a in ax[1]:
        a.set_xlabel("frequency [Hz]")
    ax[0][0].set_ylabel(ylabel)
    ax[1][0].set_ylabel("phase [deg]")
    for a in ax.ravel():
        a.set_xscale("log")
        a.grid(True, which="both", alpha=0.3)


def bode_plots(p, table, summary, out) -> list:
    """bode_<input>.png (a panel per controller, a curve per amplitude) and
    bode_<input>_amp<i>.png (every controller at amplitude i)."""
    controllers = list(dict.fromkeys(table["controller"].tolist()))
    unit = summary["amp_unit"]
    gain_unit = summary["gain_unit"]
    ylabel = "magnitude [dB" + (f" of {gain_unit}]" if gain_unit else "]")
    what = f"{summary['quantity']} ({summary['signal_key']})"
    paths = []
    fig, ax = _axes(len(controllers), what)
    cmap = plt.get_cmap("viridis")
    for j, c in enumerate(controllers):
        for i, amp in enumerate(p.amps):
            f, g, ph = _curve(table, c, amp)
            col = cmap(i / max(len(p.amps) - 1, 1))
            ax[0][j].plot(f, g, "o-", ms=2.5, color=col, label=f"{amp:g} {unit}")
            ax[1][j].plot(f, ph, "o-", ms=2.5, color=col)
        ax[0][j].set_title(label_of(c))
    ax[0][0].legend(fontsize=8, title="amplitude")
    _finish(ax, ylabel)
    paths.append(_save(fig, out / f"bode_{p.input}.png"))
    for i, amp in enumerate(p.amps):
        fig, ax = _axes(1, f"{what}\namplitude {amp:g} {unit}")
        for c in controllers:
            f, g, ph = _curve(table, c, amp)
            ax[0][0].plot(f, g, "o-", ms=2.5, color=color_of(c), label=label_of(c))
            ax[1][0].plot(f, ph, "o-", ms=2.5, color=color_of(c))
        ax[0][0].legend(fontsize=8)
        _finish(ax, ylabel)
        paths.append(_save(fig, out / f"bode_{p.input}_amp{i}.png"))
    return paths
