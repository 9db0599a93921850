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


def _levels(state: FTDOState, L, lambdas, rate, widths):
    """``(z0, (v0, v1, v2), (a0, a1, a2))``: the corrections of eq. (10) and the
    arguments of its three signed powers, level ``i`` smoothed with ``widths[i]``."""
    lam0, lam1, lam2 = lambdas
    w0, w1, w2 = widths
    z0 = jnp.where(state.primed > 0, state.z0, rate)
    a0 = z0 - rate
    v0 = -lam0 * cbrt(L) * spow(a0, 2.0 / 3.0, w0) + state.z1
    a1 = state.z1 - v0
    v1 = -lam1 * jnp.sqrt(L) * spow(a1, 0.5, w1) + state.z2
    a2 = state.z2 - v1
    v2 = -lam2 * L * sign(a2, w2)
    return z0, (v0, v1, v2), (a0, a1, a2)


def arguments(state: FTDOState, L, lambdas, rate, widths=(0.0, 0.0, 0.0)) -> dict:
    """The arguments of the three levels' signed powers (sites ``ftdo_0..2``)."""
    a = _levels(state, L, lambdas, rate, widths)[2]
    return {f"ftdo_{i}": a[i] for i in range(3)}


def update(state: FTDOState, L, lambdas, rate, drift, period, widths=(0.0, 0.0, 0.0)):
    """One Euler step of eq. (10).

    Args:
        L: bound on the second derivative of the disturbance (rad/s^4 for a rate loop).
        lambdas: ``(lambda0, lambda1, lambda2)``.
        rate: measured rate.
        drift: the known part of the rate derivative, ``g(w) + b u`` with ``u`` applied.
        period: step, s.
        widths: smoothing width of each level's signed power (0: exact).
    """
    z0, (v0, v1, v2), _ = _levels(state, L, lambdas, rate, widths)
    return FTDOState(
        z0 + period * (v0 + drift),
        state.z1 + period * v1,
        state.z2 + period * v2,
        jnp.ones_like(state.primed),
    )
