"""Scenario time signals: sums of a constant, smooth steps and sinusoids.

A `Signal` is a pytree of arrays, so amplitudes, start times and frequencies can be
vmapped over and differentiated. Time derivatives are taken with ``jax.jvp``; the
integral from 0 is closed-form (the prescribed yaw angle needs it). Sines go through the
vectorizable `_numerics.sin_cos`.

Every function takes the time as ``t + tau`` and optionally ``sc``, the sines' phases'
``(sin, cos)`` at ``t`` (`sines_at`): the RK4 stages of a current-loop period share ``t``
(the period's start) and ``sc``, and rotate ``sc`` by the phase advance over their
offset ``tau``, whose sine and cosine depend on no time (XLA computes them once,
outside the loop).
"""

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from ._numerics import rotate, sin_cos


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Signal:
    """``const + sum_i step_amp_i h((t - t0_i)/rise_i) + sum_j amp_j sin(2 pi f_j t + phase_j)``.

    ``h`` is the C1 smoothstep ``3s^2 - 2s^3`` on ``s`` clipped to [0, 1]: a step that
    takes ``rise`` seconds, so its derivative is finite (design.md 2.4).
    """

    const: jax.Array
    step_amp: jax.Array
    step_t0: jax.Array
    step_rise: jax.Array
    sine_amp: jax.Array
    sine_freq: jax.Array  # Hz
    sine_phase: jax.Array  # rad


def constant(value=0.0) -> Signal:
    """A constant signal with no steps or sinusoids."""
    empty = np.zeros((0,))
    return Signal(np.asarray(float(value)), empty, empty, empty, empty, empty, empty)


def _ramp(sig, t):
    return jnp.clip((t - sig.step_t0) / sig.step_rise, 0.0, 1.0)


def _count(terms):
    """How many steps or sines a signal has: static (the arrays' last axis), so a signal
    without any traces no code for them (most scenario signals are constants, and every
    traced operation costs compile time in each RK4 stage and its derivatives)."""
    return terms.shape[-1]


def sines_at(sig: Signal, t, tau=0.0, sc=None):
    """``(sin, cos)`` of every sine's phase ``2 pi f (t + tau) + phase`` (``sc``: those at
    ``t``, rotated by the phase advance over ``tau`` when given)."""
    if not _count(sig.sine_freq):
        return sig.sine_freq, sig.sine_freq  # empty
    if sc is None:
        return sin_cos(2 * jnp.pi * sig.sine_freq * (t + tau) + sig.sine_phase)
    if isinstance(tau, (int, float)) and tau == 0:
        return sc
    return rotate(sc, sin_cos(2 * jnp.pi * sig.sine_freq * tau))


def value(sig: Signal, t, tau=0.0, sc=None):
    """Signal value at time ``t + tau``."""
    out = sig.const
    if _count(sig.step_amp):
        s = _ramp(sig, t + tau)
        out = out + jnp.sum(sig.step_amp * s * s * (3.0 - 2.0 * s), axis=-1)
    if _count(sig.sine_amp):
        out = out + jnp.sum(sig.sine_amp * sines_at(sig, t, tau, sc)[0], axis=-1)
    return out


def integral(sig: Signal, t, tau=0.0, sc=None):
    """Integral of the signal from 0 to ``t + tau`` (``t + tau >= 0``; steps assumed to start
    at t0 >= 0)."""
    end = t + tau
    out = sig.const * end
    if _count(sig.step_amp):
        s = _ramp(sig, end)
        # int_0^s (3u^2 - 2u^3) du = s^3 - s^4 / 2, reaching 1/2 at s = 1.
        steps = sig.step_amp * (
            sig.step_rise * s**3 * (1.0 - 0.5 * s)
            + jnp.maximum(end - sig.step_t0 - sig.step_rise, 0.0)
        )
        out = out + jnp.sum(steps, axis=-1)
    if _count(sig.sine_amp):
        w = 2 * jnp.pi * sig.sine_freq
        safe_w = jnp.where(w > 0, w, 1.0)
        sin_phase, cos_phase = sin_cos(sig.sine_phase)
        sine_int = jnp.where(
            w > 0,
            sig.sine_amp * (cos_phase - sines_at(sig, t, tau, sc)[1]) / safe_w,
            sig.sine_amp * sin_phase * end,
        )
        out = out + jnp.sum(sine_int, axis=-1)
    return out


def value_and_rate(sig: Signal, t, tau=0.0, sc=None):
    """Signal value and its exact time derivative at ``t + tau`` (by forward-mode autodiff)."""
    one = jnp.ones_like(t)
    if sc is None or not _count(sig.sine_amp):
        return jax.jvp(lambda tt: value(sig, tt, tau), (t,), (one,))
    w = 2 * jnp.pi * sig.sine_freq
    dsc = (w * sc[1], -w * sc[0])  # d/dt of (sin, cos) of the phases at t
    return jax.jvp(lambda tt, s: value(sig, tt, tau, s), (t, sc), (one, dsc))
