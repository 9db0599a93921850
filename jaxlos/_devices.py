"""Spreading a batch of variants over the visible devices.

Variants are independent, so splitting the variant axis over devices needs no
communication: inside a jitted function `spread` asks XLA's partitioner to lay the
leading axis of every leaf out over a one-axis mesh of ``jax.devices()``, and each device
runs its share. On a CPU this only matters when the process was started with one jax
device per core (``XLA_FLAGS=--xla_force_host_platform_device_count=N``, which the
``jaxlos`` command sets; see benchmarks/README.md for why that is faster than one
device using every core).
"""

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec


def variant_sharding(devices=None) -> NamedSharding:
    """The sharding that splits a leading variant axis over ``devices`` (all by default)."""
    mesh = Mesh(np.asarray(devices or jax.devices()), ("variants",))
    return NamedSharding(mesh, PartitionSpec("variants"))


def spread(tree, size: int):
    """``tree`` with each leaf's leading axis (of length ``size``) split over the devices.

    A no-op with one device, or when ``size`` is not a multiple of the device count
    (every device then keeps the whole batch, as without sharding)."""
    n = jax.device_count()
    if n == 1 or size % n:
        return tree
    sharding = variant_sharding()
    return jax.tree_util.tree_map(lambda x: jax.lax.with_sharding_constraint(x, sharding), tree)
