"""Spreading a batch of variants over the visible devices.

Variants are independent, so splitting the variant axis over devices needs no
communication: inside a jitted function `spread` asks XLA's partitioner to lay the
leading axis of every leaf out over a one-axis mesh of ``jax.local_devices()``, and each device
runs its share. On a CPU this only matters when the process was started with one jax
device per core (``XLA_FLAGS=--xla_force_host_platform_device_count=N``, which the
``jaxlos`` command and `jaxlos.use_fast_cpu` set; see benchmarks/README.md for why that
is faster than one device using every core).
"""

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from ._fast_cpu import loops_are_one_kernel, warn_if_slow


def variant_sharding(devices=None) -> NamedSharding:
    """The sharding that splits a leading variant axis over ``devices`` (by default this
    process's: in a sweep over processes each runs whole chunks on its own)."""
    mesh = Mesh(np.asarray(devices or jax.local_devices()), ("variants",))
    return NamedSharding(mesh, PartitionSpec("variants"))


def spread(tree, size: int):
    """``tree`` with each leaf's leading axis (of length ``size``) split over the devices.

    A no-op with one device, or when ``size`` is not a multiple of the device count
    (every device then keeps the whole batch, as without sharding)."""
    n = jax.local_device_count()
    if n == 1 or size % n:
        return tree
    sharding = variant_sharding()
    return jax.tree_util.tree_map(lambda x: jax.lax.with_sharding_constraint(x, sharding), tree)


# Variants per device in one pass of the simulation loop. With each loop compiled as one
# kernel, the loop is bound by reading the batch's per-variant arrays (each fused loop
# reads again what it uses), so a pass whose arrays stay in the core's first-level cache
# (64 float64 variants: half a kilobyte per array) is faster. With XLA's defaults every
# fused loop is its own kernel launch and passes this small are slower, so none are used.
# The measurements are in benchmarks/README.md ("Decisions").
CHUNK_PER_DEVICE = 64
# Each pass costs compile time, which a small batch (the tuner's kernels hold a few
# hundred variants) does not win back, so a batch is split only into this many passes or
# more (1024 variants or more on 2 devices).
MIN_PASSES = 8


def chunk_size(n: int, most: int, multiple: int = 1) -> int:
    """The size of the fewest equal chunks of at most ``most`` (rounded down to a multiple
    of ``multiple``) that cover ``n`` variants, rounded up to a multiple of ``multiple``:
    balanced, so the last chunk pads at most a few variants."""
    most = max(multiple, most // multiple * multiple)
    count = -(-n // most)
    size = -(-n // count)
    return -(-size // multiple) * multiple


def pass_size(size: int) -> int:
    """Variants per pass of the loop for a batch of ``size`` (``size``: one pass): as few
    passes as keep each at most `CHUNK_PER_DEVICE` per device, balanced
    (`chunk_size`: a multiple of the device count)."""
    n_dev = jax.local_device_count()
    target = CHUNK_PER_DEVICE * n_dev
    if not loops_are_one_kernel() or size < MIN_PASSES * target:
        return size
    return chunk_size(size, target, n_dev)


def map_variants(fn, tree, in_axes=0):
    """``jax.vmap(fn, in_axes=(in_axes,))(tree)``, spread over the devices (`spread`), in
    passes of `pass_size` variants one after the other (``jax.lax.map``).

    ``in_axes`` is 0 or, per leaf of ``tree``, 0 (one value per variant) or None (one
    value for all). A batch that is not a multiple of the chunk is padded with copies of
    its last variant, whose results are dropped. Called outside a jitted function it
    compiles itself, once per ``fn`` (pass the same function object again to reuse it).
    On a CPU under XLA's defaults the first call warns (`jaxlos.SlowSettingsWarning`,
    once per process).
    """
    warn_if_slow()
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    axes = (0,) * len(leaves) if in_axes == 0 else tuple(treedef.flatten_up_to(in_axes))
    if any(isinstance(x, jax.core.Tracer) for x in leaves):  # already inside a trace
        return _map_variants(fn, treedef, axes, leaves)
    return _map_variants_jit(fn, treedef, axes, leaves)


def map_batch(fn, tree):
    """``fn(tree)`` for an ``fn`` that maps a batch itself (every leaf of ``tree`` with a
    leading variant axis, and so every leaf of the result): spread over the devices and
    run in passes, as `map_variants`. Inside a jitted function only."""
    leaves, treedef = jax.tree_util.tree_flatten(tree)

    def run(batch):
        return fn(jax.tree_util.tree_unflatten(treedef, spread(batch, batch[0].shape[0])))

    return _in_passes(run, leaves)


def _map_variants(fn, treedef, axes, leaves):
    mapped = [i for i, a in enumerate(axes) if a is not None]

    def run(batch):
        def one(*values):
            full = list(leaves)
            for i, v in zip(mapped, values):
                full[i] = v
            return fn(jax.tree_util.tree_unflatten(treedef, full))

        return jax.vmap(one)(*spread(batch, batch[0].shape[0]))

    return _in_passes(run, [leaves[i] for i in mapped])


def _in_passes(run, batch):
    """``run(batch)`` on the list of arrays ``batch`` (one leading variant axis), in
    passes of `pass_size` variants one after the other (``jax.lax.map``)."""
    size = batch[0].shape[0]
    chunk = pass_size(size)
    if chunk == size:
        return run(batch)
    n = -(-size // chunk)
    pad = n * chunk - size

    def to_passes(x):
        if pad:
            x = jnp.concatenate([x, jnp.repeat(x[-1:], pad, axis=0)])
        # Variant b = j * n + i goes to pass i, position j: each device's contiguous share
        # of the variants stays on it.
        return jnp.moveaxis(x.reshape((chunk, n) + x.shape[1:]), 1, 0)

    out = jax.lax.map(run, [to_passes(x) for x in batch])
    return jax.tree_util.tree_map(
        lambda y: jnp.moveaxis(y, 0, 1).reshape((n * chunk,) + y.shape[2:])[:size], out
    )


_map_variants_jit = jax.jit(_map_variants, static_argnums=(0, 1, 2))
