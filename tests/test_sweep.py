"""Sweeps: grid/Monte Carlo variants equal single runs, resume, divergence, sharding, CLI.

All sweeps here share one compiled structure per controller (chunks of 4 variants), so
the suite compiles the chunk function once per controller.
"""

import json
import os
import shutil
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxlos
from jaxlos import sweep

CASE2 = jaxlos.shipped_configs() / "case2.toml"
BASE = {"sim.horizon": 0.02, "metrics.steady_start": 0.01}
X64 = os.environ.get("JAXLOS_TEST_X64", "1") != "0"
RTOL = 1e-9 if X64 else 2e-4

SPEC = f"""
config = "{CASE2}"
controllers = ["pid", "sosmc_ftdo"]
chunk_size = 4
[overrides]
"sim.horizon" = 0.02
"metrics.steady_start" = 0.01
[[grid]]
key = "plant.inertia_scale"
values = [0.5, 1.0, 2.0]
[[grid]]
key = "pitch.load_torque.const"
values = [0.1, 0.6]
[monte_carlo]
samples = 2
seed = 3
[[monte_carlo.draw]]
key = "pitch.reference_deg_s.const"
dist = "uniform"
low = 50.0
high = 70.0
[plot]
metric = ["rms_error_deg_s", "dhat_rms_error"]
"""


def write(path, text):
    path.write_text(textwrap.dedent(text))
    return path


def single_run(controller, values):
    """One variant the plain way: `load_config` with dotted overrides and `simulate`."""
    o = dict(BASE, **{"pitch.controller": controller, "yaw.controller": controller}, **values)
    params = jaxlos.cast(jaxlos.load_config(CASE2, o), jnp.zeros(()).dtype)
    m = jaxlos.simulate(params).metrics["pitch"]
    return {k: float(m[k]) for k in jaxlos.METRICS if k in m}  # the table's (no site RMS)


@pytest.fixture(scope="session")
def spec_path(tmp_path_factory):
    return write(tmp_path_factory.mktemp("spec") / "grid.toml", SPEC)


