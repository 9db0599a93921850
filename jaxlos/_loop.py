"""The multi-rate sampled-data loop and `simulate`.

One rate-loop period is `step`: sample the gyro, run each axis' rate controller, then
``n_current`` current-loop periods, each an STW voltage update (zero-order hold) and an
RK4 integration of the plant. `simulate` scans `step` over the horizon with the metrics
folded in (`update_metrics`), so a batch keeps no traces unless asked for; users who
scan `step` themselves get the same numbers.
"""

import dataclasses
import functools
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from . import _anchor as anchor
from . import _devices, _hardware, _metrics, _motor, _params, _plant, _signals
from ._config import params_from_dict
from ._fast import log_positive, sin_cos
from ._params import SITES, Params, nominal_model
from .controllers import CONTROLLERS, RateMeasurement, stw

NOISE_BLOCK = 32  # rate samples whose gyro noise is drawn in one vectorized call


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class AxisState:
    """Controller-side state of one axis."""

    ctrl: object  # the rate controller's state
    stw_d: jax.Array  # STW integral of the id loop
    stw_q: jax.Array  # STW integral of the iq loop
    queue: jax.Array  # commands waiting out the computation delay, oldest first
    gyro_bias: jax.Array | None = None  # the gyro's Gauss-Markov bias (when it has one)


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class LoopState:
    plant: _plant.PlantState
    axes: tuple  # AxisState per driven axis, ``params.axes`` order
    anchor: anchor.Anchor  # the plant's carried sin/cos (`_anchor`)


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class StepInputs:
    """What drives one rate-loop period from outside: the sample number ``index``
    (``t = index * rate_period``) and standard-normal gyro noise draws per axis; with a
    gyro bias or a noisy current sensor, ``hardware_noise`` (axes x
    `_hardware.noise_per_axis`): the bias draw, then i_d, i_q draws per current period."""

    index: jax.Array
    gyro_noise: jax.Array
    hardware_noise: jax.Array | None = None


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class StepOutputs:
    """Signals at the rate-loop sample (arrays over the driven axes), SI units."""

    time: jax.Array
    rate: jax.Array  # true inertial rate
    rate_meas: jax.Array  # what the gyro reported
    rate_ref: jax.Array
    iq_cmd: jax.Array  # current command computed at this sample (after saturation)
    i_q: jax.Array
    i_d: jax.Array
    i_q_meas: jax.Array  # what the current sensor reported at this sample (i_q without one)
    i_d_meas: jax.Array
    u_q: jax.Array  # dq voltages applied over the period's first current-loop step, V
    u_d: jax.Array
    d_hat: jax.Array  # disturbance estimate used at this sample (0 without observer)
    d_true: jax.Array  # smooth part of the lumped disturbance: dw/dt + a w - b i_q
    saturated: jax.Array
    # site -> the argument of each sign / signed-power site at this sample (0 where the
    # axis has no such site); the STW errors are those of the period's first current step
    sites: dict


def init_state(params: Params) -> LoopState:
    """The loop at rest: gimbal still, currents zero, controllers reset."""
    dtype = jnp.result_type(params.sim.dt)
    axes = []
    for name in params.axes:
        axis = params.axis(name)
        ctrl = CONTROLLERS[axis.controller].init(axis.gains, dtype)
        z = jnp.zeros((), dtype)
        bias = _initial_bias(params, name, dtype) if axis.hardware.gyro.biased else None
        axes.append(AxisState(ctrl, z, z, jnp.zeros((params.sim.delay,), dtype), bias))
    plant = _plant.initial_state(params, dtype)
    t0 = jnp.zeros((), dtype)
    return LoopState(plant, tuple(axes), anchor.at(loop_params(params), t0, _plant.unstack(plant)))


def loop_params(params: Params) -> Params:
    """``params`` as the loop reads them: the true and nominal inertia matrices as their
    entries, computed once (`_params.unpacked`). `simulate` does this before its scan;
    `step` does it for params that have not had it."""
    if isinstance(params.plant, _params.LoopPlant):
        return params
    return dataclasses.replace(params, plant=_params.unpacked(params.plant))


