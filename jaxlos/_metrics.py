"""Per-axis performance metrics, accumulated inside the scan (no traces needed).

Everything is sampled at the rate-loop instants, on the *true* inertial rate (the gyro
noise is what the controller sees, not what the LOS does). Errors are ``w_ref - w``.
"""

from dataclasses import dataclass

import jax
import jax.numpy as jnp

from ._params import SITES

DEG = 180.0 / jnp.pi
URAD = 1e6

# name -> (unit, meaning); also the order of the metrics table.
METRICS = {
    "rms_error_deg_s": ("deg/s", "RMS rate error over the steady window"),
    "max_error_deg_s": ("deg/s", "max |rate error| over the steady window"),
    "iae_deg": ("deg", "integral of |error| over the horizon"),
    "itae_deg_s": ("deg s", "integral of t |error|"),
    "ise_deg2_s": ("deg^2/s", "integral of error^2"),
    "settling_time_s": ("s", "last time |error| left the settling band"),
    "overshoot_deg_s": ("deg/s", "largest excursion past the reference, in its direction"),
    "rms_current_a": ("A", "RMS q-axis current over the horizon"),
    "chattering": ("A/s", "total variation of the current command per second, steady window"),
    "rate_ripple_deg_s": ("deg/s", "RMS sample-to-sample change of the rate error, steady window"),
    "saturated_fraction": ("", "share of samples with the current command at its limit"),
    "dhat_rms_error": ("rad/s^2", "RMS of d_hat - d (smooth part), steady window; observers"),
    "observer_convergence_s": ("s", "last time |d_hat - d| left the observer band; observers"),
    "los_jitter_urad": ("urad", "RMS of the LOS pointing error less its fitted line, steady"),
    "los_peak_urad": ("urad", "half the peak-to-peak LOS pointing error over the steady window"),
    "diverged": ("", "1 if the run went non-finite or past the runaway rate"),
}
OBSERVER_METRICS = ("dhat_rms_error", "observer_convergence_s")
# Not in the metrics table: the steady RMS of each sign / signed-power site's argument
# (0 for a site the axis does not have), what the tuner sizes smoothing widths from.
SITE_METRICS = tuple(f"site_rms_{s}" for s in SITES)


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Accumulator:
    n: jax.Array
    iae: jax.Array
    itae: jax.Array
    ise: jax.Array
    steady_n: jax.Array
    steady_e2: jax.Array
    steady_max: jax.Array
    last_out: jax.Array
    overshoot: jax.Array
    iq2: jax.Array
    tv_cmd: jax.Array
    prev_cmd: jax.Array
    ripple2: jax.Array
    prev_error: jax.Array
    n_sat: jax.Array
    obs_e2: jax.Array
    obs_last_out: jax.Array
    bad: jax.Array
    site_e2: dict  # site -> sum of its argument squared over the steady window ({}: none asked)
    los: "LOSAccumulator"


def init(dtype, sites: bool = False) -> Accumulator:
    """The accumulators before the first sample; ``sites``: the sign sites' RMS too (the
    ``site_rms_*`` metrics; carried only when asked, as they slow the loop)."""
    z = jnp.zeros((), dtype)
    one = jnp.ones((), dtype)
    never = -one  # "last time out of band": none yet
    return Accumulator(
        n=z, iae=z, itae=z, ise=z, steady_n=z, steady_e2=z, steady_max=z, last_out=never,
        overshoot=jnp.asarray(-jnp.inf, dtype), iq2=z, tv_cmd=z, prev_cmd=z, ripple2=z,
        prev_error=z, n_sat=z,
        obs_e2=z, obs_last_out=never, bad=jnp.zeros((), bool),
        site_e2={s: z for s in SITES} if sites else {},
        los=LOSAccumulator(*(z for _ in range(7)), hi=-jnp.inf * one, lo=jnp.inf * one),
    )  # fmt: skip


def update(acc: Accumulator, sim, out, k: int) -> Accumulator:
    """Fold the step outputs of one axis (index ``k`` into the output arrays) into ``acc``."""
    Ts = sim.rate_period
    t = out.time
    e = out.rate_ref[k] - out.rate[k]
    ae = jnp.abs(e)
    steady = t >= sim.steady_start
    cmd = out.iq_cmd[k]
    obs_err = out.d_hat[k] - out.d_true[k]
    direction = jnp.sign(out.rate_ref[k])
    return Accumulator(
        n=acc.n + 1,
        iae=acc.iae + Ts * ae,
        itae=acc.itae + Ts * t * ae,
        ise=acc.ise + Ts * e * e,
        steady_n=acc.steady_n + steady,
        steady_e2=acc.steady_e2 + jnp.where(steady, e * e, 0.0),
        steady_max=jnp.where(steady, jnp.maximum(acc.steady_max, ae), acc.steady_max),
        last_out=jnp.where(ae > sim.settle_band, t, acc.last_out),
        overshoot=jnp.maximum(acc.overshoot, -direction * e),
        iq2=acc.iq2 + out.i_q[k] ** 2,
        tv_cmd=acc.tv_cmd + jnp.where(steady & (acc.n > 0), jnp.abs(cmd - acc.prev_cmd), 0.0),
        prev_cmd=cmd,
        ripple2=acc.ripple2 + jnp.where(steady & (acc.n > 0), (e - acc.prev_error) ** 2, 0.0),
        prev_error=e,
        n_sat=acc.n_sat + out.saturated[k],
        obs_e2=acc.obs_e2 + jnp.where(steady, obs_err**2, 0.0),
        obs_last_out=jnp.where(jnp.abs(obs_err) > sim.observer_band, t, acc.obs_last_out),
        bad=acc.bad
        | ~jnp.isfinite(out.rate[k])
        | (jnp.abs(out.rate[k]) > sim.diverge_rate)
        | ~jnp.isfinite(cmd),
        site_e2={
            s: e2 + jnp.where(steady, out.sites[s][k] ** 2, 0.0) for s, e2 in acc.site_e2.items()
        },
        los=_update_los(acc.los, steady, t - sim.steady_start, Ts * e),
    )


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class LOSAccumulator:
    """The LOS pointing error ``theta`` (the integral of the rate error from the start of
    the steady window) and what its detrended RMS and its extremes need, in one pass.

    The line through ``theta(tau)`` (``tau`` the time since the window's start) is the
    running least-squares fit: Welford's running means and co-moments of ``tau`` and
    ``theta``, and the residual sum of squares grown by each sample's recursive residual
    (its error against the fit of the samples before it, scaled by its leverage). Every
    increment of that sum is a square, so it stays exact where the drift is millions of
    times the jitter, which the textbook ``S_yy - S_xy^2 / S_xx`` would cancel away."""

    theta: jax.Array  # rad, the LOS error at the last steady sample
    n: jax.Array  # steady samples so far
    mean_tau: jax.Array
    mean_theta: jax.Array
    c_tau: jax.Array  # sum of (tau - mean)^2
    c_tau_theta: jax.Array  # sum of (tau - mean)(theta - mean)
    sse: jax.Array  # residual sum of squares about the fitted line
    hi: jax.Array  # largest theta at a steady sample
    lo: jax.Array  # smallest theta


