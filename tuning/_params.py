"""The tuned-gain vector: any subset of the rate-controller and STW current-loop gains
of one axis or of both, optimised as ``theta`` (log of the gain, or the gain itself with
``log = false``) and kept inside its bounds by optax's box projection."""

from dataclasses import dataclass, replace

import jax.numpy as jnp
import numpy as np


@dataclass(frozen=True, eq=False)
class TunedGains:
    """Maps ``theta`` (one entry per tuned gain) to and from gain values.

    ``axis`` is the job's ``tune.axis``: the axis of every gain whose key names none.
    ``mirror``: further axes that get the gains tuned on ``axis`` (same names, same
    values), as a stress scenario's ``gains_on`` asks; ``theta`` does not grow.

    Static under jit: equality and hash see only the structure (axes, names, groups, log
    flags), so jobs that differ in initial values or bounds share compiled kernels.
    """

    axis: str
    specs: tuple  # of tuning._job.GainSpec
    mirror: tuple = ()

    def _structure(self):
        return (self.axis, tuple((s.axis, s.group, s.name, s.log) for s in self.specs),
                self.mirror)  # fmt: skip

    def __eq__(self, other):
        return isinstance(other, TunedGains) and self._structure() == other._structure()

    def __hash__(self):
        return hash(self._structure())

    def axis_of(self, spec) -> str:
        return spec.axis or self.axis

    @property
    def axes(self) -> tuple:
        """Every axis whose gains ``apply`` sets (``axis`` first)."""
        return tuple(dict.fromkeys((self.axis, *map(self.axis_of, self.specs), *self.mirror)))

    def mirrored(self, axes) -> "TunedGains":
        """The same gains, also applied to ``axes`` not tuned here (from ``axis``)."""
        tuned = {self.axis_of(s) for s in self.specs}
        return replace(self, mirror=tuple(a for a in axes if a not in tuned))

    @property
    def names(self) -> tuple:
        return tuple(s.key for s in self.specs)

    @property
    def size(self) -> int:
        return len(self.specs)

    def to_theta(self, values) -> np.ndarray:
        v = np.asarray(values, dtype=float)
        return np.array([np.log(x) if s.log else x for s, x in zip(self.specs, v)])

    def from_theta(self, theta):
        """Gain values (same leading shape as ``theta``); works on numpy and traced arrays."""
        xp = jnp if not isinstance(theta, np.ndarray) else np
        cols = [xp.exp(theta[..., i]) if s.log else theta[..., i] for i, s in enumerate(self.specs)]
        return xp.stack(cols, axis=-1)

    def init_theta(self) -> np.ndarray:
        return self.to_theta([s.init for s in self.specs])

    def bounds(self) -> tuple:
        """``(lower, upper)`` in theta space."""
        return self.to_theta([s.lower for s in self.specs]), self.to_theta(
            [s.upper for s in self.specs]
        )

    def project(self, theta):
        """Nearest point of the box (optax.projections.projection_box); ``theta`` is one
        vector ``(d,)`` or a population ``(P, d)``."""
        import optax  # as in _train.make_optimizer

        lower, upper = self.bounds()
        theta = jnp.asarray(theta)
        lower, upper = (
            jnp.broadcast_to(jnp.asarray(b, theta.dtype), theta.shape) for b in (lower, upper)
        )
        return optax.projections.projection_box(theta, lower, upper)

    def apply(self, params, theta):
        """``params`` (one variant) with the tuned gains set from ``theta``."""
        values = self.from_theta(theta)
        dtype = jnp.result_type(params.sim.dt)
        for axis_name in self.axes:
            source = self.axis if axis_name in self.mirror else axis_name
            chosen = [(s, values[i].astype(dtype)) for i, s in enumerate(self.specs)
                      if self.axis_of(s) == source]  # fmt: skip
            axis = params.axis(axis_name)
            rate = {s.name: v for s, v in chosen if s.group == "gains"}
            current = {s.name: v for s, v in chosen if s.group == "current_gains"}
            axis = replace(
                axis,
                gains=replace(axis.gains, **rate),
                current_gains=replace(axis.current_gains, **current),
            )
            params = replace(params, **{axis_name: axis})
        return params

    def as_dict(self, values) -> dict:
        """``{"k1": ..., "current.k1": ..., "yaw.k1": ...}`` as Python floats."""
        return {n: float(v) for n, v in zip(self.names, np.asarray(values, dtype=float))}
