"""Two-axis gimbal rigid-body dynamics (paper eq. 1-5; docs/model.md, sections 2-3).

Frames: base B, outer (yaw) gimbal K turning by ``v1`` about z, inner (pitch) gimbal A
turning by ``v2`` about y. Each body's Euler equation is written in vector form with
its full inertia matrix, and the axis rows are picked afterwards; this avoids the sign
traps of the scalar forms (Ekstrand's equations):

    M_A = J_A dOmega_A + Omega_A x (J_A Omega_A)                 torque on A, in A
    pitch row:  M_A[y]                                          = net pitch torque
    yaw row:    M_K[z] + cos(v2) M_A[z] - sin(v2) M_A[x]        = net yaw torque

The accelerations enter affinely, so the rows are ``M(v) a + r0 = tau``. ``M`` is written
out from the same equations (the pitch row's coefficient of ddv2 is J_A[y, y]; see
`mass_matrix`).

Speed notes (benchmarks/README.md has the measurements): this runs in every RK4 stage of
every variant, so it is written out by component: eq. (1) differentiated by hand rather
than by a ``jax.jvp`` through the rotations, ``M`` in closed form rather than by
``jax.jacfwd``, sin/cos through `_numerics.sin_cos` (XLA's CPU sin/cos are scalar libm
calls that also stop the loop around them from vectorizing). `_axis_torques_autodiff`
keeps the autodiff form; tests/test_perf_equivalence.py holds the two equal.
"""

import jax
import jax.numpy as jnp

from ._fast import computed_together, sin_cos


def rot_bk(v1):
    """Eq. (2): rotation from base B to yaw frame K (about z by v1)."""
    c, s = jnp.cos(v1), jnp.sin(v1)
    z, o = jnp.zeros_like(c), jnp.ones_like(c)
    return jnp.stack([jnp.stack([c, s, z]), jnp.stack([-s, c, z]), jnp.stack([z, z, o])])


def rot_ka(v2):
    """Eq. (2): rotation from yaw frame K to pitch frame A (about y by v2)."""
    c, s = jnp.cos(v2), jnp.sin(v2)
    z, o = jnp.zeros_like(c), jnp.ones_like(c)
    return jnp.stack([jnp.stack([c, z, -s]), jnp.stack([z, o, z]), jnp.stack([s, z, c])])


def gimbal_rates(omega_b, v1, dv1, v2, dv2):
    """Eq. (1): inertial rates of K (in K) and A (in A) from the base rate and joint motion.

    Written out by component (not as 3x3 products) so that XLA fuses it into the loop.
    """
    p, q, r = omega_b[0], omega_b[1], omega_b[2]
    s1, c1 = sin_cos(v1)
    s2, c2 = sin_cos(v2)
    kx = c1 * p + s1 * q
    ky = -s1 * p + c1 * q
    kz = r + dv1
    omega_k = jnp.stack([kx, ky, kz])
    omega_a = jnp.stack([c2 * kx - s2 * kz, ky + dv2, s2 * kx + c2 * kz])
    return omega_k, omega_a


def _matvec(J, w):
    return jnp.stack([J[i, 0] * w[0] + J[i, 1] * w[1] + J[i, 2] * w[2] for i in range(3)])


