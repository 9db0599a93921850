"""The ranked table of a `SensitivityResult` (markdown, CSV, JSON) and its tornado plot."""

import csv
import io

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ._io import atomic_write, write_json  # noqa: E402

GROUP_COLORS = {
    "gains": "tab:blue", "plant": "tab:green", "motor": "tab:orange",
    "disturbance": "tab:red", "reference": "tab:purple", "noise": "tab:gray",
}  # fmt: skip


def _num(v) -> str:
    return "nan" if not np.isfinite(v) else f"{v:+.3g}"


def markdown(r, title="", top=None) -> str:
    """The ranked table: forward mode and exact-model central difference side by side,
    ``!`` where they disagree (sign, or a factor of 2 past the floor)."""
    rows = r.rows()[:top]
    head = ["rank", "key", "value", *(f"{m} fwd / fd" for m in r.metrics)]
    lines = [f"# Sensitivities d ln(metric) / d ln(p){': ' + title if title else ''}", ""]
    where = "at the point" if r.variants == 1 else (
        f"of the {r.aggregate}" + (f" (level {r.cvar_level:g})" if r.aggregate == "cvar" else "")
        + f" over {r.variants} variants")  # fmt: skip
    lines.append(
        f"Forward mode on the model smoothed at each site's steady RMS ({where}); fd: central "
        f"difference of the {r.check} model, step {r.step:g} in ln p. `!`: sign or more than "
        f"a factor of 2 apart (either past {r.floor:g})."
    )
    lines += ["", "| metric | exact | smoothed |", "|---|---|---|"]
    lines += [f"| {m} | {v:.4g} | {s:.4g} |" for m, v, s in zip(r.metrics, r.value, r.smoothed)]
    lines += ["", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row in rows:
        cells = [str(row["rank"]), f"`{row['key']}`", f"{row['value']:.4g}"]
        for m in r.metrics:
            flag = " !" if row[f"{m}.disagree"] else ""
            cells.append(f"{_num(row[f'{m}.forward'])} / {_num(row[f'{m}.fd'])}{flag}")
        lines.append("| " + " | ".join(cells) + " |")
    flagged = disagreements(r)
    lines += ["", f"Disagreeing: {len(flagged)} of {r.forward.size} "
              f"(parameter, metric) pairs" + (": " + ", ".join(
                  f"`{k}` ({m})" for k, m in flagged) if flagged else ".")]  # fmt: skip
    if r.skipped:
        lines += ["", "Left out (value 0: ln p undefined, p d ln m / d p is 0 there): "
                  + ", ".join(f"`{k}`" for k in r.skipped) + "."]  # fmt: skip
    return "\n".join(lines) + "\n"


def disagreements(r) -> list:
    bad = r.disagree
    return [(r.keys[i], r.metrics[j]) for i in r.order() for j in range(len(r.metrics))
            if bad[i, j]]  # fmt: skip


def csv_text(r) -> str:
    rows = r.rows()
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(rows[0]), lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    return buf.getvalue()


def as_dict(r, extra=None) -> dict:
    return {
        **(extra or {}),
        "metrics": {m: {"exact": v, "smoothed": s}
                    for m, v, s in zip(r.metrics, r.value, r.smoothed)},  # fmt: skip
        "step": r.step, "check": r.check, "floor": r.floor, "aggregate": r.aggregate,
        "cvar_level": r.cvar_level, "variants": r.variants, "widths": r.widths,
        "skipped": r.skipped, "timing": r.timing, "rows": r.rows(),
        "disagree": [{"key": k, "metric": m} for k, m in disagreements(r)],
    }  # fmt: skip


def tornado(r, path, title="", top=15):
    """One panel per metric: the ``top`` parameters by |forward| as bars (coloured by
    group), the exact-model central difference as a black mark on each."""
    n = min(top, len(r.parameters))
    fig, axes = plt.subplots(1, len(r.metrics), figsize=(5.4 * len(r.metrics), 0.32 * n + 1.6),
                             squeeze=False)  # fmt: skip
    for j, (ax, m) in enumerate(zip(axes[0], r.metrics)):
        score = np.nan_to_num(np.abs(r.forward[:, j]), nan=-1.0)
        idx = np.argsort(-score, kind="stable")[:n][::-1]
        y = np.arange(n)
        colors = [GROUP_COLORS.get(r.parameters[i].group, "tab:cyan") for i in idx]
        ax.barh(y, r.forward[idx, j], color=colors, alpha=0.85)
        ax.plot(r.fd[idx, j], y, "k|", markersize=12, mew=2, label=f"fd ({r.check})")
        for k, i in enumerate(idx):
            if r.disagree[i, j]:
                ax.text(0.99, k, "!", transform=ax.get_yaxis_transform(), ha="right",
                        va="center", color="tab:red", fontweight="bold")  # fmt: skip
        ax.axvline(0.0, color="k", lw=0.8)
        ax.set_yticks(y, [r.parameters[i].key for i in idx], fontsize=7)
        ax.set_title(m, fontsize=9)
        ax.set_xlabel("d ln(metric) / d ln(p)")
        ax.grid(axis="x", alpha=0.3)
    handles = [matplotlib.patches.Patch(color=c, label=g) for g, c in GROUP_COLORS.items()
               if any(p.group == g for p in r.parameters)]  # fmt: skip
    handles.append(matplotlib.lines.Line2D([], [], color="k", marker="|", ls="", mew=2,
                                           markersize=10, label=f"fd ({r.check})"))  # fmt: skip
    fig.legend(handles=handles, loc="lower center", ncol=len(handles), fontsize=7, frameon=False)
    fig.suptitle(f"Sensitivities{': ' + title if title else ''} (bars: forward mode, smoothed; "
                 "!: disagree)", fontsize=10)  # fmt: skip
    fig.tight_layout(rect=(0, 0.05, 1, 0.95))
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    atomic_write(path, buf.getvalue())


def write(r, out, title="", extra=None):
    """``sensitivity.md``, ``.csv``, ``.json`` and ``tornado.png`` in ``out``."""
    atomic_write(out / "sensitivity.md", markdown(r, title))
    atomic_write(out / "sensitivity.csv", csv_text(r))
    write_json(out / "sensitivity.json", as_dict(r, extra))
    tornado(r, out / "tornado.png", title)
