"""Pictures of a sweep: heatmaps of a metric over two grid axes (one panel per
controller), the win map (which controller has the lowest metric where), metric curves
for 1-D sweeps and distribution curves for Monte Carlo-only sweeps.

Diverged variants count as +inf: a cell whose reduced value is infinite is drawn grey.
"""

import io
import textwrap

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import ListedColormap, LogNorm, Normalize  # noqa: E402
from matplotlib.patches import Patch  # noqa: E402

from .. import _io  # noqa: E402
from .._metrics import METRICS  # noqa: E402
from ..controllers import color_of, label_of  # noqa: E402

DIVERGED = "0.8"
REDUCE = {"mean": np.mean, "median": np.median, "max": np.max, "min": np.min}


def _save(fig, path):
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    _io.atomic_write(path, buf.getvalue())
    return path


def axis_label(axis) -> str:
    """``label [unit]`` of a grid axis or draw, with units guessed from the key."""
    key = axis.key
    label = axis.label or key
    unit = axis.unit
    if unit is None:
        if key.endswith("_deg_s") or "_deg_s." in key:
            unit = "deg/s"
        elif key.endswith(("_hz", "freq_hz")):
            unit = "Hz"
        elif "load_torque" in key:
            unit = "N m"
        elif key.endswith("inertia_scale"):
            unit = "x nominal"
    return f"{label} [{unit}]" if unit else label


def metric_label(name: str) -> str:
    metric = name.rpartition(".")[2]
    unit, what = METRICS[metric]
    return f"{what} [{unit}]" if unit else what


def _edges(values, log):
    v = np.log(values) if log else np.asarray(values, float)
    if len(v) == 1:
        mid = np.array([v[0] - 0.5, v[0] + 0.5]) if not log else v[0] + np.array([-0.1, 0.1])
    else:
        inner = (v[1:] + v[:-1]) / 2
        mid = np.concatenate([[2 * v[0] - inner[0]], inner, [2 * v[-1] - inner[-1]]])
    return np.exp(mid) if log else mid


def _is_log(axis):
    return axis.spacing == "log"


def cube(variants, table, metric, reduce, keep):
    """``(controllers, values)``: the metric per controller over the grid axes in
    ``keep`` (positions), reduced over the samples and the other grid axes."""
    controllers = list(dict.fromkeys(table["controller"].tolist()))
    m = np.asarray(table[metric], float).copy()
    m[np.asarray(table["diverged"], bool)] = np.inf
    shape = (len(controllers), *variants.grid_shape, variants.samples)
    m = m.reshape(shape)
    drop = tuple(1 + i for i in range(len(variants.grid_shape)) if i not in keep) + (
        len(shape) - 1,
    )
    with np.errstate(invalid="ignore"):
        m = REDUCE[reduce](m, axis=drop)
    order = [list(keep).index(i) for i in sorted(keep)]
    m = np.moveaxis(m, [1 + o for o in range(len(keep))], [1 + k for k in order])
    return controllers, m


def _norm(values, log):
    finite = values[np.isfinite(values)]
    if finite.size == 0:
        return Normalize(0, 1)
    if log and np.all(finite > 0):
        lo, hi = finite.min(), finite.max()
        return LogNorm(lo, hi if hi > lo else lo * 10)
    lo, hi = finite.min(), finite.max()
    return Normalize(lo, hi if hi > lo else lo + 1)


def _ticks(ax, xa, ya):
    """Plain-number ticks on log axes (1, 2, 5 per decade when it spans few decades);
    explicit lists of a few values get their own tick labels."""
    for a, axis in ((xa, ax.xaxis), (ya, ax.yaxis)):
        if a is not None and _is_log(a):
            decades = np.log10(a.values.max() / a.values.min())
            subs = (1.0, 2.0, 5.0) if decades < 2.5 else (1.0,)
            axis.set_major_locator(matplotlib.ticker.LogLocator(10, subs=subs))
            axis.set_major_formatter(matplotlib.ticker.FuncFormatter(lambda v, _: f"{v:g}"))
            axis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        if a is not None and a.explicit and len(a.values) <= 10:
            axis.set_ticks(np.sort(a.values), labels=[f"{v:g}" for v in np.sort(a.values)])
            axis.set_minor_locator(matplotlib.ticker.NullLocator())
            if a is xa and max(len(f"{v:g}") for v in a.values) * len(a.values) > 30:
                ax.tick_params(axis="x", labelrotation=45, labelsize=8)


def _marks(ax, xa, ya):
    for a, line in ((xa, ax.axvline), (ya, ax.axhline)):
        if a.mark is not None:
            line(a.mark, color="w", ls="--", lw=1.2)
            line(a.mark, color="k", ls=":", lw=1.2, label=a.mark_label or f"{a.mark:g}")