def _safe_div(num, den):
    """``num / den`` where ``den > 0``, else 0, with finite derivatives either way."""
    ok = den > 0
    return jnp.where(ok, num / jnp.where(ok, den, 1.0), 0.0)


def _update_los(los: LOSAccumulator, steady, tau, increment) -> LOSAccumulator:
    theta = los.theta + increment
    n = los.n + 1
    d_tau, d_theta = tau - los.mean_tau, theta - los.mean_theta
    # The fit of the samples so far predicts this one; its residual over sqrt(1 + leverage)
    # adds in quadrature (Brown, Durbin and Evans' recursive residuals). A line fits two
    # samples exactly: the sum starts growing at the third.
    residual = d_theta - _safe_div(los.c_tau_theta, los.c_tau) * d_tau
    leverage = _safe_div(1.0, los.n) + _safe_div(d_tau * d_tau, los.c_tau)
    grown = jnp.where(los.n >= 2, residual * residual / (1.0 + leverage), 0.0)
    mean_tau = los.mean_tau + d_tau / n
    mean_theta = los.mean_theta + d_theta / n
    new = LOSAccumulator(
        theta=theta,
        n=n,
        mean_tau=mean_tau,
        mean_theta=mean_theta,
        c_tau=los.c_tau + d_tau * (tau - mean_tau),
        c_tau_theta=los.c_tau_theta + d_tau * (theta - mean_theta),
        sse=los.sse + grown,
        hi=jnp.maximum(los.hi, theta),
        lo=jnp.minimum(los.lo, theta),
    )
    return jax.tree_util.tree_map(lambda a, b: jnp.where(steady, a, b), new, los)


def _rms(mean_square):
    """``sqrt`` with a zero derivative at 0 (the double-``where`` way): a plain sqrt's
    derivative there is inf, times a zero tangent NaN (a loop that never moves). NaN
    stays NaN (a diverged run)."""
    positive = mean_square > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, mean_square, 1.0)), 0.0 * mean_square)


def finalize(acc: Accumulator, sim, has_observer: bool) -> dict:
    """Metric name -> value (see `METRICS` for units)."""
    steady_n = jnp.maximum(acc.steady_n, 1)
    steady_time = steady_n * sim.rate_period
    m = {
        "rms_error_deg_s": DEG * _rms(acc.steady_e2 / steady_n),
        "max_error_deg_s": DEG * acc.steady_max,
        "iae_deg": DEG * acc.iae,
        "itae_deg_s": DEG * acc.itae,
        "ise_deg2_s": DEG**2 * acc.ise,
        "settling_time_s": _settled_at(acc.last_out, sim.rate_period),
        "overshoot_deg_s": DEG * jnp.maximum(acc.overshoot, 0.0),
        "rms_current_a": _rms(acc.iq2 / acc.n),
        "chattering": acc.tv_cmd / steady_time,
        "rate_ripple_deg_s": DEG * _rms(acc.ripple2 / steady_n),
        "saturated_fraction": acc.n_sat / acc.n,
        "los_jitter_urad": URAD * _rms(_safe_div(acc.los.sse, acc.los.n)),
        "los_peak_urad": URAD * 0.5 * jnp.where(acc.los.n > 0, acc.los.hi - acc.los.lo, 0.0),
    }
    if has_observer:
        m["dhat_rms_error"] = _rms(acc.obs_e2 / steady_n)
        m["observer_convergence_s"] = _settled_at(acc.obs_last_out, sim.rate_period)
    for s, e2 in acc.site_e2.items():
        m[f"site_rms_{s}"] = _rms(e2 / steady_n)
    diverged = acc.bad | ~jnp.isfinite(m["rms_error_deg_s"])
    m["diverged"] = diverged
    # A diverged run never settles, and its share of saturated samples means nothing:
    # NaN, not a number that reads as a result.
    for k in ("settling_time_s", "saturated_fraction", "observer_convergence_s"):
        if k in m:
            m[k] = jnp.where(diverged, jnp.nan, m[k])
    return m


def _settled_at(last_out, period):
    """First sample back inside the band for good (0 if never outside it)."""
    return jnp.where(last_out < 0, 0.0, last_out + period)
