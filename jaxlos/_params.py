"""Parameter pytrees of a simulation.

Everything numeric (gains, plant constants, disturbance amplitudes, sample period, noise
level, seed) is a leaf, so any of it can be vmapped over or differentiated. Only
structure is static metadata: the mode, which controller runs each axis, step counts,
the computation delay and option switches. Changing a leaf never recompiles.
"""

from dataclasses import dataclass, field, replace
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ._hardware import Hardware
from ._motor import Motor
from ._signals import Signal
from .controllers import STWGains

MODES = ("pitch", "two_axis")


def static(**kwargs):
    return field(metadata=dict(static=True), **kwargs)


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Plant:
    """Gimbal inertias. The true inertia is ``inertia_scale * (nominal + delta)``; the
    controllers know only the nominal one (docs/model.md, section 5)."""

    J_A_nominal: jax.Array  # inner (pitch) gimbal, kg m^2, 3x3
    dJ_A: jax.Array
    J_K_nominal: jax.Array  # outer (yaw) gimbal
    dJ_K: jax.Array
    inertia_scale: jax.Array

    @property
    def J_A(self):
        return self.inertia_scale * (self.J_A_nominal + self.dJ_A)

    @property
    def J_K(self):
        return self.inertia_scale * (self.J_K_nominal + self.dJ_K)


class Entries(tuple):
    """A 3x3 matrix as rows of separate entries, indexed ``m[i, j]`` like the array: under
    vmap each entry is then one contiguous array over the variants."""

    def __getitem__(self, ij):
        i, j = ij
        return tuple.__getitem__(self, i)[j]

    @classmethod
    def of(cls, m):
        return cls(tuple(m[..., i, j] for j in range(3)) for i in range(3))


jax.tree_util.register_pytree_node(
    Entries, lambda m: (tuple(tuple.__iter__(m)), None), lambda _, rows: Entries(rows)
)


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class LoopPlant:
    """`Plant` as the simulation loop reads it (`unpacked`): the true and nominal
    inertias as `Entries`, computed once before the loop."""

    J_A: Entries
    J_K: Entries
    J_A_nominal: Entries
    J_K_nominal: Entries


def unpacked(plant: Plant) -> LoopPlant:
    mats = (plant.J_A, plant.J_K, plant.J_A_nominal, plant.J_K_nominal)
    return LoopPlant(*(Entries.of(m) for m in mats))


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Axis:
    """One controlled axis: its motor, friction, loads, reference and controller gains,
    and the hardware effects beyond the paper (`_hardware`, each off by default)."""

    gains: Any  # the controller's gain dataclass
    current_gains: STWGains
    motor: Motor
    friction: jax.Array  # viscous, N m s / rad, on the relative rate
    reference: Signal  # inertial rate reference, rad/s
    load: Signal  # load torque opposing positive rotation, N m
    prescribed_rate: Signal  # yaw joint rate when the yaw motion is prescribed, rad/s
    hardware: Hardware  # friction with stiction, resonance, gyro, current sensor
    controller: str = static()


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Base:
    """Base (vehicle) inertial rate components in frame B, rad/s."""

    p: Signal
    q: Signal
    r: Signal


SITES = ("sliding", "ftdo_0", "ftdo_1", "ftdo_2", "stw_d", "stw_q", "friction")


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Smoothing:
    """Smoothing width of each sign / signed-power site of the loop (0 = exact there;
    docs/model.md, section 9). Each is a leaf: vmapped over or changed, nothing
    recompiles. Units are those of the site's argument."""

    sliding: jax.Array  # rate sliding variable s = w_ref - w (SOSMC, FTC), rad/s
    ftdo_0: jax.Array  # FTDO level 0, z0 - w, rad/s
    ftdo_1: jax.Array  # FTDO level 1, z1 - v0, rad/s^2
    ftdo_2: jax.Array  # FTDO level 2, z2 - v1, rad/s^3
    stw_d: jax.Array  # STW d-axis current error, A
    stw_q: jax.Array  # STW q-axis current error, A
    friction: jax.Array  # the friction's rate (joint, or rotor with a resonance), rad/s

    @classmethod
    def exact(cls, dtype=float):
        return cls(*(np.zeros((), dtype) for _ in SITES))


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Sim:
    """Sampling, noise, smoothing and metric settings."""

    dt: jax.Array  # current-loop period, s
    gyro_std: jax.Array  # gyro noise std per rate sample, rad/s
    seed: jax.Array  # int
    steady_start: jax.Array  # s, start of the steady window of the metrics
    settle_band: jax.Array  # rad/s, settling band of the rate error
    observer_band: jax.Array  # rad/s^2, convergence band of the disturbance estimate
    diverge_rate: jax.Array  # rad/s, a rate beyond this flags the run as diverged
    mode: str = static()
    n_rate: int = static()  # rate-loop samples in the horizon
    n_current: int = static()  # current-loop periods per rate-loop period
    substeps: int = static()  # RK4 steps per current-loop period
    delay: int = static()  # rate-loop computation delay, samples
    gyro_noise: bool = static()
    anti_windup: bool = static()
    circular_voltage_limit: bool = static()

    @property
    def rate_period(self):
        return self.dt * self.n_current

    @property
    def horizon(self):
        return self.rate_period * self.n_rate


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Params:
    """Everything a simulation needs. Build it with `jaxlos.load_config`."""

    sim: Sim
    plant: Plant
    base: Base
    pitch: Axis
    yaw: Axis
    smoothing: Smoothing  # per-site smoothing widths (all 0: the exact model)

    @property
    def axes(self) -> tuple[str, ...]:
        """Names of the simulated (motor-driven) axes, in state order."""
        return ("pitch",) if self.sim.mode == "pitch" else ("yaw", "pitch")

    def axis(self, name: str) -> Axis:
        return getattr(self, name)


