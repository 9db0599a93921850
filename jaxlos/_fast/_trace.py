"""Tracing: a function called many times per step, traced once."""

import jax


def traced_once(f):
    """``f`` as one call in the caller's trace (`jax.jit`): traced once per argument
    shape and dtype, then reused, for a function of dozens of operations called many
    times a step. XLA inlines the call back, so the compiled loop is the same."""
    return jax.jit(f)