def step(params: Params, state: LoopState, inputs: StepInputs):
    """One rate-loop period: ``(params, state, inputs) -> (state, outputs)``; the function
    `simulate` scans (see `step_inputs` and `update_metrics` to scan it yourself)."""
    params = loop_params(params)
    sim = params.sim
    Ts = sim.rate_period
    t = inputs.index * Ts
    x = _plant.unstack(state.plant)
    now = jax.lax.cond(  # from scratch now and then, so that the rotations' rounding stays small
        inputs.index % anchor.REANCHOR == 0, lambda: anchor.at(params, t, x), lambda: state.anchor
    )
    x = anchor.attach(params, x, now)
    _, kin = _plant.mechanics(params, x, *anchor.stage(params, t, 0.0, x, now))

    cmds, applied_cmds, new_axes, outs, site_args = [], [], [], [], []
    for k, name in enumerate(params.axes):
        axis = params.axis(name)
        controller = CONTROLLERS[axis.controller]
        a, b = nominal_model(params, name)
        rate, rate_dot = kin.rate(name), kin.rate_dot(name)
        rate_ref, rate_ref_dot = _signals.value_and_rate(axis.reference, t)
        ax = state.axes[k]
        pending = ax.queue[0] if sim.delay > 0 else None
        meas = RateMeasurement(
            rate=_measured_rate(params, name, k, x, rate, ax, inputs),
            rate_ref=rate_ref,
            rate_ref_dot=rate_ref_dot,
            b=b,
            a=a,
            period=Ts,
            iq_max=axis.motor.iq_max,
            smoothing=params.smoothing,
            applied_cmd=pending,
            anti_windup=sim.anti_windup,
        )
        d_hat = getattr(ax.ctrl, "d_hat", jnp.zeros_like(rate))
        site = controller.sites(axis.gains, ax.ctrl, meas) if controller.sites else {}
        cmd, ctrl = controller.step(axis.gains, ax.ctrl, meas)
        if sim.delay > 0:
            applied, queue = pending, jnp.concatenate([ax.queue[1:], cmd[None]])
        else:
            applied, queue = cmd, ax.queue
        cmds.append(cmd)
        applied_cmds.append(applied)
        bias = ax.gyro_bias
        if axis.hardware.gyro.biased:
            bias = _hardware.bias_next(axis.hardware.gyro, bias, Ts, inputs.hardware_noise[k, 0])
        new_axes.append(AxisState(ctrl, ax.stw_d, ax.stw_q, queue, bias))
        i_d_meas, i_q_meas = _sensed_currents(axis, x.i_d[k], x.i_q[k], inputs, k, 0)
        outs.append(
            dict(
                rate=rate,
                rate_meas=meas.rate,
                rate_ref=rate_ref,
                iq_cmd=cmd,
                i_q=x.i_q[k],
                i_d=x.i_d[k],
                i_q_meas=i_q_meas,
                i_d_meas=i_d_meas,
                d_hat=d_hat,
                d_true=rate_dot + a * rate - b * x.i_q[k],
                saturated=jnp.abs(cmd) >= axis.motor.iq_max,
            )
        )
        site.update(stw_d=-x.i_d[k], stw_q=applied - x.i_q[k])
        if axis.hardware.friction.on:
            site.update(friction=_plant.friction_rate(params, x, k, name))
        site_args.append({n: site.get(n, jnp.zeros_like(rate)) for n in SITES})

    widths = params.smoothing

    def current_period(carry, j):
        x, stw_d, stw_q, start = carry
        x = anchor.attach(params, x, start)
        tj = t + j * sim.dt
        u_d, u_q, nd, nq = [], [], [], []
        for k, name in enumerate(params.axes):
            axis = params.axis(name)
            m = axis.motor
            i_d, i_q = _sensed_currents(axis, x.i_d[k], x.i_q[k], inputs, k, j)
            ud, vd = stw.voltage(
                axis.current_gains, stw_d[k], 0.0, i_d, m.Rs, m.L, sim.dt, widths.stw_d
            )
            iq_ref = applied_cmds[k]
            uq, vq = stw.voltage(
                axis.current_gains, stw_q[k], iq_ref, i_q, m.Rs, m.L, sim.dt, widths.stw_q
            )
            ud, uq = _motor.limit_voltage(m, ud, uq, sim.circular_voltage_limit)
            u_d.append(ud), u_q.append(uq), nd.append(vd), nq.append(vq)

        def f(tau, xx):
            return _plant.derivative(
                params, xx, u_d, u_q, *anchor.stage(params, tj, tau, xx, start)
            )

        x = _plant.rk4(f, x, sim.dt, sim.substeps)
        # The next period's anchor goes through the loop carry: computed inside the period
        # that uses it, XLA would recompute it in each stage's fused loop.
        carry = (x, tuple(nd), tuple(nq), anchor.advanced(params, tj, start, sim.dt, x))
        return carry, (tuple(u_d), tuple(u_q))

    stw_d = tuple(a.stw_d for a in new_axes)
    stw_q = tuple(a.stw_q for a in new_axes)
    # Not unrolled: measured, unrolling the two current periods gained nothing and
    # doubled the compile time of the two-axis loop.
    (x, stw_d, stw_q, end), (u_d, u_q) = jax.lax.scan(
        current_period, (x, stw_d, stw_q, now), jnp.arange(sim.n_current)
    )
    for k, o in enumerate(outs):
        o.update(u_d=u_d[k][0], u_q=u_q[k][0])
    new_axes = tuple(
        AxisState(a.ctrl, stw_d[k], stw_q[k], a.queue, a.gyro_bias) for k, a in enumerate(new_axes)
    )
    sites = {n: jnp.stack([a[n] for a in site_args]) for n in SITES}
    outputs = StepOutputs(
        time=t, sites=sites, **{key: jnp.stack([o[key] for o in outs]) for key in outs[0]}
    )
    return LoopState(_plant.stack(x), new_axes, end), outputs


