"""The gimbal as built: joint friction with stiction, the motor-payload structural
resonance, the gyro's bandwidth and errors, the current sensor (docs/model.md, section 12).

Each effect is off by default and switched on by its config table (``[pitch.friction]``,
``[pitch.resonance]``, ``[pitch.gyro]``, ``[pitch.current_sensor]``, the same for yaw).
Whether an effect is in the loop is static structure (an ``on`` switch), so the paper's
configs compile to the loop they always had; every value is a leaf (vmapped, swept,
differentiated, fitted).

    friction     T_f = (Fc + (Fs - Fc) exp(-(w / ws)^2)) sign(w)      (+ B w, the viscous
                 term the axis always had); sign(w) is the smoothing site ``friction``
    resonance    Jm dwm/dt = T_e - T_s - T_f(wm) - B wm - Jm a_stator
                 T_s = k (th_m - th_b) + c (wm - wb) drives the gimbal body
    gyro         y'' = wn^2 (w - y) - 2 zeta wn y'                   (sensor bandwidth)
                 out = Q_lsb( y (1 + scale) + bias + n_white )
                 bias: first-order Gauss-Markov, correlation time Tc
    current      i_seen = Q_lsb( i + n )                           (what the STW loops see)
"""

from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np

from . import _numerics

DEG = np.pi / 180.0
# Allan deviation of a first-order Gauss-Markov process of std sigma and correlation time
# Tc peaks at 0.6178 sigma (near tau = 1.89 Tc); IEEE Std 952 reads a bias-instability
# level B off a flat floor at 0.664 B. The Gauss-Markov std that puts the peak on that
# floor: sigma = (0.664 / 0.6178) B.
GM_ALLAN_PEAK = 0.6178
FLICKER_FLOOR = 0.664


def static(**kwargs):
    return field(metadata=dict(static=True), **kwargs)


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Friction:
    """Coulomb and stiction with a Stribeck curve, on the joint (or rotor) rate."""

    coulomb: jax.Array  # Fc, N m
    stiction: jax.Array  # Fs >= Fc, N m (breakaway torque)
    stribeck: jax.Array  # ws, rad/s
    on: bool = static(default=False)


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Resonance:
    """Two-mass axis: motor rotor coupled to the gimbal body by a torsional spring."""

    rotor_inertia: jax.Array  # Jm, kg m^2
    stiffness: jax.Array  # k, N m / rad
    damping: jax.Array  # c, N m s / rad
    on: bool = static(default=False)


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Gyro:
    """The rate gyro on the gimbal body (IEEE Std 952 terms)."""

    bandwidth: jax.Array  # wn of the second-order low-pass, rad/s
    damping: jax.Array  # its damping ratio
    arw: jax.Array  # angle random walk, rad / sqrt(s)
    bias_std: jax.Array  # stationary std of the Gauss-Markov bias, rad/s
    correlation_time: jax.Array  # of the bias, s
    scale_error: jax.Array  # scale-factor error, a fraction (1e-4 = 100 ppm)
    lsb: jax.Array  # rate quantization step, rad/s
    on: bool = static(default=False)
    filtered: bool = static(default=False)
    biased: bool = static(default=False)
    quantized: bool = static(default=False)


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class CurrentSensor:
    """Noise and quantization of the i_d, i_q the current loops see."""

    noise_std: jax.Array  # A, per current-loop sample
    lsb: jax.Array  # A
    on: bool = static(default=False)
    noisy: bool = static(default=False)
    quantized: bool = static(default=False)


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Hardware:
    """One axis' hardware effects (each off unless its config table is given)."""

    friction: Friction
    resonance: Resonance
    gyro: Gyro
    current_sensor: CurrentSensor


def off(dtype=float) -> Hardware:
    """Every effect off (the paper's ideal axis); the values are those a table's defaults
    would give, so the leaves' shapes do not depend on the switches."""
    z = lambda v=0.0: np.asarray(v, dtype)  # noqa: E731
    return Hardware(
        Friction(z(), z(), z(DEG)),
        Resonance(z(1e-3), z(1.0), z(1.0)),
        Gyro(z(1.0), z(0.7), z(), z(), z(1.0), z(), z(1.0)),
        CurrentSensor(z(), z(1.0)),
    )


