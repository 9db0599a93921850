"""`jaxlos.batch` refuses, at the call and naming the leaf, what would otherwise fail
deep inside the simulation's scan."""

from pathlib import Path

import numpy as np
import pytest

import jaxlos

CASE2 = Path(__file__).resolve().parent.parent / "configs" / "case2.toml"


def per_variant(values: dict):
    return jaxlos.params_from_dict(jaxlos.merge(jaxlos.read_toml(CASE2), values), CASE2)


def test_per_variant_leaves_without_reference_are_refused():
    k1 = np.linspace(100.0, 200.0, 4096)
    with pytest.raises(ValueError, match=r"pitch\.gains\.k1 has shape \(4096,\).*reference="):
        jaxlos.batch(per_variant({"pitch.gains.k1": k1}), 4096)
    # leaves are named by their Params field, matrices and signals included
    with pytest.raises(ValueError, match=r"plant\.inertia_scale has shape \(3,\)"):
        jaxlos.batch(per_variant({"plant.inertia_scale": np.ones(3)}), 3)
    with pytest.raises(ValueError, match=r"pitch\.load\.const has shape \(3,\)"):
        jaxlos.batch(per_variant({"pitch.load_torque.const": np.ones(3)}), 3)


def test_reference_with_the_wrong_number_of_variants_is_refused():
    many = per_variant({"pitch.gains.k1": np.linspace(100.0, 200.0, 5)})
    with pytest.raises(ValueError, match=r"pitch\.gains\.k1 has shape \(5,\).*\(4,\)"):
        jaxlos.batch(many, 4, reference=jaxlos.load_config(CASE2))


def test_one_variant_and_reference_batches_still_broadcast():
    one = jaxlos.load_config(CASE2)
    b = jaxlos.batch(one, 3)
    assert np.shape(b.pitch.gains.k1) == (3,) and np.shape(b.plant.J_A_nominal) == (3, 3, 3)
    assert np.shape(b.pitch.load.sine_amp) == (3, 1)
    k1 = np.array([100.0, 150.0, 200.0])
    b = jaxlos.batch(per_variant({"pitch.gains.k1": k1}), 3, reference=one)
    np.testing.assert_array_equal(b.pitch.gains.k1, k1)
    assert np.shape(b.plant.J_A_nominal) == (3, 3, 3)
