"""Carried sin/cos: a current-loop period's trigonometry, rotated instead of recomputed.

Every RK4 stage needs the ``(sin, cos)`` of the joint angles and of each scenario sine's
phase. An `Anchor` holds them at a period's start (`at`, from scratch, with range
reduction); the stages rotate them by their small offsets (`stage`: angle addition, the
offsets' own sin/cos depend on no time, so XLA computes them once, outside the loop),
and the next period's anchor is this one rotated over the period (`advanced`). The loop
computes an anchor from scratch every `REANCHOR` rate samples, so that rounding does not
build up. Results equal evaluating each stage from scratch to a few ulp.
"""

import dataclasses
from dataclasses import dataclass

import jax
import jax.numpy as jnp

from . import _plant, _signals
from ._fast import rotate, sin_cos, sin_cos_near

REANCHOR = 32  # rate samples between anchors computed from scratch


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Anchor:
    """The trigonometry at a current-loop period's start."""

    angles: tuple  # joint angles (v1, v2); in pitch mode v1 is the prescribed yaw angle
    trig: tuple  # their (sin, cos)
    sines: tuple  # (sin, cos) of each scenario signal's sine phases (`_plant.scenario_signals`)


def _is_zero(tau) -> bool:
    return isinstance(tau, (int, float)) and tau == 0


def _rotated(sig, sc, tau):
    """``(sin, cos)`` of ``sig``'s sine phases ``tau`` later than ``sc``, and their rates."""
    if not _signals.count(sig, "sine"):
        return sc, None
    w = 2 * jnp.pi * sig.sine_freq
    rates = (w * sc[1], -w * sc[0])
    if _is_zero(tau):
        return sc, rates
    delta = sin_cos(w * tau)
    return rotate(sc, delta), rotate(rates, delta)


def at(params, t, x) -> Anchor:
    """The anchor at time ``t`` for plant state ``x`` (`_plant.unstack` form)."""
    sines = tuple(_signals.sine_phases(sig, t) for sig in _plant.scenario_signals(params))
    exo = _plant.exogenous(params, t, sines)
    angles = _plant.joint_angles(params, x, exo)
    return Anchor(angles, tuple(sin_cos(a) for a in angles), sines)


def advanced(params, t, anchor: Anchor, dt, x) -> Anchor:
    """The anchor at ``t + dt`` for state ``x``, from ``anchor``, the one at ``t``."""
    sines = tuple(
        _rotated(sig, sc, dt)[0] for sig, sc in zip(_plant.scenario_signals(params), anchor.sines)
    )
    if params.sim.mode == "pitch":
        yaw = _plant.scenario_signals(params)[-1]
        angles = (_signals.integral(yaw, t + dt, sines[-1]), x.angle[0])
    else:
        angles = (x.angle[0], x.angle[1])
    trig = tuple(sin_cos_near(a, a0, sc0) for a, a0, sc0 in zip(angles, anchor.angles, anchor.trig))
    return Anchor(angles, trig, sines)


def attach(params, x, anchor: Anchor):
    """``x`` with its joint angles taken from ``anchor`` (the anchor of ``x`` itself): the
    same values, but as the anchor's own arrays the first stage recognizes them and uses
    the anchor's sin/cos as they are (a loop carry gives state and anchor separate arrays)."""
    angles = anchor.angles[1:] if params.sim.mode == "pitch" else anchor.angles
    return dataclasses.replace(x, angle=tuple(angles))


def stage(params, t, tau, x, anchor: Anchor):
    """`_plant.Exogenous` and joint-angle ``(sin, cos)`` at time ``t + tau`` and state ``x``
    (within `_fast.SMALL_ANGLE` of the anchor's angles), from ``anchor``, the one at ``t``."""
    rotated = [
        _rotated(sig, sc, tau) for sig, sc in zip(_plant.scenario_signals(params), anchor.sines)
    ]
    sines, rates = tuple(r[0] for r in rotated), tuple(r[1] for r in rotated)
    exo = _plant.exogenous(params, t if _is_zero(tau) else t + tau, sines, rates)
    if params.sim.mode == "pitch" and _is_zero(tau):
        exo = _plant.Exogenous(
            exo.base_rate, exo.base_acc, exo.load, (anchor.angles[0],) + exo.yaw[1:]
        )
    angles = _plant.joint_angles(params, x, exo)
    trig = tuple(
        anchor.trig[k]
        if a is anchor.angles[k]
        else sin_cos_near(a, anchor.angles[k], anchor.trig[k])
        for k, a in enumerate(angles)
    )
    return exo, trig