# -- physics ----------------------------------------------------------------------------


def friction_torque(f: Friction, w, eps=0.0):
    """Coulomb + stiction (Stribeck) torque opposing the rate ``w``, without the viscous
    term; ``eps`` smooths its sign (0: exact)."""
    x = w / f.stribeck
    level = f.coulomb + (f.stiction - f.coulomb) * jnp.exp(-x * x)
    return level * _numerics.sign(w, eps)


def spring_torque(r: Resonance, twist, rotor_rate, body_rate):
    """The shaft's torque on the gimbal body: ``k (th_m - th_b) + c (wm - wb)``."""
    return r.stiffness * twist + r.damping * (rotor_rate - body_rate)


def gyro_filter_derivative(g: Gyro, y, dy, rate):
    """The sensor's second-order low-pass ``wn^2 / (s^2 + 2 zeta wn s + wn^2)`` as an ODE
    in ``(y, dy)`` driven by the body's true inertial rate."""
    wn = g.bandwidth
    return dy, wn * (wn * (rate - y) - 2.0 * g.damping * dy)


def gyro_white_std(g: Gyro, gyro_std, Ts):
    """Std per rate sample of the white rate noise: the config's ``gyro_std`` and the
    angle random walk ``N / sqrt(Ts)``, independent, added in power."""
    return jnp.sqrt(gyro_std * gyro_std + g.arw * g.arw / Ts)


def quantize(x, lsb):
    """Round to the nearest multiple of ``lsb`` (zero gradient: a quantizer is flat)."""
    return lsb * jnp.round(x / lsb)


def gyro_output(g: Gyro, rate, bias, white):
    """What the gyro reports for the filtered (or true) rate ``rate``, its current bias and
    the white noise sample ``white`` (rad/s)."""
    out = rate * (1.0 + g.scale_error) + white
    if g.biased:
        out = out + bias
    return quantize(out, g.lsb) if g.quantized else out


def bias_next(g: Gyro, bias, Ts, draw):
    """The Gauss-Markov bias one rate period later (exact discretization, stationary std
    ``bias_std``): ``b' = phi b + sqrt(1 - phi^2) bias_std n``, ``phi = exp(-Ts / Tc)``."""
    phi = jnp.exp(-Ts / g.correlation_time)
    return phi * bias + jnp.sqrt(1.0 - phi * phi) * g.bias_std * draw


def sensed_current(c: CurrentSensor, i, draw):
    """The current the STW loop sees: ``Q(i + noise)``."""
    if c.noisy:
        i = i + c.noise_std * draw
    return quantize(i, c.lsb) if c.quantized else i


# -- which parts a config has -------------------------------------------------------------


def any_axis(params, effect: str, flag: str = "on") -> bool:
    """Whether any driven axis has ``effect`` (``"friction"``, ``"gyro"``, ...) with
    ``flag`` set (static)."""
    return any(getattr(getattr(params.axis(n).hardware, effect), flag) for n in params.axes)


def noise_per_axis(params) -> int:
    """Standard-normal draws each rate sample needs per axis beyond the gyro's white noise:
    one for the Gauss-Markov bias, two per current period for the current sensor (0 when
    no axis has either)."""
    if not (any_axis(params, "gyro", "biased") or any_axis(params, "current_sensor", "noisy")):
        return 0
    return 1 + 2 * params.sim.n_current


def stator_acceleration(params, name, kin, exo):
    """Inertial angular acceleration, about the motor's axis, of the frame holding the
    stator: K's about y for pitch, the base's about z for yaw."""
    return kin.domega_k[1] if name == "pitch" else exo.base_acc[2]


# -- config -------------------------------------------------------------------------------