def _cross(a, b):
    return jnp.stack(
        [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
    )


def euler_torque(J, omega, domega):
    """Torque a body needs for its motion: ``J dOmega + Omega x (J Omega)`` (body frame)."""
    return _matvec(J, domega) + _cross(omega, _matvec(J, omega))


def kinetic_energy(J_A, J_K, omega_b, v1, dv1, v2, dv2):
    """Rotational kinetic energy of both gimbals (used to check the dynamics)."""
    omega_k, omega_a = gimbal_rates(omega_b, v1, dv1, v2, dv2)
    return 0.5 * (omega_k @ _matvec(J_K, omega_k) + omega_a @ _matvec(J_A, omega_a))


def _joint_kinematics(omega_b, domega_b, s1c1, s2c2, dq, ddq):
    """Eq. (1) and its time derivative, component by component.

    Args:
        omega_b, domega_b: base rate ``(p, q, r)`` in B and its time derivative.
        s1c1, s2c2: ``(sin, cos)`` of the joint angles v1, v2.
        dq, ddq: joint rates ``(dv1, dv2)`` and accelerations ``(ddv1, ddv2)``.
    Returns:
        ``(omega_k, omega_a, domega_k, domega_a)``, each a 3-tuple of arrays.

    The derivatives are eq. (1) differentiated by hand (``d(c1)/dt = -s1 dv1`` and so
    on); `_axis_torques_autodiff` takes them by ``jax.jvp`` instead and the tests hold
    the two equal. Tuples, not stacked arrays, keep every term a plain elementwise op.
    """
    p, q, r = omega_b
    dp, dq_, dr = domega_b
    (s1, c1), (s2, c2) = s1c1, s2c2
    dv1, dv2 = dq
    ddv1, ddv2 = ddq
    kx = c1 * p + s1 * q
    ky = -s1 * p + c1 * q
    kz = r + dv1
    dkx = c1 * dp + s1 * dq_ + dv1 * ky
    dky = -s1 * dp + c1 * dq_ - dv1 * kx
    dkz = dr + ddv1
    ax = c2 * kx - s2 * kz
    az = s2 * kx + c2 * kz
    omega_a = (ax, ky + dv2, az)
    domega_a = (c2 * dkx - s2 * dkz - dv2 * az, dky + ddv2, s2 * dkx + c2 * dkz + dv2 * ax)
    return (kx, ky, kz), omega_a, (dkx, dky, dkz), domega_a


def _row(J, i, w):
    return J[i, 0] * w[0] + J[i, 1] * w[1] + J[i, 2] * w[2]


def _euler_rows(J, omega, domega, rows):
    """Rows ``rows`` of ``J dOmega + Omega x (J Omega)`` (`euler_torque`), as a tuple."""
    h = [_row(J, i, omega) for i in range(3)]
    cross = (
        omega[1] * h[2] - omega[2] * h[1],
        omega[2] * h[0] - omega[0] * h[2],
        omega[0] * h[1] - omega[1] * h[0],
    )
    return tuple(_row(J, i, domega) + cross[i] for i in rows)


def _base_motion(base_rate, t):
    """Base rate ``(p, q, r)`` and its exact time derivative (jvp of the scenario signal)."""
    omega_b, domega_b = jax.jvp(base_rate, (t,), (jnp.ones_like(t),))
    return tuple(omega_b[i] for i in range(3)), tuple(domega_b[i] for i in range(3))


def _stack_kinematics(kin):
    return tuple(jnp.stack(v) for v in kin)


def _yaw_pitch_rows(J_A, J_K, s2c2, kin):
    """The yaw and pitch rows (module docstring) for kinematics ``kin``."""
    omega_k, omega_a, domega_k, domega_a = kin
    m_ax, m_ay, m_az = _euler_rows(J_A, omega_a, domega_a, (0, 1, 2))
    (m_kz,) = _euler_rows(J_K, omega_k, domega_k, (2,))
    s2, c2 = s2c2
    return m_kz + c2 * m_az - s2 * m_ax, m_ay


def _axis_torques(J_A, J_K, base_rate, t, q, dq, ddq):
    """Torques ``[yaw, pitch]`` the axes need for joint accelerations ``ddq`` (affine in
    ddq), and the kinematics ``(omega_k, omega_a, domega_k, domega_a)``."""
    omega_b, domega_b = _base_motion(base_rate, t)
    s2c2 = sin_cos(q[1])
    kin = _joint_kinematics(
        omega_b, domega_b, sin_cos(q[0]), s2c2, (dq[0], dq[1]), (ddq[0], ddq[1])
    )
    return jnp.stack(_yaw_pitch_rows(J_A, J_K, s2c2, kin)), _stack_kinematics(kin)


def _axis_torques_autodiff(J_A, J_K, base_rate, t, q, dq, ddq):
    """`_axis_torques` with every derivative by ``jax.jvp`` (the reference the tests use)."""

    def rates(q, dq, t):
        return gimbal_rates(base_rate(t), q[0], dq[0], q[1], dq[1])

    (omega_k, omega_a), (domega_k, domega_a) = jax.jvp(
        rates, (q, dq, t), (dq, ddq, jnp.ones_like(t))
    )
    m_a = euler_torque(J_A, omega_a, domega_a)
    m_k = euler_torque(J_K, omega_k, domega_k)
    c2, s2 = jnp.cos(q[1]), jnp.sin(q[1])
    yaw = m_k[2] + c2 * m_a[2] - s2 * m_a[0]
    return jnp.stack([yaw, m_a[1]]), (omega_k, omega_a, domega_k, domega_a)


def mass_matrix(J_A, J_K, v2):
    """``M(v2)``: coefficients of ``(ddv1, ddv2)`` in the (yaw, pitch) rows of `_axis_torques`.

    The joint accelerations enter only through ``dOmega_K = [.., .., ddv1]`` and
    ``dOmega_A = [-s2 ddv1, ddv2, c2 ddv1]`` (eq. 1 differentiated), so
    ``M = [[J_K[z,z] + c2 t_z - s2 t_x, c2 J_A[z,y] - s2 J_A[x,y]], [t_y, J_A[y,y]]]``
    with ``t = J_A [-s2, 0, c2]``, summed in the order ``jax.jacfwd`` of the rows takes
    (so the two agree to the last bit).
    """
    return jnp.stack([jnp.stack(row) for row in _mass_matrix(J_A, J_K, sin_cos(v2))])


def _mass_matrix(J_A, J_K, s2c2):
    """`mass_matrix` as nested tuples (rows): a stacked ``M`` inside the loop made XLA
    write each row as a concatenate in every RK4 stage."""
    s2, c2 = s2c2
    t_x = J_A[0, 0] * -s2 + J_A[0, 2] * c2
    t_y = J_A[1, 0] * -s2 + J_A[1, 2] * c2
    t_z = J_A[2, 0] * -s2 + J_A[2, 2] * c2
    m_yaw_yaw = J_K[2, 2] + c2 * t_z - s2 * t_x
    m_yaw_pitch = c2 * J_A[2, 1] - s2 * J_A[0, 1]
    return (m_yaw_yaw, m_yaw_pitch), (t_y, J_A[1, 1])


def pitch_acceleration(J_A, J_K, base_rate, t, q, dq, ddv1, pitch_torque):
    """Pitch joint acceleration with the yaw motion prescribed (paper Case 1).

    Args:
        q, dq: joint angles and rates ``[v1, v2]``, ``[dv1, dv2]``.
        ddv1: the prescribed yaw joint acceleration.
        pitch_torque: net torque on the pitch axis (motor - friction - load).
    Returns:
        ``(ddv2, (omega_k, omega_a, domega_k, domega_a))``.
    """
    omega_b, domega_b = _base_motion(base_rate, t)
    trig = (sin_cos(q[0]), sin_cos(q[1]))
    ddv2, kin = pitch_acceleration_tuples(
        J_A, J_K, omega_b, domega_b, trig, (dq[0], dq[1]), ddv1, pitch_torque
    )
    return ddv2, _stack_kinematics(kin)


def joint_accelerations(J_A, J_K, base_rate, t, q, dq, torques):
    """Both joint accelerations for the closed-loop 2-DOF mode.

    Solves the 2x2 system ``M(q) a = torques - r0(q, dq, t)`` from the yaw and pitch rows.
    Returns ``(ddq, (omega_k, omega_a, domega_k, domega_a))``.
    """
    omega_b, domega_b = _base_motion(base_rate, t)
    trig = (sin_cos(q[0]), sin_cos(q[1]))
    ddq, kin = joint_accelerations_tuples(
        J_A, J_K, omega_b, domega_b, trig, (dq[0], dq[1]), (torques[0], torques[1])
    )
    return jnp.stack(ddq), _stack_kinematics(kin)


# The simulator's forms of the two functions above: the base motion given as values,
# per-axis quantities as tuples of scalars and tuples out, so that no small array is
# stacked and sliced again inside the loop (measured: stacking the two joints' values
# made XLA emit concatenate fusions that recomputed the whole dynamics per element).
# The joint angles come as their ``trig = ((sin v1, cos v1), (sin v2, cos v2))``: the
# loop computes those once per current-loop period and rotates them in the RK4 stages.


def pitch_acceleration_tuples(J_A, J_K, omega_b, domega_b, trig, dq, ddv1, pitch_torque):
    """`pitch_acceleration` with ``omega_b, domega_b, dq`` as tuples, the joint angles as
    ``trig``; tuples out."""
    args = (omega_b, domega_b, trig[0], trig[1], dq)
    kin0 = _joint_kinematics(*args, (ddv1, jnp.zeros_like(ddv1)))
    (r0,) = _euler_rows(J_A, kin0[1], kin0[3], (1,))
    ddv2 = (pitch_torque - r0) / J_A[1, 1]  # the pitch row's coefficient of ddv2 (mass_matrix)
    return ddv2, _joint_kinematics(*args, (ddv1, ddv2))


def yaw_acceleration_tuples(J_A, J_K, omega_b, domega_b, trig, dq, yaw_torque):
    """The yaw joint acceleration with the pitch joint held (its acceleration zero, the
    pitch motor taking whatever torque that needs): the yaw row alone, as
    `pitch_acceleration_tuples` takes the pitch row."""
    args = (omega_b, domega_b, trig[0], trig[1], dq)
    zero = jnp.zeros_like(dq[0])
    r0, _ = _yaw_pitch_rows(J_A, J_K, trig[1], _joint_kinematics(*args, (zero, zero)))
    ddv1 = (yaw_torque - r0) / _mass_matrix(J_A, J_K, trig[1])[0][0]
    return ddv1, _joint_kinematics(*args, (ddv1, zero))


def joint_accelerations_tuples(J_A, J_K, omega_b, domega_b, trig, dq, torques):
    """`joint_accelerations` with every argument but the inertias as tuples, the joint
    angles as ``trig``; tuples out."""
    s1c1, s2c2 = trig
    args = (omega_b, domega_b, s1c1, s2c2, dq)
    zero = jnp.zeros_like(dq[0])
    r0 = _yaw_pitch_rows(J_A, J_K, s2c2, _joint_kinematics(*args, (zero, zero)))
    m = _mass_matrix(J_A, J_K, s2c2)
    rhs = (torques[0] - r0[0], torques[1] - r0[1])
    det = m[0][0] * m[1][1] - m[0][1] * m[1][0]
    # Cramer's rule, both accelerations from one fused loop (`computed_together`): as two
    # loops, each would compute the kinematics and rows both need (benchmarks/README.md).
    ddq = computed_together(
        (m[1][1] * rhs[0] - m[0][1] * rhs[1]) / det, (m[0][0] * rhs[1] - m[1][0] * rhs[0]) / det
    )
    return ddq, _joint_kinematics(*args, ddq)
