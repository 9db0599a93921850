"""PID rate controller (paper Section IV, (1)): ``iq* = Kp s + Ki int s + Kd ds/dt``."""

from dataclasses import dataclass

import jax
import jax.numpy as jnp

from ._base import Controller, integrate_conditionally, saturate


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class PIDGains:
    kp: jax.Array  # A per rad/s
    ki: jax.Array  # A per rad
    kd: jax.Array  # A per rad/s^2


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class PIDState:
    integral: jax.Array
    prev_error: jax.Array
    primed: jax.Array  # 0 before the first sample: no derivative kick at start


def init(gains: PIDGains, dtype) -> PIDState:
    z = jnp.zeros((), dtype)
    return PIDState(z, z, z)


def step(gains: PIDGains, state: PIDState, meas):
    s = meas.error
    d_err = jnp.where(state.primed > 0, (s - state.prev_error) / meas.period, 0.0)
    raw = gains.kp * s + gains.ki * state.integral + gains.kd * d_err
    integral = integrate_conditionally(meas, state.integral, s, raw)
    cmd = saturate(gains.kp * s + gains.ki * integral + gains.kd * d_err, meas.iq_max)
    return cmd, PIDState(integral, s, jnp.ones_like(state.primed))


PID = Controller(
    PIDGains,
    dict(kp=120.0, ki=4.5, kd=0.0),
    init,
    step,
    label="PID",
    color="tab:blue",
    may_be_zero=("kd",),
)
