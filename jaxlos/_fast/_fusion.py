"""Values computed together: several outputs of one fused loop, and one argument's
sign and square root from one reciprocal square root."""

import jax
import jax.numpy as jnp
from jax import lax

from .._fast_cpu import multi_output_fusion


def sign_and_root(x, eps=0.0):
    """``(sign(x, eps), spow(x, 0.5, eps))``, the pair a super-twisting law takes of one
    argument, from one reciprocal square root and one square root: the same values (to
    an ulp for the root) as the two calls, which take three square roots and two
    divisions (XLA's CPU backend emits ``rsqrt`` as ``1 / sqrt``; in the current loop's
    fused loops these are the costliest operations)."""
    r2 = x * x + eps * eps
    positive = r2 > 0
    q = lax.rsqrt(jnp.where(positive, r2, jnp.ones_like(r2)))
    zero = jnp.zeros_like(x)
    return jnp.where(positive, x * q, zero), jnp.where(positive, x * jnp.sqrt(q), zero)


# XLA's CPU backend (without multi-output fusion, which the command leaves off) gives each
# fused loop one output and copies the cheap operations it needs into it, so values that
# share work but are computed by separate loops each recompute it. A variadic reduce is a
# fused loop with several outputs, and XLA counts a reduce as costly, so what feeds it is
# computed once, inside it. LLVM vectorizes that loop while it needs at most 128 runtime
# checks that its outputs and inputs do not overlap: two outputs, not three.


@jax.custom_jvp
def computed_together(*xs):
    """The arrays ``xs`` (same shape and dtype) unchanged, computed by one fused loop: a
    variadic sum over a padded axis of length 2 (``x + 0``, exact; XLA folds an axis of
    length 1 away). Tangents pass through as they are.

    With multi-output fusion on, XLA shares the work itself, and a variadic reduce in its
    fusions fails a check in XLA's CPU emitter (jax 0.10): ``xs`` are returned as they are.
    """
    if multi_output_fusion():
        return tuple(xs)
    padded = tuple(jnp.stack([x, jnp.zeros_like(x)]) for x in xs)
    zeros = tuple(jnp.zeros((), x.dtype) for x in xs)
    return lax.reduce(padded, zeros, lambda a, b: tuple(u + v for u, v in zip(a, b)), (0,))


@computed_together.defjvp
def _computed_together_jvp(primals, tangents):
    return computed_together(*primals), tuple(tangents)