def _measured_rate(params: Params, name, k, x, rate, ax: AxisState, inputs: StepInputs):
    """What axis ``k``'s gyro reports at this sample: the true inertial rate plus white
    noise of std ``noise.gyro_std_deg_s``, or the gyro model (`_hardware`) when the axis
    has a ``[<axis>.gyro]`` table."""
    sim, g = params.sim, params.axis(name).hardware.gyro
    if not g.on:
        return rate + sim.gyro_std * inputs.gyro_noise[k]
    white = _hardware.gyro_white_std(g, sim.gyro_std, sim.rate_period) * inputs.gyro_noise[k]
    return _hardware.gyro_output(g, x.gyro[k] if g.filtered else rate, ax.gyro_bias, white)


def _sensed_currents(axis, i_d, i_q, inputs: StepInputs, k, j):
    """The ``(i_d, i_q)`` axis ``k``'s current loops see in current period ``j``."""
    c = axis.hardware.current_sensor
    if not c.on:
        return i_d, i_q
    draws = (None, None)
    if c.noisy:
        row = inputs.hardware_noise[k]
        draws = tuple(jax.lax.dynamic_index_in_dim(row, 1 + 2 * j + n, keepdims=False)
                      for n in (0, 1))  # fmt: skip
    return _hardware.sensed_current(c, i_d, draws[0]), _hardware.sensed_current(c, i_q, draws[1])


def _hardware_key(seed):
    """The stream of the hardware effects' draws: split off the seed's key, so that the
    gyro's white-noise stream (``fold_in`` of the seed's key) is the one it always was."""
    return jax.random.split(jax.random.key(seed))[1]