def heatmap(spec, variants, table, metric, xa, ya, path):
    """One panel per controller: the metric over (x, y), a shared colour scale."""
    grid = list(spec.grid)
    keep = (grid.index(xa), grid.index(ya))
    controllers, m = cube(variants, table, metric, spec.plot.reduce, keep)
    xs, ys = np.argsort(xa.values), np.argsort(ya.values)
    m = m[:, xs][:, :, ys]
    xe, ye = _edges(xa.values[xs], _is_log(xa)), _edges(ya.values[ys], _is_log(ya))
    shown = [i for i in range(len(controllers)) if not np.all(np.isnan(m[i]))]
    norm = _norm(m[shown], spec.plot.log_color)
    cmap = plt.get_cmap("viridis").with_extremes(bad=DIVERGED)
    n = len(shown)
    fig = plt.figure(figsize=(3.2 * n + 1.8, 3.9), layout="constrained")
    axes = fig.subplots(1, n, squeeze=False, sharey=True)[0]
    mesh = None
    for ax, i in zip(axes, shown):
        vals = np.ma.masked_invalid(m[i].T)
        mesh = ax.pcolormesh(xe, ye, vals, cmap=cmap, norm=norm, shading="flat")
        bad = int(np.sum(~np.isfinite(m[i])))
        ax.set_title(
            label_of(controllers[i]) + (f" ({bad} cells diverged)" if bad else ""), fontsize=9
        )
        ax.set_xscale("log" if _is_log(xa) else "linear")
        ax.set_yscale("log" if _is_log(ya) else "linear")
        ax.set_xlabel(axis_label(xa))
        _marks(ax, xa, ya)
        _ticks(ax, xa, ya)
    axes[0].set_ylabel(axis_label(ya))
    if any(a.mark is not None for a in (xa, ya)):
        axes[-1].legend(fontsize=7, loc="lower right", framealpha=0.7)
    bar = fig.colorbar(mesh, ax=list(axes), shrink=0.95, pad=0.02)
    bar.set_label(textwrap.fill(metric_label(metric), 40), fontsize=8)
    bar.ax.set_xlabel("grey:\ndiverged", fontsize=7)
    fig.suptitle(f"{spec.name}: {metric} ({_reduction(spec, variants, keep)})", fontsize=10)
    return _save(fig, path)


def _reduction(spec, variants, keep):
    over = [a.key for i, a in enumerate(spec.grid) if i not in keep]
    if variants.samples > 1:
        over.append(f"{variants.samples} Monte Carlo samples")
    return f"{spec.plot.reduce} over " + ", ".join(over) if over else "one run per cell"


def winmap(spec, variants, table, metric, xa, ya, path):
    """Which controller has the lowest metric in each cell (grey: all diverged)."""
    grid = list(spec.grid)
    keep = (grid.index(xa), grid.index(ya))
    controllers, m = cube(variants, table, metric, spec.plot.reduce, keep)
    xs, ys = np.argsort(xa.values), np.argsort(ya.values)
    m = np.where(np.isnan(m), np.inf, m)[:, xs][:, :, ys]
    best = np.argmin(m, axis=0)
    best = np.where(np.all(~np.isfinite(m), axis=0), len(controllers), best)
    colors = [color_of(c) for c in controllers] + [DIVERGED]
    xe, ye = _edges(xa.values[xs], _is_log(xa)), _edges(ya.values[ys], _is_log(ya))
    fig, ax = plt.subplots(figsize=(7.0, 4.6))
    ax.pcolormesh(
        xe,
        ye,
        best.T,
        cmap=ListedColormap(colors),
        vmin=-0.5,
        vmax=len(controllers) + 0.5,
        shading="flat",
    )
    ax.set_xscale("log" if _is_log(xa) else "linear")
    ax.set_yscale("log" if _is_log(ya) else "linear")
    ax.set_xlabel(axis_label(xa))
    ax.set_ylabel(axis_label(ya))
    _marks(ax, xa, ya)
    _ticks(ax, xa, ya)
    cells = best.size
    handles = [
        Patch(color=colors[i], label=f"{label_of(c)} ({100 * np.mean(best == i):.0f}% of cells)")
        for i, c in enumerate(controllers)
    ]
    if np.any(best == len(controllers)):
        handles.append(Patch(color=DIVERGED, label="all diverged"))
    handles += [h for h in ax.get_legend_handles_labels()[0]]
    ax.legend(
        handles=handles,
        loc="upper left",
        bbox_to_anchor=(1.01, 1),
        fontsize=8,
        title="lowest metric",
        title_fontsize=8,
        frameon=False,
    )
    ax.set_title(
        f"{spec.name}: lowest {metric}\n({_reduction(spec, variants, keep)}, {cells} cells)",
        fontsize=9,
    )
    fig.tight_layout()
    return _save(fig, path)


