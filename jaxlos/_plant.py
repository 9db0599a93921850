"""The plant: gimbal mechanics plus one PMSM per driven axis, as one ODE.

In ``pitch`` mode (paper Case 1) the yaw joint follows its prescribed rate signal
exactly (angle by the closed-form integral, acceleration by jvp) and only the pitch
axis is integrated; in ``two_axis`` mode both joints are integrated, each with its motor.

Inside the loop the state's fields are tuples with one scalar per axis (`unstack`), so
no small per-axis array is stacked and sliced in every RK4 stage; `PlantState` with
arrays over the axes is what the loop state and the results hold (`stack`).
"""

from dataclasses import dataclass

import jax
import jax.numpy as jnp

from . import _gimbal, _motor, _signals
from ._numerics import sin_cos, sin_cos_near
from ._params import Params


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class PlantState:
    """Joint angles/rates and motor currents of the driven axes (``params.axes`` order)."""

    angle: jax.Array
    rate: jax.Array
    i_d: jax.Array
    i_q: jax.Array


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Kinematics:
    """Inertial rates of K and A (in their own frames) and their time derivatives."""

    omega_k: jax.Array
    omega_a: jax.Array
    domega_k: jax.Array
    domega_a: jax.Array

    def rate(self, name: str):
        """The gyro-measured, controlled rate of an axis: pitch q_a, yaw r_k (eq. 5)."""
        return self.omega_a[1] if name == "pitch" else self.omega_k[2]

    def rate_dot(self, name: str):
        return self.domega_a[1] if name == "pitch" else self.domega_k[2]


def initial_state(params: Params, dtype) -> PlantState:
    z = jnp.zeros((len(params.axes),), dtype)
    return PlantState(z, z, z, z)


def unstack(x: PlantState) -> PlantState:
    """The same state with each field a tuple of per-axis scalars."""
    return jax.tree_util.tree_map(lambda a: tuple(a[k] for k in range(a.shape[0])), x)


def stack(x: PlantState) -> PlantState:
    """Inverse of `unstack`."""
    return PlantState(*(jnp.stack(f) for f in (x.angle, x.rate, x.i_d, x.i_q)))


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Anchor:
    """A current-loop period's start as its RK4 stages use it.

    The ``(sin, cos)`` of the joint angles and of every scenario sine's phase are computed
    in full now and then (`anchor_at`: at every `step`, every `_loop.REANCHOR` rate
    samples in `simulate`) and rotated from one current-loop period to the next
    (`anchor_after`); each RK4 stage rotates them to its own time and state
    (`_numerics.rotate`, `_numerics.sin_cos_near`: no range reduction). Measured with the
    command's XLA settings, Case 2 / Case 1 / the 2-DOF mode: rotating in the stages
    +5% / +11% / +11%; rotating between periods, with a short series for the joint
    angles' small offsets, +14% / +19% / +9% more; carrying the anchor between rate
    steps, +4% / +5% / +6% more (benchmarks/README.md).
    """

    angles: tuple  # joint angles (v1, v2); in pitch mode v1 is the prescribed yaw angle
    trig: tuple  # their (sin, cos)
    base: tuple  # (sin, cos) of the sine phases of the base rates p, q, r
    loads: tuple  # ... of each driven axis' load torque
    yaw: object  # ... of the prescribed yaw rate (pitch mode), else None


def anchor_at(params: Params, t, x: PlantState) -> Anchor:
    """The `Anchor` at time ``t`` and state ``x`` (`unstack` form)."""
    base = tuple(_signals.sines_at(sig, t) for sig in (params.base.p, params.base.q, params.base.r))
    loads = tuple(_signals.sines_at(params.axis(name).load, t) for name in params.axes)
    if params.sim.mode == "pitch":
        yaw = _signals.sines_at(params.yaw.prescribed_rate, t)
        angles = (_signals.integral(params.yaw.prescribed_rate, t, 0.0, yaw), x.angle[0])
    else:
        yaw, angles = None, (x.angle[0], x.angle[1])
    return Anchor(angles, tuple(sin_cos(a) for a in angles), base, loads, yaw)


def anchor_after(params: Params, t, anchor: Anchor, dt, x: PlantState) -> Anchor:
    """The `Anchor` at ``t + dt`` and state ``x`` from ``anchor``, the one at ``t``: the
    sines' ``(sin, cos)`` rotated by their phase advance over ``dt`` (a constant per
    variant, which XLA computes once, outside the loop), the joint angles' by their
    change (`_numerics.sin_cos_near`). Equal to `anchor_at` to a few ulp, for a fraction
    of its cost (no range reduction; `anchor_at`'s ``sin`` and ``cos`` are each a fused
    loop that evaluates both polynomials). `simulate` re-anchors with `anchor_at` every
    `_loop.REANCHOR` rate samples, so the rounding does not build up over a run."""
    base = tuple(
        _signals.sines_at(sig, t, dt, sc)
        for sig, sc in zip((params.base.p, params.base.q, params.base.r), anchor.base)
    )
    loads = tuple(
        _signals.sines_at(params.axis(name).load, t, dt, sc)
        for name, sc in zip(params.axes, anchor.loads)
    )
    if params.sim.mode == "pitch":
        yaw = _signals.sines_at(params.yaw.prescribed_rate, t, dt, anchor.yaw)
        angles = (_signals.integral(params.yaw.prescribed_rate, t, dt, anchor.yaw), x.angle[0])
    else:
        yaw, angles = None, (x.angle[0], x.angle[1])
    trig = tuple(sin_cos_near(a, a0, sc0) for a, a0, sc0 in zip(angles, anchor.angles, anchor.trig))
    return Anchor(angles, trig, base, loads, yaw)


