"""Frequency responses of the sampled-data loop: a sine probe added to a config's signals,
its first harmonic measured inside the scan, one vmapped batch over frequency x amplitude.

A probe is one sine term appended to a signal of the config: the base rate on one base
axis (``base``: the isolation ratio ``w / base rate`` at the LOS), the load torque of the
measured axis (``load``: rate error per N m) or its rate reference (``reference``:
tracking ``T = w / w_ref`` and sensitivity ``S = e / w_ref = 1 - T``). Each variant (one
frequency, one amplitude, one controller) keeps, over its own window of whole probe
cycles after a settling time chosen for its frequency, the sums a least-squares fit of
the rate error ``e = w_ref - w`` on ``[1, tau, cos, sin]`` needs (``tau`` the time across
the window, so a slow transient left in the window is not read as response), plus the
sum of ``e^2``; no traces. The fit's sine and cosine give gain and phase; what the fit
leaves is the harmonic distortion (with noise and the config's own disturbances).
"""

import functools
import math
import time
from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from .. import _io, _sizes
from .._config import ConfigError, merge, params_from_dict, read_toml
from .._devices import map_variants
from .._fast import sin_cos
from .._loop import (
    finalize_metrics,
    init_metrics,
    init_state,
    loop_params,
    step,
    step_inputs,
    update_metrics,
)
from .._variants import group_by_structure, load_batch
from ..controllers import CONTROLLERS

INPUTS = ("base", "load", "reference")
# Highest probe frequency, as a fraction of the rate loop's Nyquist frequency: at 0.2 a
# probe period holds 10 rate samples or more, so the held (ZOH) probe response and its
# sampled first harmonic are those of a smooth sine, and aliases of the harmonics the
# fit leaves stay far from the fundamental.
NYQUIST_FRACTION = 0.2
F_MIN = 1e-3  # Hz; the range's floor is 0.1 Hz by default, a longer horizon allows lower
DEFAULT_FREQS = "0.1:1000:40"
DEFAULT_AMPS = {"base": (0.5, 2.0, 8.0), "load": (0.02, 0.1, 0.5), "reference": (0.5, 2.0, 8.0)}
AMP_UNIT = {"base": "deg/s", "load": "N m", "reference": "deg/s"}
BLOCK = 32  # rate samples per block; the horizon is rounded up to whole blocks
# What each input family reports, from the fitted rate error E (phasor against the probe's
# sine): name, unit of the gain.
QUANTITY = {
    "base": ("isolation |w / base rate| at the LOS", ""),
    "load": ("rate error per load torque |e / T_load|", "(rad/s)/(N m)"),
    "reference": ("tracking |w / w_ref|", ""),
}
N_SUMS = 15  # the fit's sums, see `_sums`


@dataclass(frozen=True)
class Plan:
    """What a frequency response will run, checked before anything compiles."""

    source: str
    input: str
    axis: str
    base_axis: str | None
    signal_key: str  # the config key the probe's sine goes into
    controllers: tuple
    freqs: np.ndarray  # Hz
    amps: np.ndarray  # in AMP_UNIT[input]
    settle_s: np.ndarray  # per frequency: the window's start
    window_s: np.ndarray  # per frequency: whole cycles
    cycles: np.ndarray
    horizon: float
    rate_hz: float
    f_max: float
    table: dict  # the config with the probe term appended (amplitude 0)
    sine_index: int
    overrides: dict


