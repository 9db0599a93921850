"""The plant: gimbal mechanics plus one PMSM per driven axis, as one ODE.

In ``pitch`` mode (paper Case 1) the yaw joint follows its prescribed rate signal
exactly (angle by the closed-form integral, acceleration by jvp) and only the pitch
axis is integrated; in ``two_axis`` mode both joints are integrated, each with its motor.

The time signals enter through `Exogenous`, evaluated at the time of interest; the
joint angles through their ``(sin, cos)``. Inside the loop the state's fields are
tuples with one scalar per axis (`unstack`): no small per-axis array is stacked and
sliced in every RK4 stage. `PlantState` with arrays over the axes is what the loop state
and the results hold (`stack`).
"""

import dataclasses
from dataclasses import dataclass

import jax
import jax.numpy as jnp

from . import _gimbal, _hardware, _motor, _signals
from ._fast import sin_cos, traced_once
from ._params import Params


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class PlantState:
    """Joint angles/rates and motor currents of the driven axes (``params.axes`` order);
    with a hardware effect that has its own dynamics (`_hardware`), its states too (for
    every axis when any axis has it; None when none has it)."""

    angle: jax.Array
    rate: jax.Array
    i_d: jax.Array
    i_q: jax.Array
    twist: jax.Array | None = None  # resonance: rotor angle less body joint angle, rad
    rotor_rate: jax.Array | None = None  # resonance: the rotor's joint rate, rad/s
    gyro: jax.Array | None = None  # gyro low-pass: its output y, rad/s
    gyro_rate: jax.Array | None = None  # and dy/dt, rad/s^2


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


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Exogenous:
    """The scenario's signals at one instant, SI units, tuples of scalars."""

    base_rate: tuple  # (p, q, r): base angular rate in B
    base_acc: tuple  # its time derivative
    load: tuple  # load torque per driven axis
    yaw: tuple | None  # pitch mode: prescribed yaw (angle v1, rate dv1, acceleration ddv1)


def initial_state(params: Params, dtype) -> PlantState:
    z = jnp.zeros((len(params.axes),), dtype)
    two_mass = _hardware.any_axis(params, "resonance")
    filtered = _hardware.any_axis(params, "gyro", "filtered")
    return PlantState(
        z, z, z, z, *((z, z) if two_mass else (None, None)), *((z, z) if filtered else (None, None))
    )


def unstack(x: PlantState) -> PlantState:
    """The same state with each field a tuple of per-axis scalars."""
    return jax.tree_util.tree_map(lambda a: tuple(a[k] for k in range(a.shape[0])), x)


def stack(x: PlantState) -> PlantState:
    """Inverse of `unstack`."""
    return jax.tree_util.tree_map(jnp.stack, x, is_leaf=lambda f: isinstance(f, tuple))


def scenario_signals(params: Params) -> tuple:
    """The time signals the plant reads: base rates p, q, r, the load torque of each
    driven axis, and (pitch mode) the prescribed yaw rate."""
    signals = (params.base.p, params.base.q, params.base.r)
    signals += tuple(params.axis(name).load for name in params.axes)
    if params.sim.mode == "pitch":
        signals += (params.yaw.prescribed_rate,)
    return signals


def exogenous(params: Params, t, sines=None, sine_rates=None) -> Exogenous:
    """The scenario's signals at time ``t``. ``sines`` and ``sine_rates``: where the caller
    has them (`_anchor`), the ``(sin, cos)`` of each signal's sine phases at ``t``
    and their time derivatives, in `scenario_signals` order."""
    signals = scenario_signals(params)
    sines = sines or (None,) * len(signals)
    sine_rates = sine_rates or (None,) * len(signals)
    at = [dict(sines=sc, sine_rates=dsc) for sc, dsc in zip(sines, sine_rates)]
    base = [_signals.value_and_rate(signals[i], t, **at[i]) for i in range(3)]
    loads = tuple(
        _signals.value(signals[3 + k], t, at[3 + k]["sines"]) for k in range(len(params.axes))
    )
    yaw = None
    if params.sim.mode == "pitch":
        sig, sc = signals[-1], at[-1]
        yaw = (_signals.integral(sig, t, sc["sines"]), *_signals.value_and_rate(sig, t, **sc))
    return Exogenous(tuple(v for v, _ in base), tuple(d for _, d in base), loads, yaw)


