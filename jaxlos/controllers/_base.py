"""What every rate-loop controller sees, and the shape they all share.

A controller is a module-level pure function
``step(gains, state, meas) -> (iq_cmd, state)`` plus ``init(gains, dtype) -> state``;
``iq_cmd`` is already saturated to ``meas.iq_max`` (the shared command limit).
"""

from dataclasses import dataclass, field, fields, is_dataclass
from typing import Any, Callable

import jax
import jax.numpy as jnp

from .._numerics import saturate


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class RateMeasurement:
    """One rate-loop sample as the controller sees it (all SI units).

    ``b`` and ``a`` are the controller's *nominal* model of the axis,
    ``dw/dt = -a w + b iq + d`` (paper eq. 8a: ``g(w) = -a w``, ``b = 1.5 n_p phi / J``).
    ``applied_cmd`` is the command that will act over the coming period when the loop has
    a computation delay (the observer must use what is actually applied), else ``None``.
    """

    rate: jax.Array  # measured inertial rate (gyro), rad/s
    rate_ref: jax.Array
    rate_ref_dot: jax.Array
    b: jax.Array
    a: jax.Array
    period: jax.Array  # rate-loop sample period, s
    iq_max: jax.Array
    smoothing: Any  # `Smoothing`: per-site widths of sign / signed powers (0 = exact)
    applied_cmd: Any = None
    anti_windup: bool = field(default=False, metadata=dict(static=True))

    @property
    def error(self):
        """Sliding variable / rate error ``s = w_ref - w``."""
        return self.rate_ref - self.rate


@dataclass(frozen=True)
class Controller:
    """Registry entry: everything the loop, the config reader, the sweeps and the figures
    know about a rate controller, so that adding one touches no other module.

    ``gains`` is a pytree dataclass with one field per gain and ``defaults`` the value of
    each (Table I for the paper's four). ``init(gains, dtype) -> state`` and
    ``step(gains, state, meas) -> (iq_cmd, state)``. With ``has_observer`` the state has a
    ``d_hat`` property (the disturbance estimate), which the metrics and figures report.
    ``label`` names it in figures and tables (default: its registry name); ``color`` is a
    matplotlib colour (default: one from `FALLBACK_COLORS`). Gains in ``may_be_zero`` may
    be 0 in a config; the others must be positive. ``sites(gains, state, meas)``, if
    given, returns the argument of each of its sign / signed-power sites by site name
    (``"sliding"``, ``"ftdo_0"``, ...; see `jaxlos.SITES`) at this sample, before the
    step: the metrics report each one's steady RMS (``site_rms_<site>``), from which the
    tuner sizes the smoothing widths.
    """

    gains: type
    defaults: dict
    init: Callable
    step: Callable
    has_observer: bool = False
    label: str | None = None
    color: str | None = None
    may_be_zero: tuple[str, ...] = ()
    sites: Callable | None = None

    def __post_init__(self):
        names = [f.name for f in fields(self.gains)] if is_dataclass(self.gains) else None
        if names is not None and sorted(names) != sorted(self.defaults):
            raise ValueError(
                f"Controller: defaults {sorted(self.defaults)} must name exactly the fields "
                f"of {self.gains.__name__} {sorted(names)}"
            )
        unknown = set(self.may_be_zero) - set(self.defaults)
        if unknown:
            raise ValueError(f"Controller: may_be_zero names no gain: {sorted(unknown)}")


def integrate_conditionally(meas: RateMeasurement, integral, increment, raw_cmd):
    """Advance an integral term; with anti-windup, freeze it while the command is
    saturated and the increment pushes further into saturation (conditional integration).
    The paper's default (``anti_windup = False``) always integrates."""
    new = integral + meas.period * increment
    if not meas.anti_windup:
        return new
    pushing = (jnp.abs(raw_cmd) > meas.iq_max) & (increment * raw_cmd > 0)
    return jnp.where(pushing, integral, new)


__all__ = ["RateMeasurement", "Controller", "integrate_conditionally", "saturate"]