def parse_freqs(text, source="--freqs") -> np.ndarray:
    """``LO:HI:N`` (N log-spaced frequencies) or ``F1,F2,...`` (Hz; or a sequence of
    numbers), else a ConfigError."""
    if not isinstance(text, str):
        text = ",".join(str(float(f)) for f in np.ravel(text))
    expected = "LO:HI:N (N log-spaced frequencies in Hz) or a list F1,F2,... in Hz"
    try:
        if ":" in text:
            lo, hi, n = text.split(":")
            lo, hi, n = float(lo), float(hi), float(n)
            if not np.all(np.isfinite([lo, hi, n])):
                raise ValueError
            if n != int(n) or n < 1 or not (0 < lo <= hi) or (n > 1 and lo == hi):
                raise ValueError
            if n > _sizes.MAX_VARIANTS:  # each frequency is a variant: before allocating
                raise ConfigError(source, "--freqs", f"at most {_sizes.MAX_VARIANTS:.3g} "
                                  "frequencies (LO:HI:N with a smaller N)", text)  # fmt: skip
            freqs = np.geomspace(lo, hi, int(n))
        else:
            freqs = np.asarray([float(f) for f in text.split(",") if f.strip()])
    except ConfigError:
        raise
    except ValueError:
        raise ConfigError(source, "--freqs", expected, text) from None
    if len(freqs) == 0:
        raise ConfigError(source, "--freqs", "at least one frequency: " + expected, text)
    if not np.all(np.isfinite(freqs)) or np.any(freqs <= 0):
        raise ConfigError(source, "--freqs", "frequencies > 0 Hz", text)
    return freqs


def parse_amps(text, source="--amps") -> np.ndarray:
    """``A1,A2,...`` (> 0; or a sequence of numbers), else a ConfigError."""
    if not isinstance(text, str):
        text = ",".join(str(float(a)) for a in np.ravel(text))
    try:
        amps = np.asarray([float(a) for a in str(text).split(",") if a.strip()])
    except ValueError:
        raise ConfigError(source, "--amps", "amplitudes A1,A2,... (numbers > 0)", text) from None
    if len(amps) == 0:
        raise ConfigError(source, "--amps", "at least one amplitude (A1,A2,...)", text)
    if not np.all(np.isfinite(amps)) or np.any(amps <= 0):
        raise ConfigError(source, "--amps", "amplitudes > 0", text)
    return amps


def window_of(f, settle_s, measure_s):
    """``(start, length, cycles)`` of the measuring window at ``f`` Hz: it starts after
    ``settle_s`` or one probe period, whichever is longer, and holds the whole cycles that
    last ``measure_s`` or more (one at least)."""
    start = max(settle_s, 1.0 / f)
    cycles = max(1, math.ceil(f * measure_s - 1e-9))
    return start, cycles / f, cycles


def _still(table: dict) -> dict:
    """The config with nothing moving but the probe: still base, no prescribed yaw motion,
    zero rate references (the stabilization mode) and loads without sines and chirps
    (their constant and steps kept: an operating point, not a signal at the probe's
    frequency). The gyro noise stays (``--set noise.gyro_std_deg_s=0`` drops it)."""
    out = merge(table, {})
    out.setdefault("base", {})
    for c in "pqr":
        out["base"][f"{c}_deg_s"] = {"const": 0.0}
    for axis in ("pitch", "yaw"):
        a = out.setdefault(axis, {})
        a.pop("prescribed_rate_deg_s", None)
        a["reference_deg_s"] = {"const": 0.0}
        sig = a.get("load_torque")
        if isinstance(sig, dict):
            sig.pop("sines", None), sig.pop("chirps", None)
    return out


