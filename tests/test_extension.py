"""A fifth controller is one module plus one registry entry: a toy P controller with a
model feed-forward, defined and registered here, runs through a config, `simulate`,
`jaxlos simulate`, a sweep and every figure, with its own label and a fallback colour.

One short horizon and one compiled structure per command keep the compiles few.
"""

from dataclasses import dataclass
from pathlib import Path

import jax
import numpy as np
import pytest

import jaxlos
from jaxlos import _plots, cli, controllers, sweep
from jaxlos.controllers import CONTROLLERS, Controller, saturate
from jaxlos.sweep import _plots as sweep_plots

ROOT = Path(__file__).resolve().parent.parent
CASE2 = ROOT / "configs" / "case2.toml"
SHORT = {"sim.horizon": 0.05, "metrics.steady_start": 0.025}
NAME, LABEL = "p_ff", "P+FF (toy)"
PAPER_COLORS = {CONTROLLERS[c].color for c in ("pid", "smc", "ftc", "sosmc_ftdo")}


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class PFFGains:
    kp: jax.Array  # A per rad/s
    kff: jax.Array  # share of the nominal model's feed-forward current (0: pure P)


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class PFFState:
    pass


def _init(gains, dtype):
    return PFFState()


def _step(gains, state, meas):
    # iq* = kp s + kff (dw_ref + a w_ref) / b: the current the nominal model needs.
    ff = (meas.rate_ref_dot + meas.a * meas.rate_ref) / meas.b
    return saturate(gains.kp * meas.error + gains.kff * ff, meas.iq_max), state


TOY = Controller(PFFGains, dict(kp=150.0, kff=1.0), _init, _step, label=LABEL, may_be_zero=("kff",))


@pytest.fixture(scope="module", autouse=True)
def toy():
    controllers.register(NAME, TOY)
    yield TOY
    del CONTROLLERS[NAME]


@pytest.fixture
def figures(monkeypatch):
    """Every figure the plotting modules save, kept open for inspection."""
    saved = []
    for module in (_plots, sweep_plots):
        real = module._save

        def keep(fig, path, real=real):
            saved.append(fig)
            return real(fig, path)

        monkeypatch.setattr(module, "_save", keep)
    return saved


def texts(fig) -> list[str]:
    """Every legend entry and axes title of a figure."""
    out = []
    for ax in fig.axes:
        out.append(ax.get_title())
        if ax.get_legend() is not None:
            out += [t.get_text() for t in ax.get_legend().get_texts()]
    return out


def toy_table(**values):
    return jaxlos.merge(jaxlos.read_toml(CASE2), {"pitch.controller": NAME, **SHORT, **values})


def test_registry_entry_checks_and_fallback_colour():
    assert controllers.label_of(NAME) == LABEL
    assert controllers.color_of(NAME) in controllers.FALLBACK_COLORS
    assert controllers.color_of(NAME) not in PAPER_COLORS
    controllers.register("p_ff_other", TOY)  # two colourless controllers: two colours
    try:
        assert controllers.color_of("p_ff_other") != controllers.color_of(NAME)
    finally:
        del CONTROLLERS["p_ff_other"]
    with pytest.raises(ValueError, match="registered"):
        controllers.register(NAME, TOY)
    with pytest.raises(ValueError, match="fields of PFFGains"):
        Controller(PFFGains, dict(kp=1.0), _init, _step)
    with pytest.raises(ValueError, match="may_be_zero"):
        Controller(PFFGains, dict(kp=1.0, kff=0.0), _init, _step, may_be_zero=("kd",))


def test_config_reader_takes_gains_from_the_registry():
    p = jaxlos.params_from_dict(toy_table(**{"pitch.gains.kff": 0.0}))
    assert isinstance(p.pitch.gains, PFFGains) and float(p.pitch.gains.kff) == 0.0
    assert float(p.pitch.gains.kp) == 150.0  # the entry's default
    with pytest.raises(jaxlos.ConfigError, match=r"pitch\.gains\.kp.*> 0"):
        jaxlos.params_from_dict(toy_table(**{"pitch.gains.kp": 0.0}))
    with pytest.raises(jaxlos.ConfigError, match="kp, kff"):
        jaxlos.params_from_dict(toy_table(**{"pitch.gains.k1": 1.0}))


def test_simulate_command_and_figures(tmp_path, figures):
    config = tmp_path / "toy.toml"
    config.write_text(f'[pitch]\ncontroller = "{NAME}"\nreference_deg_s = {{ const = 60.0 }}\n')
    out = tmp_path / "run"
    setting = [f"--set={k}={v}" for k, v in SHORT.items()]
    assert cli.run(["simulate", str(config), "--out", str(out), *setting]) == 0
    assert (out / "metrics.md").read_text().count(f"| {NAME} | pitch |") == 1
    assert (out / "rate_pitch.png").read_bytes()[:4] == b"\x89PNG"
    assert (out / "iq_pitch.png").read_bytes()[:4] == b"\x89PNG"
    assert not list(out.glob("dhat_*"))  # no observer, no estimate figure
    rate, current = figures
    assert LABEL in texts(rate)
    assert rate.axes[0].get_lines()[0].get_color() == controllers.color_of(NAME)
    assert current.axes[0].get_ylabel().startswith(LABEL)

    # The same compiled loop from Python: with both gains at 0 the toy commands nothing,
    # so the step that runs is the registered one.
    params = jaxlos.params_from_dict(jaxlos.merge(jaxlos.read_toml(config), SHORT))
    result = jaxlos.simulate(params, trace_every=1)
    m = result.metrics["pitch"]
    assert np.isfinite(float(m["rms_error_deg_s"])) and "dhat_rms_error" not in m
    off = jaxlos.with_values(params, {"pitch.gains.kp": 0.0, "pitch.gains.kff": 0.0})
    assert np.all(np.asarray(jaxlos.simulate(off, trace_every=1).traces.iq_cmd) == 0.0)
    assert np.any(np.asarray(result.traces.iq_cmd) != 0.0)


def test_sweep_table_and_maps(tmp_path, figures):
    spec = sweep.spec_from_dict(
        dict(
            config=str(CASE2),
            overrides=SHORT,
            controllers=["ftc", NAME],
            grid=[
                dict(key="plant.inertia_scale", values=[0.8, 1.25]),
                dict(key="pitch.load_torque.const", values=[0.1, 0.6]),
            ],
            plot=dict(metric=["rms_error_deg_s"]),
        )
    )
    result = sweep.run_sweep(spec, out=tmp_path / "sweep", progress=False)
    column = list(result.table["controller"])
    assert column.count(NAME) == 4 and column.count("ftc") == 4
    assert not np.any(result.table["diverged"])
    assert (tmp_path / "sweep" / "results.csv").read_text().count(f",{NAME},") == 4
    names = sorted(p.name for p in (tmp_path / "sweep").glob("*.png"))
    assert names == ["heatmap_pitch_rms_error_deg_s.png", "winmap_pitch_rms_error_deg_s.png"]
    heat, win = figures
    assert any(t.startswith(LABEL) for t in texts(heat))
    assert any(t.startswith(LABEL + " (") for t in texts(win))  # "P+FF (toy) (50% of cells)"