def read_friction(a, default_viscous):
    """``(viscous, Friction)`` of an axis reader ``a``: ``friction = B`` (the paper's
    viscous term alone) or a table ``[<axis>.friction]``."""
    value = a.raw("friction", None)
    if not isinstance(value, dict):
        viscous = a.number("friction", default_viscous, nonnegative=True)
        return viscous, off().friction
    f = a.sub("friction")
    viscous = f.number("viscous", default_viscous, nonnegative=True)
    coulomb = f.number("coulomb", 0.0, nonnegative=True)
    stiction = f.number("stiction", coulomb, nonnegative=True)
    if np.any(stiction < coulomb):
        raise f.error("stiction", f"a breakaway torque >= coulomb ({coulomb.tolist()} N m)",
                      stiction)  # fmt: skip
    ws = f.number("stribeck_velocity_deg_s", 1.0, positive=True) * DEG
    f.done()
    return viscous, Friction(coulomb, stiction, ws, on=True)


def read_resonance(a, body_inertia):
    """``[<axis>.resonance]``: ``rotor_inertia`` and either ``stiffness`` + ``damping`` or
    ``frequency_hz`` + ``damping_ratio`` (of the two-mass mode, with the body's inertia
    ``body_inertia`` at zero joint angles)."""
    if not a.has("resonance"):
        a.raw("resonance")
        return off().resonance
    r = a.sub("resonance")
    Jm = r.number("rotor_inertia", positive=True)
    by_k = r.has("stiffness") or r.has("damping")
    by_f = r.has("frequency_hz") or r.has("damping_ratio")
    if by_k == by_f:
        raise r.error(
            "stiffness" if by_k else "frequency_hz",
            "either stiffness and damping (N m/rad, N m s/rad) or frequency_hz and "
            "damping_ratio, not both and not neither",
        )
    Jr = Jm * body_inertia / (Jm + body_inertia)  # the mode's reduced inertia
    if by_k:
        k = r.number("stiffness", positive=True)
        c = r.number("damping", positive=True)
    else:
        w = 2.0 * np.pi * r.number("frequency_hz", positive=True)
        k = Jr * w * w
        c = 2.0 * r.number("damping_ratio", positive=True) * np.sqrt(k * Jr)
    r.done()
    return Resonance(Jm, k, c, on=True)


def read_gyro(a):
    """``[<axis>.gyro]``; a key left out leaves its part out (no filter, no bias, no
    quantization)."""
    if not a.has("gyro"):
        a.raw("gyro")
        return off().gyro
    g = a.sub("gyro")
    d = off().gyro
    filtered, biased, quantized = g.has("bandwidth_hz"), g.has("bias_instability_deg_h"), \
        g.has("lsb_deg_s")  # fmt: skip
    wn = 2 * np.pi * g.number("bandwidth_hz", 1.0, positive=True)
    zeta = g.number("damping", 0.7, positive=True)
    arw = g.number("arw_deg_sqrt_h", 0.0, nonnegative=True) * DEG / 60.0  # per sqrt(s)
    bi = g.number("bias_instability_deg_h", 0.0, nonnegative=True) * DEG / 3600.0
    tc = g.number("bias_correlation_s", 100.0, positive=True)
    scale = g.number("scale_factor_error", 0.0)
    if np.any(np.abs(scale) >= 1):
        raise g.error("scale_factor_error", "a fraction in (-1, 1) (1e-4 = 100 ppm)", scale)
    lsb = g.number("lsb_deg_s", 1.0, positive=True) * DEG
    g.done()
    bias_std = (FLICKER_FLOOR / GM_ALLAN_PEAK) * bi
    return Gyro(wn, zeta, arw, bias_std, tc, scale, lsb if quantized else d.lsb, on=True,
                filtered=filtered, biased=biased, quantized=quantized)  # fmt: skip