def _initial_bias(params: Params, name, dtype):
    """The gyro's bias at switch-on: a draw from its stationary distribution."""
    k = params.axes.index(name)
    draw = jax.random.normal(jax.random.fold_in(_hardware_key(params.sim.seed), k), (), dtype)
    g = params.axis(name).hardware.gyro
    return g.bias_std * draw


def hardware_draws(seed, index, n_axes: int, n_per_axis: int, dtype):
    """Standard-normal draws ``(n_axes, n_per_axis)`` of rate sample ``index`` for the
    hardware effects, counter-based as `gyro_draws` (whatever the grouping of the
    samples), from their own stream; each hash gives two normals (Box-Muller's sine and
    cosine)."""
    key = _hardware_key(seed)
    pairs = (n_per_axis + 1) // 2
    rows = []
    for k in range(n_axes):
        draws = []
        for j in range(pairs):
            words = jax.random.key_data(jax.random.fold_in(key, (index * n_axes + k) * pairs + j))
            u0, u1 = ((words[i].astype(dtype) + 0.5) * 2.0**-32 for i in range(2))  # in (0, 1)
            r = jnp.sqrt(-2.0 * log_positive(u0))
            s, c = sin_cos(2.0 * jnp.pi * u1)
            draws += [r * c, r * s]
        rows.append(jnp.stack(draws[:n_per_axis]))
    return jnp.stack(rows)


def make_step():
    """The jitted one-rate-period `step`, for users to scan or vmap in their own code."""
    return jax.jit(step)


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class SimResult:
    metrics: dict  # axis -> metric name -> value
    traces: object  # StepOutputs stacked over decimated samples, or None
    final_state: LoopState


def gyro_draws(key, index, n_axes: int, dtype):
    """Standard-normal gyro draws ``(n_axes,)`` for rate sample ``index``.

    Axis ``k`` of sample ``i`` is one counter-based draw, ``fold_in(key, i * n_axes + k)``
    (one threefry hash), whatever the grouping of the samples: its 64 bits are two
    32-bit uniforms, turned into a normal by Box-Muller with the vectorizable log and
    cos of `_fast` (a tail cut at 6.7 sigma).
    """
    draws = []
    for k in range(n_axes):  # one axis at a time: no small minor axis in the arithmetic
        words = jax.random.key_data(jax.random.fold_in(key, index * n_axes + k))
        u0, u1 = ((words[j].astype(dtype) + 0.5) * 2.0**-32 for j in range(2))  # in (0, 1)
        draws.append(jnp.sqrt(-2.0 * log_positive(u0)) * sin_cos(2.0 * jnp.pi * u1)[1])
    return jnp.stack(draws)


def step_inputs(params: Params, index) -> StepInputs:
    """What `simulate` feeds `step` at rate sample ``index``: the index and the gyro draws
    of ``params.sim.seed`` (zeros where the configuration has no noise)."""
    n_axes = len(params.axes)
    dtype = jnp.result_type(params.sim.dt)
    index = jnp.asarray(index)
    extra = _hardware.noise_per_axis(params)
    hw = hardware_draws(params.sim.seed, index, n_axes, extra, dtype) if extra else None
    if not params.sim.gyro_noise:
        return StepInputs(index, jnp.zeros((n_axes,), dtype), hw)
    return StepInputs(
        index, gyro_draws(jax.random.key(params.sim.seed), index, n_axes, dtype), hw
    )


def init_metrics(params: Params, sites: bool = False) -> tuple:
    """The in-scan metric accumulators (one per driven axis), before the first sample;
    ``sites``: the ``site_rms_*`` metrics too (see `simulate`)."""
    dtype = jnp.result_type(params.sim.dt)
    return tuple(_metrics.init(dtype, sites) for _ in params.axes)


def update_metrics(params: Params, accs: tuple, outputs: StepOutputs) -> tuple:
    """Fold one `step`'s outputs into the accumulators."""
    return tuple(_metrics.update(acc, params.sim, outputs, k) for k, acc in enumerate(accs))


