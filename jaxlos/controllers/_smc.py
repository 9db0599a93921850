"""Boundary-layer sliding-mode rate controller (paper Section IV, (2)):
``iq* = (dw_ref - g(w) + (L + eta) sat(s / epsilon)) / b``."""

from dataclasses import dataclass

import jax
import jax.numpy as jnp

from ._base import Controller, saturate


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class SMCGains:
    L: jax.Array  # switching gain, rad/s^2
    eta: jax.Array  # reaching margin, rad/s^2
    epsilon: jax.Array  # boundary-layer width, rad/s


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class SMCState:
    pass


def init(gains: SMCGains, dtype) -> SMCState:
    return SMCState()


def step(gains: SMCGains, state: SMCState, meas):
    switching = (gains.L + gains.eta) * jnp.clip(meas.error / gains.epsilon, -1.0, 1.0)
    raw = (meas.rate_ref_dot + meas.a * meas.rate + switching) / meas.b
    return saturate(raw, meas.iq_max), state


SMC = Controller(
    SMCGains, dict(L=120.0, eta=1.5, epsilon=0.1), init, step, label="SMC", color="tab:orange"
)
