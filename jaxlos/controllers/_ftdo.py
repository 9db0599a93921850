"""Finite-time disturbance observer (paper eq. 10): Levant's second-order robust exact
differentiator, driven by the measured rate and by the current command actually applied.

With ``dw/dt = g(w) + b u + d``:

    z0' = v0 + g(w) + b u,   v0 = -lambda0 L^(1/3) |z0 - w|^(2/3) sign(z0 - w) + z1
    z1' = v1,                v1 = -lambda1 L^(1/2) |z1 - v0|^(1/2) sign(z1 - v0) + z2
    z2' = v2,                v2 = -lambda2 L sign(z2 - v1)

``z1`` estimates ``d`` and ``z2`` its derivative; the states advance by explicit Euler at
the rate-loop period (docs/model.md, section 5.1).
"""

from dataclasses import dataclass

import jax
import jax.numpy as jnp

from .._fast import cbrt
from .._numerics import sign, spow


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class FTDOState:
    z0: jax.Array  # rate estimate, rad/s
    z1: jax.Array  # disturbance estimate d_hat, rad/s^2
    z2: jax.Array  # its derivative, rad/s^3
    primed: jax.Array  # 0 until z0 is set to the first measurement


def init(dtype) -> FTDOState:
    z = jnp.zeros((), dtype)
    return FTDOState(z, z, z, z)


def update(state: FTDOState, L, lambdas, rate, drift, period, eps=0.0) -> FTDOState:
    """One Euler step of eq. (10).

    Args:
        L: bound on the second derivative of the disturbance (rad/s^4 for a rate loop).
        lambdas: ``(lambda0, lambda1, lambda2)``.
        rate: measured rate.
        drift: the known part of the rate derivative, ``g(w) + b u`` with ``u`` applied.
        period: step, s.
    """
    lam0, lam1, lam2 = lambdas
    z0 = jnp.where(state.primed > 0, state.z0, rate)
    v0 = -lam0 * cbrt(L) * spow(z0 - rate, 2.0 / 3.0, eps) + state.z1
    v1 = -lam1 * jnp.sqrt(L) * spow(state.z1 - v0, 0.5, eps) + state.z2
    v2 = -lam2 * L * sign(state.z2 - v1, eps)
    return FTDOState(
        z0 + period * (v0 + drift),
        state.z1 + period * v1,
        state.z2 + period * v2,
        jnp.ones_like(state.primed),
    )