@pytest.fixture(scope="session")
def swept(spec_path, tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "grid"
    return sweep.run_sweep(spec_path, out=out, progress=False)


def assert_rows_match(table, rows, keys):
    for r in rows:
        c = str(table["controller"][r])
        values = {k: table[k][r].item() for k in keys}
        ref = single_run(c, values)
        for name, v in ref.items():
            got = table[f"pitch.{name}"][r]
            np.testing.assert_allclose(got, v, rtol=RTOL, atol=1e-12, err_msg=f"row {r} {name}")


def test_grid_equals_single_runs(swept):
    t = swept.table
    assert len(t["variant"]) == 2 * 3 * 2 * 2
    assert list(np.unique(t["controller"])) == ["pid", "sosmc_ftdo"]
    # the cartesian product: every (inertia, load, sample) once per controller
    combos = {
        (c, a, b, s)
        for c, a, b, s in zip(
            t["controller"], t["plant.inertia_scale"], t["pitch.load_torque.const"], t["sample"]
        )
    }
    assert len(combos) == 24
    # Monte Carlo: the same draws at every grid point, one noise seed per sample
    for s in (0, 1):
        assert len(np.unique(t["pitch.reference_deg_s.const"][t["sample"] == s])) == 1
    assert set(t["sim.seed"]) == {0, 1}
    keys = [
        "plant.inertia_scale",
        "pitch.load_torque.const",
        "pitch.reference_deg_s.const",
        "sim.seed",
    ]
    assert_rows_match(t, range(len(t["variant"])), keys)
    assert np.all(np.isnan(t["pitch.dhat_rms_error"][t["controller"] == "pid"]))
    assert not np.any(t["diverged"])


def test_outputs_on_disk(swept):
    out = swept.out
    on_disk = sweep.read_table(out / "results.npz")
    for k, v in swept.table.items():
        np.testing.assert_array_equal(on_disk[k], v)
    lines = (out / "results.csv").read_text().splitlines()
    assert lines[0].split(",")[:4] == ["variant", "controller", "point", "sample"]
    assert len(lines) == 1 + 24
    summary = json.loads((out / "summary.json").read_text())
    assert summary["variants"] == 24 and summary["diverged"] == 0
    assert summary["chunks"] == 6 and summary["device_count"] == 1
    assert summary["variant_steps_run"] == 24 * 200 * 2
    assert len(list((out / "chunks").glob("chunk_*.npz"))) == 6
    import matplotlib.image

    for name in (
        "heatmap_pitch_rms_error_deg_s.png",
        "winmap_pitch_rms_error_deg_s.png",
        "heatmap_pitch_dhat_rms_error.png",
    ):
        assert matplotlib.image.imread(out / name).shape[0] > 200
    # no win map for a metric only one controller has
    assert summary["pictures"] == [
        "heatmap_pitch_rms_error_deg_s.png",
        "winmap_pitch_rms_error_deg_s.png",
        "heatmap_pitch_dhat_rms_error.png",
    ]


def test_resume_after_interruption(spec_path, swept, tmp_path):
    out = tmp_path / "interrupted"

    def stop_after(index):
        if index == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        sweep.run_sweep(spec_path, out=out, progress=False, plots=False, on_chunk=stop_after)
    assert len(list((out / "chunks").glob("chunk_*.npz"))) == 3
    resumed = sweep.run_sweep(spec_path, out=out, resume=True, progress=False, plots=False)
    assert resumed.summary["chunks_resumed"] == 3 and resumed.summary["chunks_run"] == 3
    for k, v in swept.table.items():
        np.testing.assert_array_equal(resumed.table[k], v, err_msg=k)
    # a lost chunk is run again, the rest kept
    (out / "chunks" / "chunk_00004.npz").unlink()
    again = sweep.run_sweep(spec_path, out=out, resume=True, progress=False, plots=False)
    assert again.summary["chunks_run"] == 1
    for k, v in swept.table.items():
        np.testing.assert_array_equal(again.table[k], v, err_msg=k)


def test_divergence_flagged_others_unaffected(tmp_path):
    spec = write(
        tmp_path / "div.toml",
        f"""
        config = "{CASE2}"
        controllers = ["sosmc_ftdo"]
        chunk_size = 4
        [overrides]
        "sim.horizon" = 0.02
        "metrics.steady_start" = 0.01
        [[grid]]
        key = "motor.L"
        values = [0.004, 0.003, 1e-7, 0.005]
        """,
    )
    res = sweep.run_sweep(spec, out=tmp_path / "out", progress=False)
    t = res.table
    np.testing.assert_array_equal(t["diverged"], [False, False, True, False])
    assert res.summary["diverged"] == 1
    assert_rows_match(t, [0, 1, 3], ["motor.L"])


def test_draw_variants_and_run_batch():
    draws = {
        "plant.inertia_scale": {"dist": "log_uniform", "low": 0.5, "high": 2.0},
        "pitch.load_torque.const": {"dist": "normal", "mean": 0.35, "std": 0.05},
    }
    values = sweep.draw_values(draws, 4, seed=7)
    assert np.all((values["plant.inertia_scale"] >= 0.5) & (values["plant.inertia_scale"] <= 2))
    np.testing.assert_array_equal(
        values["pitch.load_torque.const"],
        sweep.draw_values(draws, 4, seed=7)["pitch.load_torque.const"],
    )
    params = jaxlos.load_batch(CASE2, values, overrides=BASE)
    np.testing.assert_array_equal(params.plant.inertia_scale, values["plant.inertia_scale"])
    assert np.shape(params.plant.J_A_nominal) == (4, 3, 3)
    # the two drawn leaves vary, every other leaf is passed once for the whole batch
    shared = sweep._run.shared_leaves(params)
    assert not shared.plant.inertia_scale and not shared.pitch.load.const
    assert shared.plant.J_A_nominal and shared.pitch.gains.k1 and shared.sim.dt
    assert sum(not s for s in jax.tree_util.tree_leaves(shared)) == 2
    metrics = sweep.run_batch(params, chunk_size=4)
    for i in range(4):
        ref = single_run("sosmc_ftdo", {k: v[i] for k, v in values.items()})
        np.testing.assert_allclose(
            metrics["pitch.rms_error_deg_s"][i], ref["rms_error_deg_s"], rtol=RTOL
        )
    grid = sweep.grid_values(
        {"a.b": [1.0, 2.0], "c": {"start": 1, "stop": 100, "num": 3, "spacing": "log"}}
    )
    np.testing.assert_allclose(grid["c"], [1, 10, 100, 1, 10, 100])
    np.testing.assert_array_equal(grid["a.b"], [1, 1, 1, 2, 2, 2])


def test_structural_axis_groups():
    """A rate-loop axis cannot be vmapped: each value is its own batch."""
    spec = sweep.spec_from_dict(
        dict(
            config=str(CASE2),
            overrides=BASE,
            controllers=["sosmc_ftdo", "pid"],
            grid=[
                dict(key="sim.rate_loop_hz", values=[10000, 5000]),
                dict(key="pitch.load_torque.const", values=[0.1, 0.2, 0.3]),
            ],
        )
    )
    v = sweep.build_variants(spec)
    groups = [(g.params.pitch.controller, g.fixed.get("sim.rate_loop_hz"), len(g.rows))
              for g in v.groups]  # fmt: skip
    assert groups == [
        ("sosmc_ftdo", 10000.0, 3),
        ("sosmc_ftdo", 5000.0, 3),
        ("pid", 10000.0, 3),
        ("pid", 5000.0, 3),
    ]
    for g in v.groups:
        assert g.params.sim.n_current == 20000 // int(g.fixed["sim.rate_loop_hz"])
        np.testing.assert_array_equal(
            g.params.pitch.load.const, v.columns["pitch.load_torque.const"][g.rows]
        )


def test_cli(spec_path, swept, tmp_path, capsys):
    from jaxlos.cli import run as main

    out = tmp_path / "cli"
    assert main(["sweep", str(spec_path), "--out", str(out), "--quiet", "--no-plots"]) == 0
    np.testing.assert_array_equal(
        sweep.read_table(out / "results.npz")["pitch.rms_error_deg_s"],
        swept.table["pitch.rms_error_deg_s"],
    )
    assert "24 variants (0 diverged)" in capsys.readouterr().out
    # the folder is not overwritten silently
    assert main(["sweep", str(spec_path), "--out", str(out), "--quiet"]) == 2
    assert "--overwrite" in capsys.readouterr().err


SHARDED = """
import os, sys
import jax
jax.config.update("jax_enable_x64", os.environ.get("JAXLOS_TEST_X64", "1") != "0")
from jaxlos import sweep
assert len(jax.devices()) == 2, jax.devices()
spec = sweep.load_spec(sys.argv[1], {"controllers": ["sosmc_ftdo"]})
res = sweep.run_sweep(spec, out=sys.argv[2], progress=False, plots=False)
assert res.summary["device_count"] == 2
"""


@pytest.mark.slow
def test_sharded_equals_unsharded(spec_path, swept, tmp_path):
    """The SOSMC+FTDO rows, sharded over 2 forced host devices in a subprocess (one
    compile there), against the same rows of the unsharded sweep."""
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    out = tmp_path / "sharded"
    subprocess.run(
        [sys.executable, "-c", SHARDED, str(spec_path), str(out)],
        env=env,
        check=True,
        timeout=600,
    )
    sharded = sweep.read_table(out / "results.npz")
    mine = swept.table["controller"] == "sosmc_ftdo"
    assert len(sharded["variant"]) == mine.sum() == 12
    for k, v in swept.table.items():
        if k == "variant":
            continue
        if v.dtype.kind == "f":  # a device holds 2 variants, not 4: SIMD remainders differ
            np.testing.assert_allclose(sharded[k], v[mine], rtol=1e-12 if X64 else 1e-5, err_msg=k)
        else:
            np.testing.assert_array_equal(sharded[k], v[mine], err_msg=k)


def test_plots_1d_and_monte_carlo(tmp_path):
    """Curves for a 1-D grid and CDFs for Monte Carlo only (synthetic metrics)."""
    from jaxlos.sweep._plots import make_plots

    for extra, picture in (
        (
            dict(
                grid=[
                    dict(
                        key="pitch.gains.k1", start=10, stop=1000, num=5, spacing="log", mark=120.0
                    )
                ]
            ),
            "curve_pitch_rms_error_deg_s.png",
        ),
        (
            dict(
                monte_carlo=dict(
                    samples=6,
                    draw=[dict(key="plant.inertia_scale", dist="uniform", low=0.5, high=2)],
                )
            ),
            "cdf_pitch_rms_error_deg_s.png",
        ),
    ):
        spec = sweep.spec_from_dict(
            dict(config=str(CASE2), overrides=BASE, controllers=["sosmc_ftdo"], **extra)
        )
        v = sweep.build_variants(spec)
        table = dict(v.columns)
        table["pitch.rms_error_deg_s"] = np.linspace(0.1, 1.0, v.n)
        table["diverged"] = np.arange(v.n) == 2
        paths = make_plots(spec, v, table, tmp_path)
        assert [p.name for p in paths] == [picture]
        assert paths[0].stat().st_size > 10_000
    shutil.rmtree(tmp_path)
