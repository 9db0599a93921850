"""Finite-time (terminal sliding mode) rate controller (paper Section IV, (3)):
``iq* = (dw_ref - g(w) + k1 |s|^1/2 sign(s) + k2 s) / b``."""

from dataclasses import dataclass

import jax

from .._numerics import spow
from ._base import Controller, saturate


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class FTCGains:
    k1: jax.Array
    k2: jax.Array


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class FTCState:
    pass


def init(gains: FTCGains, dtype) -> FTCState:
    return FTCState()


def step(gains: FTCGains, state: FTCState, meas):
    s, w = meas.error, meas.smoothing.sliding
    raw = (
        meas.rate_ref_dot + meas.a * meas.rate + gains.k1 * spow(s, 0.5, w) + gains.k2 * s
    ) / meas.b
    return saturate(raw, meas.iq_max), state


def sites(gains: FTCGains, state: FTCState, meas) -> dict:
    return {"sliding": meas.error}


FTC = Controller(
    FTCGains, dict(k1=120.0, k2=10.0), init, step, label="FTC", color="tab:green", sites=sites
)