def plan(config, input="base", axis="pitch", base_axis=None, controllers=(None,), freqs=None,
         amps=None, settle_s=0.3, measure_s=0.2, still=False, overrides=None,
         allow_large=False) -> Plan:  # fmt: skip
    """Check a frequency response and lay it out; every problem is a `ConfigError` naming
    the key, raised before anything compiles.

    Args:
        config: scenario TOML path.
        input: ``base``, ``load`` or ``reference`` (see the module's docstring).
        axis: the measured (driven) axis, ``pitch`` or ``yaw``.
        base_axis: ``p``, ``q`` or ``r`` for ``input="base"`` (default: the axis' own,
            ``q`` for pitch, ``r`` for yaw, at zero joint angles).
        controllers: registry names; None keeps the config's.
        freqs, amps: arrays (Hz; deg/s for base and reference, N m for load).
        settle_s, measure_s: see `window_of`.
        still: drop the config's time-varying disturbances first (`_still`).
        overrides: config keys set first (``--set``).
    """
    source = str(config)
    table = read_toml(config)
    if overrides:
        table = merge(table, overrides, source)
    if still:
        table = _still(table)
    if input not in INPUTS:
        raise ConfigError(source, "--input", "one of " + ", ".join(INPUTS), input)
    if axis not in ("pitch", "yaw"):
        raise ConfigError(source, "--axis", "pitch or yaw", axis)
    for name, v in (("--settle-s", settle_s), ("--measure-s", measure_s)):
        if not (np.isfinite(v) and v > 0):
            raise ConfigError(source, name, "a time > 0 s", v)
    freqs = parse_freqs(DEFAULT_FREQS if freqs is None else freqs, source)
    amps = parse_amps(DEFAULT_AMPS[input] if amps is None else amps, source)
    for c in controllers:
        if c is not None and c not in CONTROLLERS:
            raise ConfigError(source, "--controller", "one of " + ", ".join(CONTROLLERS), c)
    n_var = len(freqs) * len(amps) * len(controllers)
    _sizes.check_size(source, "--freqs", "variants (frequencies x amplitudes x controllers)",
                      n_var, _sizes.MAX_VARIANTS, allow_large)  # fmt: skip
    params = params_from_dict(table, source)  # the config itself is valid
    if axis not in params.axes:
        raise ConfigError(
            source, "--axis",
            f"a motor-driven axis of this config ({', '.join(params.axes)}; sim.mode = "
            f"{params.sim.mode!r} prescribes the yaw motion)", axis,
        )  # fmt: skip
    rate_hz = 1.0 / float(params.sim.rate_period)
    f_max = NYQUIST_FRACTION * rate_hz / 2
    if np.any(freqs > f_max * (1 + 1e-12)):
        raise ConfigError(
            source, "--freqs",
            f"frequencies up to {f_max:g} Hz ({NYQUIST_FRACTION} x the rate loop's Nyquist "
            f"frequency, sim.rate_loop_hz = {rate_hz:g})", float(freqs.max()),
        )  # fmt: skip
    if np.any(freqs < F_MIN):
        raise ConfigError(source, "--freqs", f"frequencies of {F_MIN:g} Hz or more", freqs.min())
    if input == "base":
        base_axis = base_axis or ("q" if axis == "pitch" else "r")
        if base_axis not in ("p", "q", "r"):
            raise ConfigError(source, "--base-axis", "p, q or r", base_axis)
        key = f"base.{base_axis}_deg_s"
    elif base_axis is not None:
        raise ConfigError(source, "--base-axis", "only with --input base", base_axis)
    else:
        key = f"{axis}.{'load_torque' if input == 'load' else 'reference_deg_s'}"
    section, name = key.split(".")
    node = table.setdefault(section, {})
    sig = node.get(name, {})
    if not isinstance(sig, dict):  # the loader accepts only tables here
        raise ConfigError(source, key, "a signal table {const, steps, sines, chirps}", sig)
    sig = dict(sig)
    sines = list(sig.get("sines", []))
    sines.append({"amp": 0.0, "freq_hz": 1.0})
    sig["sines"] = sines
    node[name] = sig
    starts, lengths, cycles = map(
        np.asarray, zip(*(window_of(f, settle_s, measure_s) for f in freqs))
    )
    Ts = 1.0 / rate_hz
    n_rate = BLOCK * math.ceil((np.max(starts + lengths) / Ts + 1) / BLOCK - 1e-9)
    horizon = n_rate * Ts
    names = tuple(controllers)
    n_var = len(freqs) * len(amps) * len(names)
    steps = n_var * n_rate * int(params.sim.n_current) * int(params.sim.substeps)
    _sizes.check_size(source, "--freqs", "variant-steps (the lowest frequency sets the horizon)",
                 steps, _sizes.MAX_VARIANT_STEPS, allow_large)  # fmt: skip
    return Plan(
        source=source, input=input, axis=axis, base_axis=base_axis if input == "base" else None,
        signal_key=key, controllers=names, freqs=freqs, amps=amps, settle_s=starts,
        window_s=lengths, cycles=cycles, horizon=horizon, rate_hz=rate_hz, f_max=f_max,
        table=table, sine_index=len(sines) - 1, overrides=dict(overrides or {}),
    )  # fmt: skip


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Probe:
    """One variant's probe frequency and measuring window, as leaves."""

    freq: jax.Array  # Hz
    t0: jax.Array  # s, the window holds the samples with t0 <= t < t1
    t1: jax.Array


