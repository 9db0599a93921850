"""Scenario time signals: a constant plus smooth steps, sinusoids and linear chirps.

A `Signal` is a pytree of arrays, so every amplitude, time and frequency can be vmapped
over and differentiated. A term kind with no entries (an array of length 0 on its last
axis) traces no code. Time derivatives are exact, by ``jax.jvp``.

Every function here takes the time ``t`` and, optionally, ``sines``: the ``(sin, cos)``
of the sine terms' phases at ``t`` where the caller already has them (the loop carries
them from one RK4 stage to the next, `_anchor`); otherwise they are computed.
"""

from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np

from ._fast import sin_cos


def _none():
    return np.zeros((0,))


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Signal:
    """``const + sum_i steps_i(t) + sum_j sines_j(t) + sum_k chirps_k(t)``, with

    - step: ``amp h((t - t0) / rise)``, ``h`` the C1 smoothstep ``3s^2 - 2s^3`` on ``s``
      clipped to [0, 1], so that its derivative is finite;
    - sine: ``amp sin(2 pi f t + phase)``;
    - chirp (swept sine): zero before ``t0``, then ``amp sin(phi(t - t0))`` with the
      frequency swept linearly from ``f0`` to ``f1`` over ``duration`` and held at ``f1``
      after it.
    """

    const: jax.Array
    step_amp: jax.Array
    step_t0: jax.Array
    step_rise: jax.Array
    sine_amp: jax.Array
    sine_freq: jax.Array  # Hz
    sine_phase: jax.Array  # rad
    chirp_amp: jax.Array = field(default_factory=_none)
    chirp_f0: jax.Array = field(default_factory=_none)  # Hz
    chirp_f1: jax.Array = field(default_factory=_none)  # Hz
    chirp_t0: jax.Array = field(default_factory=_none)  # s
    chirp_duration: jax.Array = field(default_factory=_none)  # s


TERMS = {  # term kind -> (its fields, the padding that makes an entry contribute nothing)
    "step": (("step_amp", 0.0), ("step_t0", 0.0), ("step_rise", 1.0)),
    "sine": (("sine_amp", 0.0), ("sine_freq", 0.0), ("sine_phase", 0.0)),
    "chirp": (("chirp_amp", 0.0), ("chirp_f0", 0.0), ("chirp_f1", 0.0), ("chirp_t0", 0.0),
              ("chirp_duration", 1.0)),
}  # fmt: skip


def constant(value=0.0) -> Signal:
    """A constant signal with no other terms."""
    empty = _none()
    return Signal(np.asarray(float(value)), empty, empty, empty, empty, empty, empty)


def count(sig: Signal, kind: str) -> int:
    """How many terms of ``kind`` a signal has: static (the arrays' last axis)."""
    return np.shape(getattr(sig, TERMS[kind][0][0]))[-1]


def padded(sig: Signal, counts: dict) -> Signal:
    """``sig`` with each term kind padded to ``counts[kind]`` entries that add nothing, so
    that signals of different scenarios share one compiled structure."""
    out = {}
    for kind, fields in TERMS.items():
        n = counts.get(kind, count(sig, kind))
        for name, fill in fields:
            x = np.asarray(getattr(sig, name))
            extra = np.full(x.shape[:-1] + (n - x.shape[-1],), fill, dtype=x.dtype)
            out[name] = np.concatenate([x, extra], axis=-1)
    return Signal(sig.const, **out)


def sine_phases(sig: Signal, t):
    """``(sin, cos)`` of every sine term's phase ``2 pi f t + phase``."""
    return sin_cos(2 * jnp.pi * sig.sine_freq * t + sig.sine_phase)


def _smoothstep_arg(sig: Signal, t):
    return jnp.clip((t - sig.step_t0) / sig.step_rise, 0.0, 1.0)


def _chirp_phase(sig: Signal, t):
    """The chirps' phases at ``t`` (0 before ``t0``) and their integral's terms."""
    tau = jnp.maximum(t - sig.chirp_t0, 0.0)
    sweep = jnp.minimum(tau, sig.chirp_duration)
    rate = (sig.chirp_f1 - sig.chirp_f0) / sig.chirp_duration  # Hz per second
    cycles = sig.chirp_f0 * sweep + 0.5 * rate * sweep * sweep + sig.chirp_f1 * (tau - sweep)
    return 2 * jnp.pi * cycles


def chirp(sig: Signal, t):
    """Sum of the chirp terms at ``t``."""
    return jnp.sum(sig.chirp_amp * sin_cos(_chirp_phase(sig, t))[0], axis=-1)


def value(sig: Signal, t, sines=None):
    """The signal at time ``t``."""
    out = sig.const
    if count(sig, "step"):
        s = _smoothstep_arg(sig, t)
        out = out + jnp.sum(sig.step_amp * s * s * (3.0 - 2.0 * s), axis=-1)
    if count(sig, "sine"):
        sin = (sine_phases(sig, t) if sines is None else sines)[0]
        out = out + jnp.sum(sig.sine_amp * sin, axis=-1)
    if count(sig, "chirp"):
        out = out + chirp(sig, t)
    return out


def value_and_rate(sig: Signal, t, sines=None, sine_rates=None):
    """The signal and its exact time derivative at ``t``. ``sine_rates``: the time
    derivative of ``sines``, where the caller has it."""
    one = jnp.ones_like(t)
    if sines is None or not count(sig, "sine"):
        return jax.jvp(lambda tt: value(sig, tt), (t,), (one,))
    if sine_rates is None:
        w = 2 * jnp.pi * sig.sine_freq
        sine_rates = (w * sines[1], -w * sines[0])
    return jax.jvp(lambda tt, sc: value(sig, tt, sc), (t, sines), (one, sine_rates))


def integral(sig: Signal, t, sines=None):
    """Integral of the signal from 0 to ``t >= 0`` (steps start at ``t0 >= 0``; the
    prescribed yaw angle needs it, so chirps, whose integral is no closed form, are
    refused there by the config reader)."""
    if count(sig, "chirp"):
        raise ValueError("integral: a signal with chirp terms has no closed-form integral")
    out = sig.const * t
    if count(sig, "step"):
        s = _smoothstep_arg(sig, t)
        # int_0^s (3u^2 - 2u^3) du = s^3 - s^4 / 2, reaching 1/2 at s = 1.
        steps = sig.step_amp * (
            sig.step_rise * s**3 * (1.0 - 0.5 * s)
            + jnp.maximum(t - sig.step_t0 - sig.step_rise, 0.0)
        )
        out = out + jnp.sum(steps, axis=-1)
    if count(sig, "sine"):
        w = 2 * jnp.pi * sig.sine_freq
        safe_w = jnp.where(w > 0, w, 1.0)
        sin_phase, cos_phase = sin_cos(sig.sine_phase)
        cos_now = (sine_phases(sig, t) if sines is None else sines)[1]
        sine_int = jnp.where(
            w > 0,
            sig.sine_amp * (cos_phase - cos_now) / safe_w,
            sig.sine_amp * sin_phase * t,
        )
        out = out + jnp.sum(sine_int, axis=-1)
    return out
