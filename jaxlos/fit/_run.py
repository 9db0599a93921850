"""`fit`: a log and a scenario config -> fitted values, standard errors, identifiability.

Everything the user gave is checked (log, config, keys, bounds) before anything
compiles; then every start runs in one vmapped Levenberg-Marquardt call (`_problem`).
"""

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import _config
from . import _log, _params, _problem

# Columns normalized, an eigenvalue of J^T J below this times the largest is a direction
# the log does not determine (float64 Jacobians of a well-posed fit reach 1e-8 at worst).
SINGULAR = 1e-10


@dataclass(frozen=True)
class Setup:
    """A checked fit, before anything compiles."""

    log: _log.Log
    config: Path
    table: dict  # the config table, overrides applied
    problem: _problem.Problem
    starts: np.ndarray  # (n_starts, n_coords)
    max_steps: int


@dataclass
class FitResult:
    setup: Setup
    values: np.ndarray  # fitted config values
    se: np.ndarray  # standard errors (NaN where the log does not determine the value)
    corr: np.ndarray
    undetermined: list  # [[keys...], ...]: directions of near-singular J^T J
    sigma: float  # residual standard deviation, deg/s
    rms_start: float
    rms_fit: float
    starts: list  # per start: cost, steps, ok, inside bounds
    best: int
    y: np.ndarray  # all coordinates of the best start (windows' rates too)
    simulated: np.ndarray  # deg/s at the fit
    simulated_start: np.ndarray  # deg/s at the config's values
    timing: dict = field(default_factory=dict)


def prepare(log_path, config_path, specs, axis=None, window_s=0.5, n_starts=1,
            overrides=None, seed=0, max_steps=100, current="iq_a",
            kalman=True) -> Setup:  # fmt: skip
    """Read and check everything (`ConfigError` naming the file and the key or column).
    ``current``: the replayed current column; ``kalman``: the rate corrected by the
    current sensor's Kalman gain (`_problem.rate_gain`)."""
    config_path = Path(config_path)
    table = _config.read_toml(config_path)
    if overrides:
        table = _config.merge(table, overrides, source=config_path)
    if not specs:
        raise _config.ConfigError("--param", "<none>", "at least one fitted key (--param "
                                  "KEY=LO:HI[:log|:lin])")  # fmt: skip
    if n_starts < 1:
        raise _config.ConfigError("--starts", str(n_starts), "a whole number >= 1")
    if not window_s >= 0:
        raise _config.ConfigError("--window-s", str(window_s), "a duration >= 0 (0: one window)")
    params, fitted, maps = _params.resolve(table, config_path, specs)
    log = _log.read_log(log_path, axis)
    ref = _reference(params, log)
    references = {"rate_ref_deg_s": ref, "gyro_deg_s": "rate_ref_deg_s"}
    if ref is not None:
        references["gyro_deg_s"] = ref
    decimation = _log.check_against(
        log, float(params.sim.rate_period), _problem.REQUIRED, references
    )
    if float(log.t[0]) < -1e-12:
        raise _config.ConfigError(log.source, "t", "times from 0 s (the config's signals "
                                  "start there)", float(log.t[0]))  # fmt: skip
    data = _problem.data_from_log(log, params, decimation, window_s, current, kalman)
    problem = _problem.Problem(params, tuple(fitted), tuple(maps), data)
    y0 = problem.start([p.init for p in fitted])
    rng = np.random.default_rng(seed)
    rows = [y0]
    for _ in range(n_starts - 1):
        vals = [
            float(np.exp(rng.uniform(np.log(p.lower), np.log(p.upper)))) if p.log
            else float(rng.uniform(p.lower, p.upper))
            for p in fitted
        ]  # fmt: skip
        rows.append(problem.start(vals))
    return Setup(log, config_path, table, problem, np.stack(rows), max_steps)


def _reference(params, log):
    """The config's rate reference at the log's samples (deg/s), for the unit check;
    numpy, so that nothing compiles before the log is accepted. None with chirps."""
    sig = params.axis(log.axis).reference
    if np.size(sig.chirp_amp):
        return None
    t = log.t[:, None]
    s = np.clip((t - sig.step_t0) / sig.step_rise, 0.0, 1.0)
    value = (sig.const + np.sum(sig.step_amp * s * s * (3 - 2 * s), axis=1)
             + np.sum(sig.sine_amp * np.sin(2 * np.pi * sig.sine_freq * t + sig.sine_phase), 1))
    return value * _log.DEG