def curves(spec, variants, table, metric, xa, path):
    """The metric against one grid axis, per controller (median and 10-90% band over
    Monte Carlo samples); diverged points marked at the top."""
    grid = list(spec.grid)
    i = grid.index(xa)
    controllers = list(dict.fromkeys(table["controller"].tolist()))
    m = np.asarray(table[metric], float).copy()
    div = np.asarray(table["diverged"], bool)
    m[div] = np.inf
    m = m.reshape(len(controllers), *variants.grid_shape, variants.samples)
    m = np.moveaxis(m, 1 + i, 1).reshape(len(controllers), len(xa.values), -1)
    order = np.argsort(xa.values)
    x = xa.values[order]
    fig, ax = plt.subplots(figsize=(6.8, 4.2))
    any_div = False
    for k, c in enumerate(controllers):
        v = m[k][order]
        if np.all(np.isnan(v)):
            continue
        color = color_of(c)
        with np.errstate(invalid="ignore"):
            mid = REDUCE[spec.plot.reduce](v, axis=1)
        ok = np.isfinite(mid)
        ax.plot(x[ok], mid[ok], "o-", ms=3, color=color, label=label_of(c))
        if v.shape[1] > 1:
            vf = np.where(np.isfinite(v), v, np.nan)
            lo, hi = np.nanpercentile(vf, 10, axis=1), np.nanpercentile(vf, 90, axis=1)
            ax.fill_between(x, lo, hi, color=color, alpha=0.2, lw=0)
        if np.any(~ok):
            any_div = True
            ax.plot(
                x[~ok],
                np.ones((~ok).sum()),
                "x",
                color=color,
                ms=7,
                transform=ax.get_xaxis_transform(),
                clip_on=False,
            )
    ax.set_xscale("log" if _is_log(xa) else "linear")
    finite = m[np.isfinite(m)]
    if spec.plot.log_color and finite.size and np.all(finite > 0):
        ax.set_yscale("log")
    if xa.mark is not None:
        ax.axvline(xa.mark, color="k", ls=":", lw=1, label=xa.mark_label or f"{xa.mark:g}")
    ax.set_xlabel(axis_label(xa))
    _ticks(ax, xa, None)
    ax.set_ylabel(metric_label(metric), fontsize=8)
    note = " (x at top: diverged)" if any_div else ""
    ax.set_title(f"{spec.name}: {metric} ({_reduction(spec, variants, (i,))}){note}", fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return _save(fig, path)


def distribution(spec, variants, table, metric, path):
    """Monte Carlo only: the empirical CDF of the metric per controller."""
    controllers = list(dict.fromkeys(table["controller"].tolist()))
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    finite_all = []
    for c in controllers:
        sel = table["controller"] == c
        v = np.asarray(table[metric], float)[sel]
        div = np.asarray(table["diverged"], bool)[sel]
        v = np.sort(v[~div & np.isfinite(v)])
        if v.size == 0:
            continue
        finite_all.append(v)
        frac = np.arange(1, v.size + 1) / sel.sum()
        label = f"{label_of(c)} ({div.sum()} diverged)" if div.any() else label_of(c)
        ax.step(v, frac, where="post", color=color_of(c), label=label)
    if finite_all and spec.plot.log_color and all(np.all(v > 0) for v in finite_all):
        ax.set_xscale("log")
    ax.set_xlabel(metric_label(metric), fontsize=8)
    ax.set_ylabel("fraction of variants at or below")
    ax.set_ylim(0, 1.02)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(f"{spec.name}: {metric} over {variants.samples} Monte Carlo samples", fontsize=9)
    fig.tight_layout()
    return _save(fig, path)


def make_plots(spec, variants, table, out) -> list:
    """Every picture the spec's grid allows, for each ``plot.metric``; returns the paths."""
    paths = []
    grid = list(spec.grid)
    controllers = list(dict.fromkeys(table["controller"].tolist()))
    axis0 = variants.axes[-1] if "pitch" not in variants.axes else "pitch"
    for name in spec.plot.metrics:
        metric = name if "." in name else f"{axis0}.{name}"
        if metric not in table or np.all(np.isnan(np.asarray(table[metric], float))):
            continue
        short = metric.replace(".", "_")
        if len(grid) >= 2:
            by_key = {a.key: a for a in grid}
            xa = by_key[spec.plot.x] if spec.plot.x else grid[0]
            rest = [a for a in grid if a is not xa]
            ya = by_key[spec.plot.y] if spec.plot.y else rest[0]
            paths.append(
                heatmap(spec, variants, table, metric, xa, ya, out / f"heatmap_{short}.png")
            )
            values = np.asarray(table[metric], float)
            having = [
                c for c in controllers if not np.all(np.isnan(values[table["controller"] == c]))
            ]
            if len(having) > 1:
                paths.append(
                    winmap(spec, variants, table, metric, xa, ya, out / f"winmap_{short}.png")
                )
        elif len(grid) == 1:
            paths.append(curves(spec, variants, table, metric, grid[0], out / f"curve_{short}.png"))
        else:
            paths.append(distribution(spec, variants, table, metric, out / f"cdf_{short}.png"))
    return paths
