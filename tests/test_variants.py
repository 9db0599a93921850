"""The variants layer: one key syntax, one draw schema, batches that cannot come out with
wrong shapes, grouping by compiled structure, one chunk planner."""

from pathlib import Path

import jax
import numpy as np
import pytest

import jaxlos
from jaxlos import ConfigError, internal

ROOT = Path(__file__).resolve().parent.parent
CASE1 = ROOT / "configs" / "case1.toml"
CASE2 = ROOT / "configs" / "case2.toml"
SHORT = {"sim.horizon": 0.05, "metrics.steady_start": 0.02, "noise.gyro_std_deg_s": 0.0}


def test_one_key_syntax_for_merge_and_batches():
    table = jaxlos.read_toml(CASE2)
    out = jaxlos.merge(table, {"pitch.load_torque.sines.0.amp": 0.7, "sim": {"horizon": 0.1}})
    assert out["pitch"]["load_torque"]["sines"][0]["amp"] == 0.7
    assert out["sim"]["horizon"] == 0.1 and table["pitch"]["load_torque"]["sines"][0]["amp"] != 0.7
    assert internal.split_key("base.q_deg_s.sines.0.amp") == ["base", "q_deg_s", "sines", 0, "amp"]
    with pytest.raises(ConfigError, match=r"list items by number: 'pitch.load_torque.sines.0.amp'"):
        jaxlos.merge(table, {"pitch.load_torque.sines[0].amp": 0.7})
    with pytest.raises(ConfigError, match="list of 1 entries, so index 2"):
        jaxlos.load_config(CASE2, {"pitch.load_torque.sines.2.amp": 0.7})


def test_load_batch_equals_single_runs():
    amps = np.array([0.1, 0.35, 0.8])
    scale = np.array([0.9, 1.0, 1.2])
    values = {"pitch.load_torque.sines.0.amp": amps, "plant.inertia_scale": scale}
    params = jaxlos.load_batch(CASE2, values, overrides=SHORT)
    for leaf in jax.tree_util.tree_leaves(params):
        assert np.shape(leaf)[0] == 3
    batched = jaxlos.simulate_batch(params).metrics["pitch"]
    rtol = 1e-9 if jax.config.jax_enable_x64 else 1e-5  # float32: batching rounds apart
    for i in range(3):
        one = {"pitch.load_torque.sines.0.amp": amps[i], "plant.inertia_scale": scale[i]}
        alone = jaxlos.simulate(jaxlos.load_config(CASE2, SHORT | one)).metrics["pitch"]
        for name in ("rms_error_deg_s", "max_error_deg_s", "rms_current_a"):
            np.testing.assert_allclose(batched[name][i], alone[name], rtol=rtol, err_msg=name)
    # a shared number and the size argument
    shared = jaxlos.load_batch(CASE2, {"plant.inertia_scale": 1.1}, SHORT, size=4)
    assert all(np.shape(x)[0] == 4 for x in jax.tree_util.tree_leaves(shared))


@pytest.mark.parametrize(
    "values, key, words",
    [
        ({"plant.inertia_scale": [1.0, 2.0], "pitch.gains.k1": [1.0, 2.0, 3.0]},
         "plant.inertia_scale, pitch.gains.k1", ["arrays of one length", "3 values"]),
        ({"plant.inertia_scalee": [1.0, 2.0]}, "plant.inertia_scalee", ["no such key"]),
        ({"sim.horizon": [0.1, 0.2]}, "sim.horizon", ["single value", "compiled structure"]),
        ({"pitch.controller": np.array(["pid", "smc"])}, "pitch.controller", ["single value"]),
        ({"sim.rate_loop_hz": [1e4, 5e3]}, "sim.rate_loop_hz", ["single value"]),
        ({"name": [1.0, 2.0]}, "name", ["config section"]),
        ({"plant.inertia_scale": np.ones((2, 2))}, "plant.inertia_scale", ["1-D array"]),
        ({"pitch.gains.k1": [100.0, -1.0]}, "pitch.gains.k1", ["> 0"]),
        ({"pitch.load_torque.sines.3.amp": [1.0]}, "pitch.load_torque.sines.3.amp", ["index 3"]),
    ],
)  # fmt: skip
def test_load_batch_errors_name_the_key(values, key, words):
    with pytest.raises(ConfigError) as info:
        jaxlos.load_batch(CASE2, values, overrides=SHORT)
    msg = str(info.value)
    assert str(CASE2) in msg and info.value.key == key, msg
    for w in words:
        assert w in msg, msg


def test_load_batch_size_mismatch():
    with pytest.raises(ConfigError, match="size: 4 values, plant.inertia_scale: 2 values"):
        jaxlos.load_batch(CASE2, {"plant.inertia_scale": [1.0, 2.0]}, SHORT, size=4)


