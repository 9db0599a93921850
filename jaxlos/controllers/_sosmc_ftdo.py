"""Continuous second-order sliding-mode rate controller with the FTDO (paper eq. 9-10):

iq* = (dw_ref - g(w) + k1 |s|^1/2 sign(s) + k2 int sign(s) - d_hat) / b,  d_hat = z1.
"""

from dataclasses import dataclass

import jax
import jax.numpy as jnp

from .._fast import sign_and_root
from . import _ftdo
from ._base import Controller, integrate_conditionally, saturate


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class SOSMCGains:
    k1: jax.Array
    k2: jax.Array
    L: jax.Array  # FTDO: bound on the disturbance's second derivative
    lambda0: jax.Array
    lambda1: jax.Array
    lambda2: jax.Array


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class SOSMCState:
    sign_integral: jax.Array  # int_0^t sign(s) dt
    observer: _ftdo.FTDOState

    @property
    def d_hat(self):
        return self.observer.z1


def init(gains: SOSMCGains, dtype) -> SOSMCState:
    return SOSMCState(jnp.zeros((), dtype), _ftdo.init(dtype))


def step(gains: SOSMCGains, state: SOSMCState, meas):
    s = meas.error
    sgn, root = sign_and_root(s, meas.smoothing.sliding)
    base = meas.rate_ref_dot + meas.a * meas.rate + gains.k1 * root - state.d_hat
    raw = (base + gains.k2 * state.sign_integral) / meas.b
    sign_integral = integrate_conditionally(meas, state.sign_integral, sgn, raw)
    cmd = saturate((base + gains.k2 * sign_integral) / meas.b, meas.iq_max)
    applied = cmd if meas.applied_cmd is None else meas.applied_cmd
    observer = _ftdo.update(
        state.observer,
        gains.L,
        (gains.lambda0, gains.lambda1, gains.lambda2),
        meas.rate,
        -meas.a * meas.rate + meas.b * applied,
        meas.period,
        _ftdo_widths(meas),
    )
    return cmd, SOSMCState(sign_integral, observer)


def _ftdo_widths(meas):
    w = meas.smoothing
    return (w.ftdo_0, w.ftdo_1, w.ftdo_2)


def sites(gains: SOSMCGains, state: SOSMCState, meas) -> dict:
    lambdas = (gains.lambda0, gains.lambda1, gains.lambda2)
    observer = _ftdo.arguments(state.observer, gains.L, lambdas, meas.rate, _ftdo_widths(meas))
    return {"sliding": meas.error, **observer}


SOSMC_FTDO = Controller(
    SOSMCGains,
    dict(k1=120.0, k2=2.5, L=15.0, lambda0=2.0, lambda1=1.5, lambda2=1.1),
    init,
    step,
    has_observer=True,
    label="SOSMC+FTDO",
    color="tab:red",
    sites=sites,
)