def run(setup: Setup) -> FitResult:
    import jax
    import jax.numpy as jnp

    prob = setup.problem
    t0 = time.perf_counter()
    y, r, steps, ok, jac = jax.block_until_ready(
        _problem.solve(prob, setup.starts, setup.max_steps)
    )
    wall = time.perf_counter() - t0
    y, r, jac = (np.asarray(a, dtype=np.float64) for a in (y, r, jac))
    cost = 0.5 * np.sum(r * r, axis=1)
    values_all = np.stack([np.asarray(prob.split(jnp.asarray(row))[0]) for row in y])
    inside = np.all(
        [(values_all[:, k] >= q.lower) & (values_all[:, k] <= q.upper)
         for k, q in enumerate(prob.fitted)], axis=0,
    )  # fmt: skip
    finite = np.isfinite(cost)
    rank = np.where(finite & inside, cost, np.where(finite, cost + 1e300, np.inf))
    best = int(np.argmin(rank))
    J, res, values = jac[best], r[best], values_all[best]
    se, corr_z, undetermined, sigma2 = errors(prob, J, res, values)
    xs = jax.tree_util.tree_map(jnp.asarray, prob.arrays())
    start_sim = np.asarray(jax.jit(prob.simulate)(jnp.asarray(setup.starts[0]), xs))
    gyro = prob.data.gyro
    gyro_res = prob.gyro_residual(res)
    starts = [
        dict(cost=float(cost[i]), steps=int(steps[i]), converged=bool(ok[i]),
             inside_bounds=bool(inside[i]),
             values={q.key: float(values_all[i, k]) for k, q in enumerate(prob.fitted)})
        for i in range(len(cost))
    ]  # fmt: skip
    return FitResult(
        setup=setup, values=values, se=se, corr=corr_z, undetermined=undetermined,
        sigma=float(np.sqrt(sigma2)), rms_start=float(np.sqrt(np.mean((start_sim - gyro) ** 2))),
        rms_fit=float(np.sqrt(np.mean(gyro_res**2))), starts=starts, best=best, y=y[best],
        simulated=gyro_res + gyro, simulated_start=start_sim, timing=dict(solve_s=wall),
    )  # fmt: skip


def run_logs(setups) -> list:
    """Fits of several logs of the same shape (times, windows) to one problem, each from
    its first start, in one vmapped call: per log ``(values, se, undetermined, ok)``.
    For checks over noise seeds."""
    import jax.numpy as jnp

    prob = setups[0].problem
    arrays = [s.problem.arrays() for s in setups]
    batch = {k: np.stack([a[k] for a in arrays]) for k in arrays[0]}
    starts = np.stack([s.starts[0] for s in setups])
    y, r, _, ok, jac = (np.asarray(a) for a in _problem.solve(prob, starts, logs=batch))
    out = []
    for i in range(len(setups)):
        values = np.asarray(prob.split(jnp.asarray(y[i]))[0])
        se, _, undetermined, _ = errors(prob, jac[i], r[i], values)
        out.append((values, se, undetermined, bool(ok[i])))
    return out


def errors(problem, J, res, values):
    """``(se, corr, undetermined, s^2)`` of the fitted config values at a solution: its
    Jacobian ``J`` (coordinates), residuals ``res`` and values."""
    n, m = J.shape
    keys = [q.key for q in problem.fitted]
    if not (np.all(np.isfinite(J)) and np.all(np.isfinite(res))):  # a start that diverged
        nan = np.full(len(keys), np.nan)
        return nan, np.full((len(keys), len(keys)), np.nan), [], float("nan")
    sigma2 = float(res @ res) / max(n - m, 1)
    se_z, corr, undetermined = statistics(J, sigma2, len(keys), keys)
    return se_z * _params.value_slopes(problem.fitted, values), corr, undetermined, sigma2


def statistics(J, sigma2, p, keys):
    """Standard errors and correlations of the first ``p`` coordinates from ``cov = s^2
    (J^T J)^-1``, and the groups of keys along near-singular directions of J^T J (the
    windows' rates are part of J: the fitted keys' errors include their uncertainty)."""
    norms = np.linalg.norm(J, axis=0)
    scale = np.where(norms > 0, norms, 1.0)
    A = (J / scale).T @ (J / scale)
    lam, vec = np.linalg.eigh(A)
    small = lam < SINGULAR * lam[-1]
    undetermined = []
    for k in range(p):
        if norms[k] == 0:
            undetermined.append([keys[k]])  # no effect on the logged signal at all
    for j in np.flatnonzero(small):
        v = vec[:, j]
        group = [keys[k] for k in range(p) if abs(v[k]) > 0.1 * np.max(np.abs(v)) and norms[k]]
        if group and group not in undetermined:
            undetermined.append(group)
    inv = (vec[:, ~small] / lam[~small]) @ vec[:, ~small].T  # pseudo-inverse off the null space
    cov = sigma2 * inv / np.outer(scale, scale)
    se = np.sqrt(np.maximum(np.diag(cov)[:p], 0.0))
    bad = {k for g in undetermined for k in g}
    se = np.array([np.nan if keys[k] in bad else se[k] for k in range(p)])
    d = np.sqrt(np.maximum(np.diag(cov)[:p], 1e-300))
    corr = cov[:p, :p] / np.outer(d, d)
    return se, corr, undetermined