def joint_angles(params: Params, x: PlantState, exo: Exogenous) -> tuple:
    """``(v1, v2)``: yaw and pitch joint angles (`unstack` form)."""
    if params.sim.mode == "pitch":
        return (exo.yaw[0], x.angle[0])
    return (x.angle[0], x.angle[1])


def mechanics(params: Params, x: PlantState, exo: Exogenous, trig=None):
    """Joint accelerations (tuple over the driven axes) and the kinematics (eq. 1-5).

    ``x`` in `unstack` form; ``trig``: the ``(sin, cos)`` of `joint_angles`, computed
    here when not given.
    """
    if trig is None:
        trig = tuple(sin_cos(a) for a in joint_angles(params, x, exo))
    J_A, J_K = params.plant.J_A, params.plant.J_K
    net = tuple(_net_torque(params, x, exo, k, name) for k, name in enumerate(params.axes))
    if params.sim.mode == "pitch":
        _, dv1, ddv1 = exo.yaw
        ddv2, kin = _gimbal.pitch_acceleration_tuples(
            J_A, J_K, exo.base_rate, exo.base_acc, trig, (dv1, x.rate[0]), ddv1, net[0]
        )
        acc = (ddv2,)
    else:
        acc, kin = _gimbal.joint_accelerations_tuples(
            J_A, J_K, exo.base_rate, exo.base_acc, trig, x.rate, net
        )
    return acc, Kinematics(*kin)


def one_axis_mechanics(params: Params, name: str, x: PlantState, exo: Exogenous):
    """Axis ``name``'s joint acceleration and the kinematics with the other joint not
    driven by its motor: in pitch mode the yaw joint follows its prescribed rate (as in
    `mechanics`); in two-axis mode the other joint is held (rate and acceleration zero,
    at the angle in ``x``), as in an identification run with that axis locked. ``x`` in
    `unstack` form; the other axis' rate in it is ignored."""
    if params.sim.mode == "pitch":
        acc, kin = mechanics(params, x, exo)
        return acc[0], kin
    k = params.axes.index(name)
    trig = tuple(sin_cos(a) for a in joint_angles(params, x, exo))
    J_A, J_K = params.plant.J_A, params.plant.J_K
    net = _net_torque(params, x, exo, k, name)
    zero = jnp.zeros_like(x.rate[k])
    if name == "yaw":
        acc, kin = _gimbal.yaw_acceleration_tuples(
            J_A, J_K, exo.base_rate, exo.base_acc, trig, (x.rate[k], zero), net
        )
    else:
        acc, kin = _gimbal.pitch_acceleration_tuples(
            J_A, J_K, exo.base_rate, exo.base_acc, trig, (zero, x.rate[k]), zero, net
        )
    return acc, Kinematics(*kin)


def _net_torque(params: Params, x: PlantState, exo: Exogenous, k: int, name: str):
    """Net torque on the gimbal body of axis ``k`` about its joint (eq. 5): the motor's
    torque less friction and load; with a resonance the shaft's spring torque less load
    (the motor and the friction then act on the rotor, `rotor_acceleration`)."""
    axis = params.axis(name)
    hw = axis.hardware
    if hw.resonance.on:
        spring = _hardware.spring_torque(hw.resonance, x.twist[k], x.rotor_rate[k], x.rate[k])
        return spring - exo.load[k]
    tau = _motor.torque(axis.motor, x.i_q[k]) - axis.friction * x.rate[k]
    if hw.friction.on:
        tau = tau - _hardware.friction_torque(hw.friction, x.rate[k], params.smoothing.friction)
    return tau - exo.load[k]