def at_anchor(params: Params, x: PlantState, anchor: Anchor) -> PlantState:
    """``x`` (`unstack` form) with its joint angles taken from ``anchor``, the anchor of
    ``x`` itself (`anchor_at` and `anchor_after` store ``x``'s angles): the same values,
    but as the anchor's own arrays the first RK4 stage recognizes them and uses the
    anchor's sin/cos as they are, instead of rotating them by zero (a loop carry gives
    the state and the anchor separate arrays)."""
    angles = anchor.angles[1:] if params.sim.mode == "pitch" else anchor.angles
    return PlantState(tuple(angles), x.rate, x.i_d, x.i_q)


def _joint_trig(angle, anchor: Anchor, k: int):
    """``(sin, cos)`` of joint angle ``k`` at a stage: the anchor's own, or rotated."""
    if angle is anchor.angles[k]:
        return anchor.trig[k]
    return sin_cos_near(angle, anchor.angles[k], anchor.trig[k])


def base_motion(params: Params, t, tau=0.0, sc=(None, None, None)):
    """Base rate ``(p, q, r)`` in B and its exact time derivative at ``t + tau``, as
    tuples (``sc``: `Anchor.base`)."""
    signals = (params.base.p, params.base.q, params.base.r)
    pairs = [_signals.value_and_rate(sig, t, tau, sc_) for sig, sc_ in zip(signals, sc)]
    return tuple(v for v, _ in pairs), tuple(d for _, d in pairs)


def mechanics(params: Params, t, x: PlantState, tau=0.0, anchor: Anchor | None = None):
    """Joint accelerations (tuple over the driven axes) and the kinematics at time
    ``t + tau``; ``x`` in `unstack` form.

    ``anchor``: the `Anchor` of a nearby state at time ``t`` (the current-loop period's
    start); ``x``'s joint angles must be within 1/16 rad of its angles for full accuracy
    (`_numerics.sin_cos_near`): a joint rate under 1250 rad/s over a 50 us period, far
    beyond the rate at which a run is flagged as diverged (3000 deg/s by default).
    ``None`` anchors at ``(t, x)`` itself (``tau`` must then be 0).
    """
    if anchor is None:
        anchor = anchor_at(params, t, x)
    J_A, J_K = params.plant.J_A, params.plant.J_K
    omega_b, domega_b = base_motion(params, t, tau, anchor.base)
    net = []
    for k, name in enumerate(params.axes):
        axis = params.axis(name)
        net.append(
            _motor.torque(axis.motor, x.i_q[k])
            - axis.friction * x.rate[k]
            - _signals.value(axis.load, t, tau, anchor.loads[k])
        )
    if params.sim.mode == "pitch":
        yaw = params.yaw.prescribed_rate
        static_zero = isinstance(tau, (int, float)) and tau == 0
        v1 = anchor.angles[0] if static_zero else _signals.integral(yaw, t, tau, anchor.yaw)
        trig = (_joint_trig(v1, anchor, 0), _joint_trig(x.angle[0], anchor, 1))
        dv1, ddv1 = _signals.value_and_rate(yaw, t, tau, anchor.yaw)
        ddv2, kin = _gimbal.pitch_acceleration_tuples(
            J_A, J_K, omega_b, domega_b, trig, (dv1, x.rate[0]), ddv1, net[0]
        )
        acc = (ddv2,)
    else:
        trig = tuple(_joint_trig(x.angle[k], anchor, k) for k in range(2))
        acc, kin = _gimbal.joint_accelerations_tuples(
            J_A, J_K, omega_b, domega_b, trig, x.rate, tuple(net)
        )
    return acc, Kinematics(*kin)


def derivative(
    params: Params, t, x: PlantState, u_d, u_q, tau=0.0, anchor: Anchor | None = None
) -> PlantState:
    """Time derivative of the plant state (`unstack` form) at ``t + tau`` with dq voltages
    ``u_d, u_q`` (tuples over the axes) held; ``anchor`` as in `mechanics`."""
    acc, _ = mechanics(params, t, x, tau, anchor)
    did, diq = [], []
    for k, name in enumerate(params.axes):
        a, b = _motor.current_derivatives(
            params.axis(name).motor, x.i_d[k], x.i_q[k], x.rate[k], u_d[k], u_q[k]
        )
        did.append(a)
        diq.append(b)
    return PlantState(x.rate, acc, tuple(did), tuple(diq))


def rk4(f, x, h, substeps: int = 1):
    """Classic RK4 over ``h`` in ``substeps`` equal steps (pytree state); ``f(tau, x)`` is
    the derivative at the offset ``tau`` from the start (a static multiple of ``h``)."""
    add = lambda a, b, c: jax.tree_util.tree_map(lambda u, v: u + c * v, a, b)  # noqa: E731
    h = h / substeps
    for n in range(substeps):
        tn = n * h if n else 0.0  # a Python 0 lets the first stage skip every rotation
        k1 = f(tn, x)
        k2 = f(tn + 0.5 * h, add(x, k1, 0.5 * h))
        k3 = f(tn + 0.5 * h, add(x, k2, 0.5 * h))
        k4 = f(tn + h, add(x, k3, h))
        x = jax.tree_util.tree_map(
            lambda x0, a, b, c, d: x0 + (h / 6.0) * (a + 2.0 * b + 2.0 * c + d), x, k1, k2, k3, k4
        )
    return x