def finalize_metrics(params: Params, accs: tuple) -> dict:
    """``{axis: {metric: value}}`` from the accumulators after the last sample."""
    return {
        name: _metrics.finalize(
            acc, params.sim, CONTROLLERS[params.axis(name).controller].has_observer
        )
        for name, acc in zip(params.axes, accs)
    }


def _divisor_near(n: int, target: float) -> int:
    """The divisor of ``n`` closest to ``target`` (at least 1)."""
    return min((d for d in range(1, n + 1) if n % d == 0), key=lambda d: (abs(d - target), d))


def _block_size(n_rate: int, checkpoint: bool, window: int) -> int:
    if window:
        return min(window, n_rate)
    if checkpoint:
        return _divisor_near(n_rate, n_rate**0.5)
    # The largest size up to NOISE_BLOCK that divides n_rate: one loop body (a tail block
    # would compile the whole step twice).
    return max(d for d in range(1, min(NOISE_BLOCK, n_rate) + 1) if n_rate % d == 0)


def _simulate(
    params: Params,
    trace_every: int | None = None,
    checkpoint: bool = False,
    window: int = 0,
    sites: bool = False,
    batched: bool = False,
) -> SimResult:
    # batched: ``params`` hold a leading variant axis, and each per-variant function is
    # vmapped inside the loop body (`_each`), so the body is traced once, batched, instead
    # of traced and then batched again by vmap's scan rule.
    each = _each if batched else _as_is
    params = each(loop_params)(params)
    sim = params.sim

    def sample(carry, inputs):
        state, accs = carry
        state, out = each(step, in_axes=(0, 0, _inputs_axes(inputs)))(params, state, inputs)
        return (state, each(update_metrics)(params, accs, out)), out

    def metrics_only(carry, inputs):
        return sample(carry, inputs)[0], None

    if checkpoint:
        # Reverse mode stores what each scan iteration needs for its backward pass. With
        # every step rematerialized, the samples in blocks and each block rematerialized
        # too, it keeps one carry per block plus one per step of the block being
        # differentiated, for about one more forward pass of work.
        metrics_only = jax.checkpoint(metrics_only)

    draw = each(step_inputs, in_axes=(0, None), out_axes=StepInputs(None, 0, 0))

    def block(carry, first, count, keep):
        """``count`` rate samples from ``first``; ``keep`` returns their outputs. The
        gyro draws of the block are drawn as one vectorized call."""
        if window:  # truncated sensitivity: the state's tangent restarts at each block
            carry = (jax.lax.stop_gradient(carry[0]), carry[1])
        inputs = jax.vmap(lambda i: draw(params, i))(first + jnp.arange(count))
        if keep:
            return jax.lax.scan(sample, carry, inputs)
        return jax.lax.scan(metrics_only, carry, inputs)[0], None

    carry = (each(init_state)(params), each(functools.partial(init_metrics, sites=sites))(params))
    if not batched:
        carry = _batched_like(sim.dt, carry)
    if trace_every is None:
        size = _block_size(sim.n_rate, checkpoint, window)
        n_blocks, rest = divmod(sim.n_rate, size)

        def outer(c, first):
            return block(c, first, size, False)

        if checkpoint:
            outer = jax.checkpoint(outer)
        carry, _ = jax.lax.scan(outer, carry, size * jnp.arange(n_blocks))
        if rest:  # only a window that does not divide the horizon leaves a tail
            carry, _ = block(carry, n_blocks * size, rest, False)
        traces = None
    else:
        if checkpoint or window:
            raise ValueError("checkpoint and window are for gradients of the metrics: no traces")
        if sim.n_rate % trace_every:
            raise ValueError(f"trace_every={trace_every} must divide n_rate={sim.n_rate}")

        def traced_block(c, first):
            c, outs = block(c, first, trace_every, True)
            return c, jax.tree_util.tree_map(lambda y: y[0], outs)

        carry, traces = jax.lax.scan(
            traced_block, carry, trace_every * jnp.arange(sim.n_rate // trace_every)
        )
        if batched:  # samples x variants -> variants x samples, as vmap gives them
            traces = jax.tree_util.tree_map(lambda y: jnp.moveaxis(y, 0, 1), traces)
    state, accs = carry
    return SimResult(each(finalize_metrics)(params, accs), traces, state)


def _as_is(fn, in_axes=None, out_axes=None):
    """One variant's function, for one variant."""
    return fn


def _each(fn, in_axes=0, out_axes=0):
    """One variant's function over the leading variant axis (``jax.vmap``)."""
    return jax.vmap(fn, in_axes=in_axes, out_axes=out_axes)


def _inputs_axes(inputs):
    """`StepInputs`' variant axes in a batched loop: the sample index is shared."""
    return StepInputs(None, 0, None if inputs.hardware_noise is None else 0)


def _batched_like(ref, tree):
    """``tree`` as it is, but batched wherever ``ref`` is (under `jax.vmap`). vmap's rule
    for a scan traces the loop body again each time it finds another carry batched; a
    carry that starts batched is found so on the first pass (the loop lowers about twice
    as fast, nested scans more)."""
    keep = jnp.logical_or(ref == ref, True)
    return jax.tree_util.tree_map(lambda x: jnp.where(keep, x, x), tree)


_STATIC = ("trace_every", "checkpoint", "window", "sites")


def _count(name, value, what, least):
    """An integer option of `simulate` (a bool is not one), else TypeError / ValueError."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise TypeError(f"{name}: expected {what}, got {value!r} ({type(value).__name__})")
    if value < least:
        raise ValueError(f"{name}: expected {what}, got {value!r}")


@functools.lru_cache(maxsize=64)
def _one_variant_ranks(mode, pitch, yaw, leaves):
    """The rank of each leaf of one variant of that structure (the default config's), or
    None where its leaves do not line up with ``leaves`` of the caller's (a user's own
    pytree with other leaves: left to jax)."""
    table = {"sim": {"mode": mode}, "pitch": {"controller": pitch}, "yaw": {"controller": yaw}}
    ranks = tuple(np.ndim(x) for x in jax.tree_util.tree_leaves(params_from_dict(table)))
    return ranks if len(ranks) == leaves else None


def check_call(
    name, params, trace_every=None, checkpoint=False, window=0, sites=False, batched=False
):
    """What `simulate` / `simulate_batch` check before tracing: the kind of ``params`` and
    the options, as the config loader checks a file (TypeError for a wrong kind,
    ValueError for a wrong value, each saying what was expected), and that every leaf has
    the rank of one variant (plus a leading batch axis for ``batched``)."""
    if not isinstance(params, Params):
        raise TypeError(
            f"{name}: expected params of type jaxlos.Params (from jaxlos.load_config), got "
            f"{type(params).__name__}"
        )
    if trace_every is not None:
        _count(name, trace_every, "trace_every = None or an integer >= 1", 1)
        if params.sim.n_rate % trace_every:
            raise ValueError(
                f"{name}: expected trace_every dividing the {params.sim.n_rate} rate-loop "
                f"samples of the horizon, got {trace_every}"
            )
    if not isinstance(checkpoint, (bool, np.bool_)):
        raise TypeError(f"{name}: expected checkpoint = True or False, got {checkpoint!r}")
    if not isinstance(sites, (bool, np.bool_)):
        raise TypeError(f"{name}: expected sites = True or False, got {sites!r}")
    _count(name, window, "window = an integer >= 0 of rate-loop samples (0: exact)", 0)
    if isinstance(params.plant, _params.LoopPlant):
        return
    leaves = jax.tree_util.tree_leaves_with_path(params)
    try:
        one = _one_variant_ranks(
            params.sim.mode, params.pitch.controller, params.yaw.controller, len(leaves)
        )
    except (ValueError, KeyError):  # a controller or mode the loader does not know
        return
    if one is None:
        return
    first = None  # (batch size, leaf) of the first leaf
    for (path, x), rank in zip(leaves, one):
        shape = jnp.shape(x)
        want = rank + batched
        if len(shape) != want:
            leaf = _params._leaf_name(path)
            if batched:
                raise ValueError(
                    f"{name}: expected every leaf with a leading batch axis (jaxlos.batch, "
                    f"jaxlos.load_batch), got {leaf} of shape {shape} (one variant's has "
                    f"{rank} axes); for one variant call jaxlos.simulate"
                )
            raise ValueError(
                f"{name}: expected one variant's params, got {leaf} of shape {shape} "
                f"({rank} axes in one variant); for one value per variant use "
                "jaxlos.batch / jaxlos.load_batch and jaxlos.simulate_batch"
            )
        if batched:
            first = first or (shape[0], _params._leaf_name(path))
            if shape[0] != first[0]:
                raise ValueError(
                    f"{name}: expected one batch size on every leaf, got {first[0]} "
                    f"variants in {first[1]} and {shape[0]} in {_params._leaf_name(path)}"
                )


class _Checked:
    """A jitted simulation whose arguments are checked (`check_call`) before jax sees
    them; everything else (``lower``, the compile cache) is the jitted function's."""

    def __init__(self, jitted, name, batched):
        self._jitted, self._name, self._batched = jitted, name, batched
        functools.update_wrapper(self, jitted)
        self.__name__ = self.__qualname__ = name

    def __call__(self, params, trace_every=None, checkpoint=False, window=0, sites=False):
        check_call(self._name, params, trace_every, checkpoint, window, sites, self._batched)
        return self._jitted(params, trace_every=trace_every, checkpoint=checkpoint,
                            window=window, sites=sites)  # fmt: skip

    def __getattr__(self, attr):
        return getattr(self._jitted, attr)


simulate = _Checked(jax.jit(_simulate, static_argnames=_STATIC), "simulate", False)
simulate.__doc__ = """Simulate one variant over the horizon (jit-compiled): `step` scanned
over every rate sample with `update_metrics` folded in.

Args:
    params: a `Params` pytree (see `load_config`).
    trace_every: keep every n-th rate-loop sample as traces (must divide the number of
        rate samples); ``None`` keeps none, only the metrics.
    checkpoint: rematerialize the loop in reverse-mode autodiff (``jax.grad``), so that
        memory grows with the square root of the horizon instead of linearly, at about
        one more forward pass of work. Same results; metrics only (no traces).
    window: for gradients of a loop too chaotic to differentiate over the whole
        horizon: the state's tangent is dropped every ``window`` rate samples, so each
        parameter's effect is followed for that long only (a truncated sensitivity).
        The values are unchanged; ``0`` (default) gives the exact derivative.
    sites: add each sign site's steady RMS argument to the metrics (``site_rms_<site>``,
        see `SITES`), what smoothing widths are sized from. Off by default, as carrying
        them slows the loop; the other metrics are the same either way.
Returns:
    `SimResult` with ``metrics[axis][name]``, ``traces`` and the final loop state.
Raises:
    TypeError / ValueError before tracing, saying what was expected: ``params`` not a
    `Params`, an option of the wrong kind or value, a leaf with a batch axis (those go to
    `simulate_batch`).
"""


def _simulate_batch(
    params: Params,
    trace_every: int | None = None,
    checkpoint: bool = False,
    window: int = 0,
    sites: bool = False,
) -> SimResult:
    """`simulate` vmapped over a leading batch axis of every leaf (see `jaxlos.batch`).

    With several jax devices the variants are split over them; where XLA compiles the loop
    as one kernel, they run in cache-sized passes (`_devices.map_batch`)."""
    fn = functools.partial(
        _simulate,
        trace_every=trace_every,
        checkpoint=checkpoint,
        window=window,
        sites=sites,
        batched=True,
    )
    return _devices.map_batch(fn, params)


simulate_batch = _Checked(
    jax.jit(_simulate_batch, static_argnames=_STATIC), "simulate_batch", True
)