def friction_rate(params: Params, x: PlantState, k: int, name: str):
    """The rate the joint friction acts on: the rotor's with a resonance, else the joint's."""
    return x.rotor_rate[k] if params.axis(name).hardware.resonance.on else x.rate[k]


def rotor_acceleration(params: Params, x: PlantState, exo: Exogenous, kin, k: int, name: str):
    """Two-mass axis: ``dwm/dt = (T_e - T_s - B wm - T_f(wm)) / Jm - a_stator``, the rotor's
    joint acceleration (its inertial one less the stator frame's about the axis)."""
    axis = params.axis(name)
    hw = axis.hardware
    wm = x.rotor_rate[k]
    tau = _motor.torque(axis.motor, x.i_q[k]) - axis.friction * wm
    if hw.friction.on:
        tau = tau - _hardware.friction_torque(hw.friction, wm, params.smoothing.friction)
    tau = tau - _hardware.spring_torque(hw.resonance, x.twist[k], wm, x.rate[k])
    accel = tau / hw.resonance.rotor_inertia
    return accel - _hardware.stator_acceleration(params, name, kin, exo)


@traced_once  # called at each RK4 stage: traced once
def derivative(params: Params, x: PlantState, u_d, u_q, exo: Exogenous, trig=None) -> PlantState:
    """Time derivative of the plant state (`unstack` form) with dq voltages ``u_d, u_q``
    (tuples over the axes) held; ``exo`` and ``trig`` as in `mechanics`."""
    acc, kin = mechanics(params, x, exo, trig)
    did, diq = [], []
    for k, name in enumerate(params.axes):  # eq. (6): the PMSM's dq currents
        a, b = _motor.current_derivatives(
            params.axis(name).motor, x.i_d[k], x.i_q[k], friction_rate(params, x, k, name),
            u_d[k], u_q[k],
        )  # fmt: skip
        did.append(a)
        diq.append(b)
    out = PlantState(x.rate, acc, tuple(did), tuple(diq))
    if x.twist is not None:
        twist, rotor = [], []
        for k, name in enumerate(params.axes):
            if params.axis(name).hardware.resonance.on:
                twist.append(x.rotor_rate[k] - x.rate[k])
                rotor.append(rotor_acceleration(params, x, exo, kin, k, name))
            else:  # another axis has a resonance: this one's rotor states stay at rest
                twist.append(jnp.zeros_like(x.rate[k])), rotor.append(jnp.zeros_like(x.rate[k]))
        out = dataclasses.replace(out, twist=tuple(twist), rotor_rate=tuple(rotor))
    if x.gyro is not None:
        y, dy = [], []
        for k, name in enumerate(params.axes):
            g = params.axis(name).hardware.gyro
            if g.filtered:
                a, b = _hardware.gyro_filter_derivative(
                    g, x.gyro[k], x.gyro_rate[k], kin.rate(name)
                )
            else:
                a, b = jnp.zeros_like(x.rate[k]), jnp.zeros_like(x.rate[k])
            y.append(a), dy.append(b)
        out = dataclasses.replace(out, gyro=tuple(y), gyro_rate=tuple(dy))
    return out


def rk4(f, x, h, substeps: int = 1):
    """Classic RK4 over ``h`` in ``substeps`` equal steps (pytree state); ``f(tau, x)`` is
    the derivative at the offset ``tau`` from the start (a static multiple of ``h``)."""
    add = lambda a, b, c: jax.tree_util.tree_map(lambda u, v: u + c * v, a, b)  # noqa: E731
    h = h / substeps
    for n in range(substeps):
        tn = n * h if n else 0.0  # a Python 0: the first stage is the anchor itself
        k1 = f(tn, x)
        k2 = f(tn + 0.5 * h, add(x, k1, 0.5 * h))
        k3 = f(tn + 0.5 * h, add(x, k2, 0.5 * h))
        k4 = f(tn + h, add(x, k3, h))
        x = jax.tree_util.tree_map(
            lambda x0, a, b, c, d: x0 + (h / 6.0) * (a + 2.0 * b + 2.0 * c + d), x, k1, k2, k3, k4
        )
    return x