def _sums(acc, probe: Probe, t, e):
    """Add one sample to the least-squares sums of ``e`` on ``[1, tau, cos, sin]``, where
    ``tau`` runs from -1 to 1 across the window: ``[1, tau, tau^2, c, s, tau c, tau s, c^2,
    c s, s^2, e, tau e, c e, s e, e^2]``."""
    inside = (t >= probe.t0) & (t < probe.t1)
    tau = (2.0 * t - probe.t0 - probe.t1) / (probe.t1 - probe.t0)
    cycles = probe.freq * t
    s, c = sin_cos(2 * jnp.pi * (cycles - jnp.floor(cycles)))
    one = jnp.ones_like(t)
    terms = jnp.stack(
        [one, tau, tau * tau, c, s, tau * c, tau * s, c * c, c * s, s * s, e, tau * e, c * e,
         s * e, e * e]
    )  # fmt: skip
    return acc + jnp.where(inside, terms, 0.0)


def _response(pair, k: int):
    """One variant: the fit's sums over its window, and whether the run diverged, the
    share of window samples at the current limit and the largest |command| there."""
    params, probe = pair
    return response_sums(params, probe, k)


def response_sums(params, probe: Probe, k: int, checkpoint=False, window=0, metrics=False):
    """One variant's scan with the probe window's sums (`_sums`) of axis ``k``'s rate
    error: ``dict(sums, diverged, n_sat, peak_cmd)``, and with ``metrics`` the run's
    metrics too (``jaxlos.simulate``'s with ``sites=True``, from ``metrics.steady_start``).

    For gradients, as in ``jaxlos.simulate``: ``checkpoint`` rematerializes the scan in
    reverse mode; ``window`` drops the state's tangent every ``window`` rate samples.
    """
    params = loop_params(params)
    sim = params.sim
    dtype = jnp.result_type(sim.dt)
    name = params.axes[k]
    iq_max = params.axis(name).motor.iq_max

    def sample(carry, inputs):
        state, acc, bad, n_sat, peak, accs = carry
        if window:  # truncated sensitivity: the tangent restarts every `window` samples
            restart = inputs.index % window == 0
            state = jax.tree_util.tree_map(
                lambda x: jnp.where(restart, jax.lax.stop_gradient(x), x), state
            )
        state, out = step(params, state, inputs)
        e = out.rate_ref[k] - out.rate[k]
        acc = _sums(acc, probe, out.time, e)
        inside = (out.time >= probe.t0) & (out.time < probe.t1)
        bad = bad | ~jnp.isfinite(e) | (jnp.abs(out.rate[k]) > sim.diverge_rate)
        cmd = jnp.abs(out.iq_cmd[k])
        n_sat = n_sat + jnp.where(inside & (cmd >= iq_max), 1.0, 0.0)
        peak = jnp.where(inside, jnp.maximum(peak, cmd), peak)
        if metrics:
            accs = update_metrics(params, accs, out)
        return (state, acc, bad, n_sat, peak, accs), None

    if checkpoint:  # as `jaxlos.simulate`: each step and each block rematerialized
        sample = jax.checkpoint(sample)

    def block(carry, first):
        inputs = jax.vmap(lambda i: step_inputs(params, i))(first + jnp.arange(BLOCK))
        return jax.lax.scan(sample, carry, inputs)[0], None

    if checkpoint:
        block = jax.checkpoint(block)
    z = jnp.zeros((), dtype)
    accs = init_metrics(params, sites=True) if metrics else ()
    carry = (init_state(params), jnp.zeros((N_SUMS,), dtype), jnp.zeros((), bool), z, z, accs)
    carry, _ = jax.lax.scan(block, carry, BLOCK * jnp.arange(sim.n_rate // BLOCK))
    _, acc, bad, n_sat, peak, accs = carry
    out = dict(sums=acc, diverged=bad, n_sat=n_sat, peak_cmd=peak)
    if metrics:
        out["metrics"] = finalize_metrics(params, accs)
    return out


def harmonic(sums, xp=jnp):
    """``(a_cos, a_sin, residual mean square)`` of the least-squares fit of ``e`` on ``[1,
    tau, cos, sin]`` from its sums (`_sums`, last axis). ``xp``: ``jax.numpy`` (traced,
    differentiable: the tuner's frequency terms) or ``numpy`` (`fit`, in float64)."""
    (n, t, tt, c, s, tc, ts, cc, cs, ss, y, ty, cy, sy, yy) = xp.moveaxis(sums, -1, 0)
    A = xp.stack(
        [xp.stack([n, t, c, s], -1), xp.stack([t, tt, tc, ts], -1),
         xp.stack([c, tc, cc, cs], -1), xp.stack([s, ts, cs, ss], -1)], -2,
    )  # fmt: skip
    b = xp.stack([y, ty, cy, sy], -1)
    coef = xp.linalg.solve(A, b[..., None])[..., 0]
    residual = xp.maximum(yy - xp.sum(coef * b, -1), 0.0) / n
    return coef[..., 2], coef[..., 3], residual


def fit(sums: np.ndarray):
    """``(E, residual mean square)`` from the sums (`_sums`, last axis): ``E`` the
    complex amplitude of ``e``'s first harmonic against the probe's ``sin`` (``e = |E|
    sin(w t + arg E)``), the residual what the fit on ``[1, tau, cos, sin]`` leaves."""
    a_cos, a_sin, residual = harmonic(np.asarray(sums, float), np)
    return a_sin + 1j * a_cos, residual


def window_edges(settle_s, window_s, rate_hz):
    """``(t0, t1)`` of the windows (`Probe`) from their starts and lengths: half a sample
    off the rate grid, so that no sample sits on an edge."""
    Ts = 1.0 / rate_hz
    k0 = np.ceil(np.asarray(settle_s) / Ts - 1e-9)
    k1 = k0 + np.round(np.asarray(window_s) / Ts)
    return (k0 - 0.5) * Ts, (k1 - 0.5) * Ts


@dataclass
class FreqResp:
    plan: Plan
    table: dict  # column -> numpy array, one row per (controller, amplitude, frequency)
    derived: list  # one dict per (controller, amplitude)
    summary: dict


def _variants(p: Plan):
    """Batched params per controller, grouped by compiled structure, and each group's
    rows as (controller, amplitude index, frequency index)."""
    f, a = np.meshgrid(p.freqs, p.amps, indexing="xy")  # (amps, freqs)
    key = f"{p.signal_key}.sines.{p.sine_index}"  # amplitudes in the key's own units
    values = {f"{key}.amp": a.ravel(), f"{key}.freq_hz": f.ravel()}
    fixed = {"sim.horizon": p.horizon, "metrics.steady_start": 0.0}
    batches = []
    for c in p.controllers:
        o = dict(fixed)
        if c is not None:
            o |= {"pitch.controller": c, "yaw.controller": c}
        params = load_batch(p.table, values, overrides=o, source=p.source)
        batches.append((c or params.pitch.controller, params))
    return group_by_structure(batches)


def _probes(p: Plan, n_ctrl: int) -> Probe:
    t0, t1 = window_edges(p.settle_s, p.window_s, p.rate_hz)
    tile = lambda x: np.tile(np.broadcast_to(x, (len(p.amps), len(p.freqs))).ravel(), n_ctrl)  # noqa: E731
    return Probe(tile(p.freqs), tile(t0), tile(t1))


_KERNELS: dict = {}


def _kernel(k: int):
    if k not in _KERNELS:
        fn = functools.partial(_response, k=k)
        _KERNELS[k] = jax.jit(lambda pair: map_variants(fn, pair))
    return _KERNELS[k]


def run(p: Plan, dtype=None) -> tuple:
    """Run a `Plan`: ``(table, summary)``."""
    t_start = time.perf_counter()
    groups = _variants(p)
    n_dev = jax.device_count()
    k = params_from_dict(p.table, p.source).axes.index(p.axis)
    rows, results, compile_s, run_s = [], [], 0.0, 0.0
    for g in groups:
        probe = _probes(p, len(g.members))
        pair = (g.params, probe)
        if dtype is not None:
            from .._params import cast

            pair = (cast(g.params, dtype), Probe(*(np.asarray(x, dtype) for x in
                                                   (probe.freq, probe.t0, probe.t1))))  # fmt: skip
        n = g.size
        pad = -n % n_dev
        if pad:
            pair = jax.tree_util.tree_map(
                lambda x, pad=pad: np.concatenate([x, np.repeat(np.asarray(x)[-1:], pad, 0)]), pair
            )
        t0 = time.perf_counter()
        compiled = _kernel(k).lower(pair).compile()
        compile_s += time.perf_counter() - t0
        t0 = time.perf_counter()
        out = jax.device_get(compiled(pair))
        run_s += time.perf_counter() - t0
        results.append({key: np.asarray(v)[:n] for key, v in out.items()})
        rows += [
            (c, i, j) for c in g.members for i in range(len(p.amps)) for j in range(len(p.freqs))
        ]
    out = {key: np.concatenate([r[key] for r in results]) for key in results[0]}
    table = _table(p, rows, out)
    sim = groups[0].params.sim
    n_var = len(rows)
    summary = dict(
        config=p.source, input=p.input, axis=p.axis, base_axis=p.base_axis,
        signal_key=f"{p.signal_key}.sines.{p.sine_index}", quantity=QUANTITY[p.input][0],
        gain_unit=QUANTITY[p.input][1], amp_unit=AMP_UNIT[p.input],
        controllers=list(dict.fromkeys(r[0] for r in rows)), freqs_hz=p.freqs,
        amps=p.amps, f_max_hz=p.f_max, nyquist_fraction=NYQUIST_FRACTION,
        horizon_s=p.horizon, variants=n_var, groups=len(groups), devices=n_dev,
        variant_steps=n_var * sim.n_rate * sim.n_current * sim.substeps,
        compile_s=compile_s, run_s=run_s, wall_s=time.perf_counter() - t_start,
        overrides=p.overrides,
    )  # fmt: skip
    return table, summary


def _table(p: Plan, rows, out) -> dict:
    E, residual = fit(out["sums"])
    amps = p.amps[[i for _, i, _ in rows]]
    freqs = p.freqs[[j for _, _, j in rows]]
    amp_si = amps * (math.pi / 180 if p.input != "load" else 1.0)
    if p.input == "base":
        H, out_amp = -E / amp_si, np.abs(E)  # w = w_ref - e; w_ref holds no probe
    elif p.input == "load":
        H, out_amp = E / amp_si, np.abs(E)
    else:
        H, out_amp = 1.0 - E / amp_si, np.abs(amp_si - E)  # w = w_ref - e
    # RMS of what the fit leaves over the fundamental's RMS (|amplitude| / sqrt 2)
    distortion = np.sqrt(residual) / np.maximum(out_amp / math.sqrt(2), 1e-300)
    n_win = out["sums"][:, 0]
    table = dict(
        input=np.asarray([p.input] * len(rows)),
        controller=np.asarray([c for c, _, _ in rows]),
        axis=np.asarray([p.axis] * len(rows)),
        amp=amps, freq_hz=freqs,
        gain=np.abs(H), gain_db=20 * np.log10(np.abs(H)),
        phase_deg=None,
        distortion=distortion,
        saturated_fraction=out["n_sat"] / n_win,
        peak_cmd_a=out["peak_cmd"],
        diverged=out["diverged"].astype(bool),
        window_start_s=p.settle_s[[j for _, _, j in rows]],
        window_s=p.window_s[[j for _, _, j in rows]],
        cycles=p.cycles[[j for _, _, j in rows]],
    )  # fmt: skip
    # In (-270, 90] deg: a loop's phase lag from 0 past -180 reads as one curve, without
    # unwrapping, which a point whose fundamental is below the fit's residual (large
    # distortion: its phase is noise) would throw off for every point after it.
    table["phase_deg"] = (np.angle(H, deg=True) + 270.0) % 360.0 - 270.0
    if p.input == "reference":
        S = E / amp_si
        table["sensitivity_db"] = 20 * np.log10(np.abs(S))
    bad = table["diverged"]
    for key in (
        "gain",
        "gain_db",
        "phase_deg",
        "distortion",
        *(["sensitivity_db"] if "sensitivity_db" in table else []),
    ):
        table[key] = np.where(bad, np.nan, table[key])
    return table


def _interp_log(freqs, values, at):
    """``values`` at frequency ``at`` (linear in log f); NaN outside the measured range."""
    if not (freqs[0] <= at <= freqs[-1]) or not np.all(np.isfinite(values)):
        return float("nan")
    return float(np.interp(np.log(at), np.log(freqs), values))


def _crossing(freqs, values, level):
    """First frequency where ``values`` falls below ``level`` (linear in log f), else NaN."""
    below = np.nonzero(values < level)[0]
    if len(below) == 0 or below[0] == 0:
        return float("nan")
    i = below[0]
    x0, x1, y0, y1 = np.log(freqs[i - 1]), np.log(freqs[i]), values[i - 1], values[i]
    return float(np.exp(x0 + (level - y0) * (x1 - x0) / (y1 - y0)))


def derived(p: Plan, table: dict) -> list:
    """Figures of merit per (controller, amplitude) from the curves over frequency."""
    out = []
    n_f = len(p.freqs)
    ctrls = list(dict.fromkeys(table["controller"].tolist()))
    by_ctrl = {}
    for start in range(0, len(table["freq_hz"]), n_f):
        sl = slice(start, start + n_f)
        c, amp = str(table["controller"][start]), float(table["amp"][start])
        f, g = table["freq_hz"][sl], table["gain_db"][sl]
        row = dict(controller=c, amp=amp, amp_unit=AMP_UNIT[p.input])
        ok = np.isfinite(g)
        row["diverged_points"] = int(np.sum(table["diverged"][sl]))
        if np.any(ok):
            i = int(np.nanargmax(np.where(ok, g, -np.inf)))
            row["peak_gain_db"], row["peak_gain_hz"] = float(g[i]), float(f[i])
        if p.input == "reference":
            row["bandwidth_3db_hz"] = _crossing(f, g, -3.0)
            s = table["sensitivity_db"][sl]
            if np.any(np.isfinite(s)):
                i = int(np.nanargmax(s))
                row["peak_sensitivity_db"], row["peak_sensitivity_hz"] = float(s[i]), float(f[i])
        if p.input == "base":
            row["isolation_1hz_db"] = _interp_log(f, g, 1.0)
            row["isolation_10hz_db"] = _interp_log(f, g, 10.0)
        if p.input == "load":
            row["rate_error_per_nm_1hz_db"] = _interp_log(f, g, 1.0)
            row["rate_error_per_nm_10hz_db"] = _interp_log(f, g, 10.0)
        d = table["distortion"][sl]
        if np.any(np.isfinite(d)):
            i = int(np.nanargmax(d))
            row["max_distortion"], row["max_distortion_hz"] = float(d[i]), float(f[i])
        row["max_saturated_fraction"] = float(np.max(table["saturated_fraction"][sl]))
        out.append(row)
        by_ctrl.setdefault(c, []).append(g)
    # How far from linear: the spread of the gain over the amplitudes, per controller.
    for c in ctrls:
        curves = np.asarray(by_ctrl[c])
        spread = np.nanmax(curves, 0) - np.nanmin(curves, 0) if len(curves) > 1 else None
        for row in out:
            if row["controller"] == c and spread is not None and np.any(np.isfinite(spread)):
                i = int(np.nanargmax(spread))
                row["amplitude_spread_db"], row["amplitude_spread_hz"] = (
                    float(spread[i]),
                    float(p.freqs[i]),
                )
    return out


def run_freqresp(config, out=None, overwrite=False, plots=True, dtype=None, **kwargs) -> FreqResp:
    """Plan (`plan`, every check before compiling), run, and write under ``out``:
    freqresp.csv, freqresp.json, freqresp.md and the Bode plots."""
    p = plan(config, **kwargs)
    if out is None:
        table, summary = run(p, dtype)
        return FreqResp(p, table, derived(p, table), summary)
    with _io.claim_out_dir(out, overwrite=overwrite) as (out, _):
        for old in Path(out).glob("bode_*.png"):
            old.unlink()  # --overwrite: no plot of an earlier run beside these numbers
        table, summary = run(p, dtype)
        figures = derived(p, table)
        _write(Path(out), p, table, figures, summary)
        if plots:
            from ._plots import bode_plots

            summary["pictures"] = [q.name for q in bode_plots(p, table, summary, out)]
            _io.write_json(Path(out) / "freqresp.json", _json(p, table, figures, summary))
        return FreqResp(p, table, figures, summary)


def _json(p, table, figures, summary):
    return dict(summary=summary, derived=figures, points={k: v.tolist() for k, v in table.items()})


def _write(out: Path, p: Plan, table, figures, summary):
    import csv
    import io

    buf = io.StringIO()
    w = csv.writer(buf)
    keys = list(table)
    w.writerow(keys)
    for i in range(len(table["freq_hz"])):
        w.writerow([_cell(table[k][i]) for k in keys])
    _io.atomic_write(out / "freqresp.csv", buf.getvalue())
    _io.write_json(out / "freqresp.json", _json(p, table, figures, summary))
    _io.atomic_write(out / "freqresp.md", markdown(p, figures, summary))


def _cell(v):
    if isinstance(v, (np.floating, float)):
        return "nan" if not np.isfinite(v) else f"{float(v):.6g}"
    if isinstance(v, (np.bool_, bool)):
        return int(v)
    return v


def markdown(p: Plan, figures, summary) -> str:
    keys = [k for k in figures[0] if k not in ("controller", "amp", "amp_unit")]
    for row in figures[1:]:
        keys += [k for k in row if k not in keys and k not in ("controller", "amp", "amp_unit")]
    lines = [
        f"# Frequency response: {summary['quantity']}\n",
        f"{p.source}, input `{summary['signal_key']}`, axis {p.axis}; "
        f"{len(p.freqs)} frequencies {p.freqs[0]:g}-{p.freqs[-1]:g} Hz (limit {p.f_max:g} Hz "
        f"= {NYQUIST_FRACTION} x the rate loop's Nyquist), amplitudes in {AMP_UNIT[p.input]}.\n",
        "| controller | amp | " + " | ".join(keys) + " |",
        "|" + "---|" * (len(keys) + 2),
    ]
    for row in figures:
        cells = [_fmt(row.get(k)) for k in keys]
        lines.append(f"| {row['controller']} | {row['amp']:g} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _fmt(v):
    if v is None:
        return "-"
    if isinstance(v, int):
        return str(v)
    return "nan" if not np.isfinite(v) else f"{v:.4g}"
