"""NaN-safe, smoothable primitives shared by every controller and observer.

Every discontinuous function of the loop goes through here, so that one width
``eps`` turns the exact model (``eps = 0``) into a smooth one for gradients:

    sign_eps(x)    = x / sqrt(x^2 + eps^2)
    spow_eps(x, a) = x (x^2 + eps^2)^((a - 1) / 2)      (signed power, sign(x)|x|^a)

Both use the double-``where`` trick (as ``optax.safe_norm``): at ``x = eps = 0`` the
value is 0 and the gradient is 0 rather than NaN or inf. No transcendental is used for
the powers the paper needs (1/2, 2/3, 0): ``sqrt``/``rsqrt``/``cbrt`` are far cheaper
than ``pow`` and ``tanh`` inside a 20 kHz loop.
"""

import jax.numpy as jnp
from jax import lax

from ._fast import cbrt


def _inv_root(r2, p):
    """r2 ** (-p) for r2 > 0, with cheap special cases for the exponents in use."""
    p = round(p, 12)  # the callers' 0.5 * (1 - 2/3) is 0.16666666666666669, not 1/6
    if p == 0.5:
        return lax.rsqrt(r2)
    if p == 0.25:
        return lax.rsqrt(jnp.sqrt(r2))
    if p == round(1.0 / 6.0, 12):
        return 1.0 / cbrt(jnp.sqrt(r2))
    if p == 0.0:
        return jnp.ones_like(r2)
    return r2 ** (-p)


def spow(x, a: float, eps=0.0):
    """Signed power ``sign(x) |x|^a`` smoothed with width ``eps`` (exact at ``eps = 0``).

    ``a`` is a static Python float in [0, 1]; ``a = 0`` gives the sign function.
    """
    r2 = x * x + eps * eps
    positive = r2 > 0
    safe_r2 = jnp.where(positive, r2, jnp.ones_like(r2))
    return jnp.where(positive, x * _inv_root(safe_r2, 0.5 * (1.0 - a)), jnp.zeros_like(x))


def sign(x, eps=0.0):
    """``sign(x)`` smoothed as ``x / sqrt(x^2 + eps^2)``; exact (with sign(0) = 0) at eps = 0."""
    return spow(x, 0.0, eps)


def saturate(x, limit):
    """Symmetric clip to ``[-limit, limit]`` (the shared current-command limit)."""
    return jnp.clip(x, -limit, limit)