def test_one_draw_schema():
    spec = internal.parse_draw("plant.inertia_scale", [0.8, 1.2], "<job>", "train.x")
    assert (spec.dist, spec.args) == ("uniform", (0.8, 1.2))
    table = {"dist": "log_uniform", "low": 0.5, "high": 2.0, "label": "J"}
    d = internal.parse_draw("plant.inertia_scale", table, "<spec>", "draw.0")
    lo, hi = d.widened(2.0).args
    np.testing.assert_allclose([lo, hi], [0.25, 4.0])  # twice as wide in log space
    values = internal.draw_values([d], 1000, seed=3)["plant.inertia_scale"]
    assert values.min() >= 0.5 and values.max() <= 2.0
    seeds = internal.parse_draw("sim.seed", {"dist": "integers", "low": 0, "high": 5}, "s", "k")
    assert seeds.sample(50, np.random.default_rng(0)).dtype == np.int64
    for bad, key in [({"dist": "cauchy", "low": 0, "high": 1}, "k.dist"),
                     ({"low": 2.0, "high": 1.0}, "k.high"),
                     ({"dist": "normal", "mean": 0.0, "std": 0.0}, "k.std"),
                     ({"dist": "log_uniform", "low": 0.0, "high": 1.0}, "k.low"),
                     ({"low": 0.0, "high": 1.0, "colour": 1}, "k.colour")]:  # fmt: skip
        with pytest.raises(ConfigError) as info:
            internal.parse_draw("plant.inertia_scale", bad, "<spec>", "k")
        assert info.value.key == key, info.value


def test_group_by_structure_merges_what_compiles_alike():
    one_sine = jaxlos.load_batch(CASE2, {"plant.inertia_scale": [1.0, 1.1]}, SHORT)
    table = jaxlos.read_toml(CASE2)
    table["pitch"]["load_torque"] = {"const": 0.1}
    no_sine = jaxlos.load_batch(table, {"plant.inertia_scale": [0.9, 1.0, 1.2]}, SHORT)
    other = jaxlos.load_batch(CASE2, {"plant.inertia_scale": [1.0]}, dict(SHORT, **{
        "sim.horizon": 0.04}))  # fmt: skip
    groups = internal.group_by_structure([("a", one_sine), ("b", no_sine), ("c", other)])
    assert [g.members for g in groups] == [("a", "b"), ("c",)]
    g = groups[0]
    assert g.slices == ((0, 2), (2, 5)) and g.size == 5
    np.testing.assert_array_equal(g.params.pitch.load.sine_amp[2:], 0.0)  # padded: adds nothing
    np.testing.assert_array_equal(g.params.plant.inertia_scale, [1.0, 1.1, 0.9, 1.0, 1.2])
    assert g.steps == g.params.sim.n_rate * g.params.sim.n_current > 0
    apart = internal.group_by_structure(
        [("a", one_sine), ("b", no_sine)], extra={"a": 1, "b": 2}.get
    )
    assert len(apart) == 2


def test_one_chunk_planner():
    assert internal.chunk_size(100, 60) == 50  # two balanced chunks, not 60 + 40
    assert internal.chunk_size(1000, 128, 2) == 126 and internal.chunk_size(10, 100) == 10
    chunks = internal.plan_chunks([10, 7], [100, 100], 400, cap=10**6, multiple=2)
    assert [(c.group, c.lo, c.hi, c.size) for c in chunks] == [
        (0, 0, 6, 6), (0, 6, 10, 6), (1, 0, 7, 8)]  # fmt: skip
    assert [c.index for c in chunks] == [0, 1, 2]
    with pytest.raises(ConfigError, match="one variant needs about 100 bytes"):
        internal.plan_chunks([10], [100], 50, cap=10, source="<s>")


def test_common_signals_pad_each_structure_with_terms_that_add_nothing():
    """Case 1 and Case 2 (base sines and a yaw step in one, a load sine in the other) come
    out as one structure whose signals take the same values; a tree of another structure
    (another controller) is padded among its own kind only."""
    from jaxlos import _signals
    from jaxlos._variants import common_signals

    def structure(params):  # what the compiled loop is specialised to
        leaves, treedef = jax.tree_util.tree_flatten(params)
        return treedef, [np.shape(x) for x in leaves]

    one, two = (jaxlos.load_config(c, SHORT) for c in (CASE1, CASE2))
    other = jaxlos.load_config(CASE2, {**SHORT, "pitch.controller": "pid"})
    a, b, c = common_signals([one, two, other])
    assert structure(one) != structure(two) and structure(a) == structure(b)
    assert structure(c) == structure(other)  # alone of its structure: as it was
    t = np.linspace(0.0, 2.0, 41)
    for before, after in ((one, a), (two, b)):
        pairs = zip(jax.tree_util.tree_leaves(before, is_leaf=_is_signal),
                    jax.tree_util.tree_leaves(after, is_leaf=_is_signal))  # fmt: skip
        for s0, s1 in pairs:
            if _is_signal(s0):
                np.testing.assert_array_equal(_signals.value(s1, t), _signals.value(s0, t))


def _is_signal(x):
    return isinstance(x, jaxlos.Signal)