def nominal_inertia(params: Params, name: str):
    """The axis inertia the controller assumes (gimbal at v2 = 0, nominal matrices)."""
    p = params.plant
    if name == "pitch":
        return p.J_A_nominal[1, 1]
    return p.J_K_nominal[2, 2] + p.J_A_nominal[2, 2]


def nominal_model(params: Params, name: str):
    """``(a, b)`` of the nominal rate dynamics ``dw/dt = -a w + b iq + d`` (eq. 8a)."""
    axis = params.axis(name)
    J = nominal_inertia(params, name)
    return axis.friction / J, 1.5 * axis.motor.n_p * axis.motor.phi / J


def with_values(tree, values: dict):
    """Copy of a params pytree with leaves replaced by dotted field path, e.g.
    ``with_values(params, {"pitch.gains.k1": k1, "smoothing.stw_q": 0.5})``. Values are SI (the
    fields of `Params`, not config keys); differentiable and jit-friendly.

    A concrete value is checked as the config loader checks its key (ValueError): finite,
    and > 0 or >= 0 where the loader says so; a rate controller's gain must be >= 0 (a
    zero switches its term off). Traced values are not checked."""
    for path, value in values.items():
        if not isinstance(path, str):
            raise TypeError(f"with_values: expected dotted field paths, got {path!r}")
        _check_value(tree, path, value)
        tree = _replace_path(tree, path.split("."), value, path)
    return tree


# Fields the config loader requires > 0 or >= 0, by their last names: with_values
# refuses the values the loader would (the motor's and current loop's fields > 0 too).
_POSITIVE = {"inertia_scale", "dt", "settle_band", "observer_band", "diverge_rate"}
_NONNEGATIVE = {"friction", "gyro_std", "steady_start"}


def _check_value(tree, path, value):
    """A concrete number where the config loader checks its key: finite, and positive or
    non-negative as the loader wants it (a traced value is the caller's to check)."""
    if isinstance(value, jax.core.Tracer) or not isinstance(tree, Params):
        return
    try:
        arr = np.asarray(value)
    except (TypeError, ValueError):
        return
    if arr.dtype.kind not in "iuf":
        return
    parts = path.split(".")
    last = parts[-1]
    positive, nonneg = last in _POSITIVE, last in _NONNEGATIVE
    axis = getattr(tree, parts[0], None) if parts[0] in ("pitch", "yaw") else None
    if isinstance(axis, Axis) and len(parts) == 3 and parts[1] == "gains":
        # >= 0: in code a zero switches a term off on purpose (a config asks > 0 of the
        # gains outside the controller's may_be_zero, where a 0 is more likely a slip)
        positive, nonneg = False, True
    elif isinstance(axis, Axis) and parts[1:2] in (["current_gains"], ["motor"]):
        positive = True
    elif parts[0] == "smoothing":
        nonneg = True
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"with_values: expected a finite value at {path!r}, got {value!r}")
    if positive and not np.all(arr > 0):
        raise ValueError(f"with_values: expected {path!r} > 0 (the config loader's rule), "
                         f"got {value!r}")  # fmt: skip
    if nonneg and not np.all(arr >= 0):
        raise ValueError(f"with_values: expected {path!r} >= 0 (the config loader's rule), "
                         f"got {value!r}")  # fmt: skip


def _replace_path(node, parts, value, path):
    head = parts[0]
    if not hasattr(node, "__dataclass_fields__") or head not in node.__dataclass_fields__:
        fields = ", ".join(getattr(node, "__dataclass_fields__", {})) or "none (a leaf)"
        raise KeyError(f"{path!r}: no field {head!r} here (fields: {fields})")
    old = getattr(node, head)
    if len(parts) > 1:
        value = _replace_path(old, parts[1:], value, path)
    elif isinstance(value, (int, float)) and hasattr(old, "dtype"):
        # A Python number is weakly typed under jit: keep the leaf's dtype, or every new
        # pattern of replaced leaves would compile the simulation again.
        value = np.asarray(value, dtype=old.dtype)
    return replace(node, **{head: value})


def cast(params: Params, dtype) -> Params:
    """Cast every floating leaf to ``dtype`` (``jnp.float32`` or ``jnp.float64``)."""

    def f(x):
        x = jnp.asarray(x)
        return x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x

    return jax.tree_util.tree_map(f, params)


def _leaf_name(path) -> str:
    """A leaf's dotted name in a params pytree (``pitch.gains.k1``), for messages."""
    return jax.tree_util.keystr(path, simple=True, separator=".")


__all__ = [
    "Params", "Sim", "Smoothing", "SITES", "Plant", "Axis", "Base", "cast", "with_values",
    "MODES",
]  # fmt: skip
