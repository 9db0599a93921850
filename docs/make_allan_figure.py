"""Regenerate docs/img/allan_gyro.png: the Allan deviation of a still gyro as jaxlos
simulates it, for the FOG of configs/hardware.toml and a MEMS gyro, against the IEEE Std
952 asymptotes of their configured noise terms (ARW N: slope -1/2 through N/60 deg/s at
tau = 1 s; bias instability B: the floor at 0.664 B).

    python docs/make_allan_figure.py
"""

from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import jaxlos  # noqa: E402
from jaxlos import _hardware  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
DEG = np.pi / 180
GYROS = {  # name: (gyro table, sample period s, samples)
    "FOG of configs/hardware.toml": (None, 0.1, 2_000_000),
    "MEMS, Tc 100 s": (
        {"arw_deg_sqrt_h": 0.15, "bias_instability_deg_h": 5.0, "bias_correlation_s": 100.0},
        0.02, 1_000_000,
    ),
}  # fmt: skip


def main():
    fig, ax = plt.subplots(figsize=(7.5, 4.8))
    for (name, (table, Ts, n)), color in zip(GYROS.items(), ("tab:blue", "tab:orange")):
        overrides = {} if table is None else {"pitch.gyro": table}
        p = jaxlos.load_config(ROOT / "configs" / "hardware.toml", overrides)
        g = jaxlos.cast(p, jnp.float64).pitch.hardware.gyro
        # The rate quantizer left out: its step is sized for the loop's 10 kHz samples.
        g = _hardware.Gyro(**{**g.__dict__, "quantized": False})
        out = np.asarray(_hardware.still_gyro(g, Ts, n, seed=0, dtype=jnp.float64)) / DEG * 3600
        taus, sig = _hardware.allan_deviation(out, Ts, np.geomspace(Ts, n * Ts / 10, 80))
        N = float(g.arw) / DEG * 60  # deg/sqrt(h)
        B = float(g.bias_std) * _hardware.GM_ALLAN_PEAK / _hardware.FLICKER_FLOOR / DEG * 3600
        ax.loglog(taus, sig, color=color, lw=1.8, label=f"simulated: {name}")
        ax.loglog(taus, N * 60 / np.sqrt(taus), color=color, ls="--", lw=0.9,
                  label=f"ARW {N:g} deg/sqrt(h): (N/60)/sqrt(tau)")  # fmt: skip
        ax.axhline(0.664 * B, color=color, ls=":", lw=0.9, label=f"0.664 B, B = {B:g} deg/h")
    ax.set_xlabel("averaging time tau (s)")
    ax.set_ylabel("Allan deviation (deg/h)")
    ax.set_title("Allan deviation of a still gyro (jaxlos gyro model)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7.5, loc="lower left")
    fig.tight_layout()
    out = ROOT / "docs" / "img" / "allan_gyro.png"
    fig.savefig(out, dpi=110)
    print("wrote", out)


if __name__ == "__main__":
    main()