def read_current_sensor(a):
    """``[<axis>.current_sensor]``: ``noise_std`` and ``lsb`` in A."""
    if not a.has("current_sensor"):
        a.raw("current_sensor")
        return off().current_sensor
    c = a.sub("current_sensor")
    noisy, quantized = c.has("noise_std"), c.has("lsb")
    noise = c.number("noise_std", 0.0, nonnegative=True)
    lsb = c.number("lsb", 1.0, positive=True)
    c.done()
    return CurrentSensor(noise, lsb, on=noisy or quantized, noisy=noisy, quantized=quantized)


def read_axis(a, body_inertia, default_viscous):
    """``(viscous friction, Hardware)`` of an axis' config reader."""
    viscous, friction = read_friction(a, default_viscous)
    return viscous, Hardware(
        friction, read_resonance(a, body_inertia), read_gyro(a), read_current_sensor(a)
    )


def scenario_parameters(axis_table: dict, axis: str, default_viscous) -> list:
    """``(key, value, category)`` of an axis' friction and hardware-effect values in a
    scenario table, for `jaxlos sensitivity`: the scalar ``friction`` or every key of the
    friction table, and the keys given in the other effects' tables (a key left out would
    switch a part on when set, so only given ones are listed)."""
    friction = axis_table.get("friction", default_viscous)
    if not isinstance(friction, dict):
        return [(f"{axis}.friction", float(friction), "plant")]
    defaults = dict(viscous=default_viscous, coulomb=0.0, stribeck_velocity_deg_s=1.0)
    defaults["stiction"] = friction.get("coulomb", 0.0)
    out = [(f"{axis}.friction.{k}", float(friction.get(k, v)), "plant")
           for k, v in defaults.items()]  # fmt: skip
    for effect, category in (("resonance", "plant"), ("gyro", "noise"),
                             ("current_sensor", "noise")):  # fmt: skip
        for k, v in axis_table.get(effect, {}).items():
            out.append((f"{axis}.{effect}.{k}", float(v), category))
    return out


# -- a still gyro and its Allan deviation --------------------------------------------------


def still_gyro(g: Gyro, Ts, n: int, seed=0, gyro_std=0.0, dtype=None):
    """``n`` samples (period ``Ts``) of what the gyro ``g`` reports at rest: the loop's own
    output, bias and noise functions (`gyro_output`, `bias_next`, `gyro_white_std`)
    driven by a zero rate, without the gimbal around them. For the Allan deviation, whose
    long averaging times a gimbal simulation at the current-loop step cannot reach."""
    dtype = dtype or jnp.result_type(float)
    Ts = jnp.asarray(Ts, dtype)
    key = jax.random.key(seed)
    white_std = gyro_white_std(g, jnp.asarray(gyro_std, dtype), Ts)
    bias0 = g.bias_std * jax.random.normal(jax.random.fold_in(key, n), (), dtype)

    def sample(bias, i):
        draws = jax.random.normal(jax.random.fold_in(key, i), (2,), dtype)
        out = gyro_output(g, jnp.zeros((), dtype), bias, white_std * draws[0])
        return (bias_next(g, bias, Ts, draws[1]) if g.biased else bias), out

    return jax.lax.scan(sample, bias0, jnp.arange(n))[1]


def allan_deviation(rate, Ts, taus):
    """Overlapping Allan deviation of a rate series (numpy, float64) at averaging times
    ``taus`` (rounded to whole samples, at least one, at most a third of the series):
    ``sigma^2(tau) = <(theta_{k+2m} - 2 theta_{k+m} + theta_k)^2> / (2 tau^2)`` with
    ``theta`` the integrated angle (IEEE Std 952). Returns ``(taus used, sigma)``."""
    rate = np.asarray(rate, np.float64)
    theta = np.concatenate([[0.0], np.cumsum(rate) * Ts])
    ms = np.unique(np.clip(np.round(np.asarray(taus) / Ts).astype(int), 1, len(rate) // 3))
    sig = []
    for m in ms:
        d = theta[2 * m :] - 2.0 * theta[m:-m] + theta[: -2 * m]
        sig.append(np.sqrt(np.mean(d * d) / (2.0 * (m * Ts) ** 2)))
    return ms * Ts, np.asarray(sig)
