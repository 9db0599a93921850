"""The fit's residual and its Levenberg-Marquardt solve.

Formulation (docs/logs.md, "How the fit works"; benchmarks/README.md has the measurements
that chose it): the logged q-axis current is replayed into the mechanics alone, so the
gimbal sees the logged motor torque and no controller runs. The closed sliding-mode loop
is chaotic at the sampling scale, so its simulated trajectory cannot be matched sample by
sample to a log; open loop, the mechanics are a smooth, nearly linear map from the
parameters to the rate. The simulated gyro rate is compared with the logged one at every
sample. The rate is restarted at the start of each window (multiple shooting: each
window's initial joint rate is fitted with the rest), so errors in the replayed torque
cannot build up over the whole log.

The residual runs the same `_plant` functions as the simulator (the axis' mechanics with
the other joint prescribed or held, the resonance's rotor, the gyro's low-pass), on the
same `Params` pytree, so any parameter of them (inertia, friction, loads, unbalance,
resonance) is fitted through its config key without code of its own here. A current
sensor's noise in the replayed current is an input error, handled by a Kalman gain on
the rate (`rate_gain`). The voltage replay drives the motor model too (`Data.voltage`).
"""

import dataclasses
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from .. import _hardware, _motor, _plant
from .._config import ConfigError
from .._loop import loop_params
from . import _params
from ._log import DEG, Log


@dataclass(frozen=True)
class Data:
    """The log as the residual reads it (SI units), one row per log sample."""

    t: np.ndarray
    iq: np.ndarray  # A, the replayed current
    gyro: np.ndarray  # deg/s (the residual's unit)
    base: np.ndarray | None  # (n, 3) rad/s, or None: the config's base motion
    starts: np.ndarray  # sample index where each window starts
    substeps: int  # RK4 steps per log sample
    layout: "Layout"
    current: str = "iq_a"  # the log column replayed ("voltage": uq_v and ud_v)
    # Steady-state Kalman gain on the rate (0: pure replay; `rate_gain`).
    gain: float = 0.0
    # The voltage replay: the logged dq voltages (V) and d current (A), and the noise
    # std each matched output is divided by (gyro deg/s, then i_q and i_d in A).
    ud: np.ndarray | None = None
    uq: np.ndarray | None = None
    id: np.ndarray | None = None
    sigma: tuple = (1.0,)

    @property
    def voltage(self):
        return self.current == "voltage"

    def measured(self):
        """The matched log columns, ``(n, outputs)``: the gyro, with the voltage replay
        the currents too."""
        cols = [self.gyro] + ([self.iq, self.id] if self.voltage else [])
        return np.stack(cols, axis=1)

    @property
    def axis(self):
        return self.layout.name


REQUIRED = ("gyro_deg_s", "iq_a")
# What a fit can replay: the current sensor's reading (default), the rate loop's command,
# or the dq voltages into the motor model ("voltage").
CURRENT_COLUMNS = ("iq_a", "iq_cmd_a", "voltage")
VOLTAGE_COLUMNS = ("uq_v", "ud_v", "iq_a", "id_a")


def data_from_log(log: Log, params, decimation: int, window_s: float, current="iq_a",
                  kalman=True) -> Data:  # fmt: skip
    """The residual's inputs (the log checked against the scenario first). ``kalman``:
    correct the replayed rate by the steady-state Kalman gain of the config's current
    sensor noise (`rate_gain`)."""
    mode = params.sim.mode
    if log.axis not in params.axes:
        raise ConfigError(
            log.source, "axis",
            "an axis the config drives: a pitch log with sim.mode = 'pitch' or 'two_axis', "
            "a yaw log with sim.mode = 'two_axis' (in pitch mode the yaw joint follows a "
            "prescribed rate, no motor)",
            f"axis {log.axis!r}, mode {mode!r}",
        )  # fmt: skip
    if current not in CURRENT_COLUMNS:
        raise ConfigError("--current", current, "one of " + ", ".join(CURRENT_COLUMNS))
    for name in VOLTAGE_COLUMNS if current == "voltage" else (current,):
        if name not in log.columns:
            raise ConfigError(log.source, name, f"a column '{name}' (replayed or matched by "
                              f"the {current} replay)")  # fmt: skip
    if current == "voltage":
        sigma = _voltage_checks(log, params)
    n = len(log)
    per = max(1, int(round(window_s / log.dt))) if window_s > 0 else n
    if per < 10:
        raise ConfigError("--window-s", "window_s", f"at least 10 log samples "
                          f"({10 * log.dt:g} s) or 0 (one window)", window_s)  # fmt: skip
    starts = np.arange(0, n - 1, per)
    if len(starts) > 1 and n - 1 - starts[-1] < per // 2:  # a short tail joins the window before
        starts = starts[:-1]
    c = log.columns
    base = None
    if all(k in c for k in ("base_p_deg_s", "base_q_deg_s", "base_r_deg_s")):
        base = np.stack([c[k] for k in ("base_p_deg_s", "base_q_deg_s", "base_r_deg_s")], 1) / DEG
    substeps = decimation  # one RK4 step per rate period: the mechanics alone are smooth
    gain = rate_gain(params, log.axis, log.dt, current) if kalman else 0.0
    layout = Layout.of(params, log.axis, current == "voltage")
    if current == "voltage":
        return Data(log.t, c["iq_a"], c["gyro_deg_s"], base, starts, substeps, layout,
                    current, 0.0, c["ud_v"], c["uq_v"], c["id_a"], sigma)  # fmt: skip
    return Data(log.t, c[current], c["gyro_deg_s"], base, starts, substeps, layout, current,
                gain)  # fmt: skip


def _voltage_checks(log: Log, params):
    """The voltage replay holds each logged voltage over one sample, as the loop holds it
    over a current-loop period: the log must hold every current-loop period. Its outputs
    are weighed by the config's noise figures: returns ``(gyro, current)`` stds."""
    if abs(log.dt - float(params.sim.dt)) > 1e-6 * log.dt:
        raise ConfigError(log.source, "t", f"samples at the current-loop period "
                          f"({float(params.sim.dt):g} s) for the voltage replay (the voltage "
                          f"changes every period)", f"spacing {log.dt:.6g} s")  # fmt: skip
    var_i = _current_variance(params, log.axis)
    gyro = _gyro_variance(params, log.axis)
    if var_i <= 0 or gyro <= 0:
        raise ConfigError(
            log.source, "iq_a" if var_i <= 0 else "gyro_deg_s",
            "noise figures in the config for the voltage replay, which weighs the gyro and "
            f"the current residuals by them ([{log.axis}.current_sensor] noise_std or lsb; "
            "noise.gyro_std_deg_s or a gyro table)",
        )  # fmt: skip
    return (float(np.sqrt(gyro)), float(np.sqrt(var_i)), float(np.sqrt(var_i)))


def _current_variance(params, name):
    """The current sensor's error variance per sample, A^2: noise and quantization."""
    c = params.axis(name).hardware.current_sensor
    return float(c.noise_std) ** 2 * c.noisy + float(c.lsb) ** 2 / 12 * c.quantized


def _gyro_variance(params, name):
    """The gyro's white noise variance per sample in (deg/s)^2, its quantization included."""
    g = params.axis(name).hardware.gyro
    ts = float(params.sim.rate_period)
    white = float(_hardware.gyro_white_std(g, params.sim.gyro_std, ts)) if g.on else float(
        params.sim.gyro_std)  # fmt: skip
    return white**2 * DEG**2 + (float(g.lsb) * DEG) ** 2 / 12 * g.quantized


def rate_gain(params, name: str, dt: float, current="iq_a") -> float:
    """The steady-state Kalman gain that corrects the replayed rate towards the logged
    gyro each sample, for the config's current-sensor noise (0 without it, or when the
    command is replayed): the measured current's noise ``sigma_i`` enters the replay as a
    torque error, a random walk of the rate with variance ``q = (Kt sigma_i dt / J)^2``
    per sample, against the gyro's white noise ``r`` (docs/logs.md). Residuals are then
    the filter's innovations, white, so the standard errors stay honest."""
    axis = params.axis(name)
    c = axis.hardware.current_sensor
    if current != "iq_a" or not c.on:
        return 0.0
    var_i = _current_variance(params, name)
    J = float(_body_inertia(params, name))
    if axis.hardware.resonance.on:
        J += float(axis.hardware.resonance.rotor_inertia)
    kt = 1.5 * float(axis.motor.n_p) * float(axis.motor.phi)
    q = var_i * (kt * dt / J * DEG) ** 2
    r = _gyro_variance(params, name)
    if q <= 0 or r <= 0:
        return 0.0 if q <= 0 else 1.0
    prior = 0.5 * (q + np.sqrt(q * q + 4 * q * r))
    return float(prior / (prior + r))


def _body_inertia(params, name):
    """The axis' true body inertia at zero joint angles (what its motor turns)."""
    J_A, J_K = np.asarray(params.plant.J_A), np.asarray(params.plant.J_K)
    return J_A[1, 1] if name == "pitch" else J_K[2, 2] + J_A[2, 2]


def _exogenous(params, t, base_now, base_slope):
    exo = _plant.exogenous(params, t)
    if base_now is None:
        return exo
    return dataclasses.replace(
        exo, base_rate=tuple(base_now[j] for j in range(3)),
        base_acc=tuple(base_slope[j] for j in range(3)),
    )  # fmt: skip


def inputs(data: Data) -> dict:
    """The arrays `replay` scans over: passed in as arguments, not closed over, so that
    the compiled code holds no copy of the log (constant-folded, a closed-over log made
    each trace slower to compile)."""
    n = len(data.t)
    reset = np.full(n, -1)
    reset[data.starts] = np.arange(len(data.starts))
    base = data.base if data.base is not None else np.zeros((n, 3))
    nxt = lambda a: np.concatenate([a[1:], a[-1:]])  # noqa: E731
    u = np.stack([data.ud, data.uq], 1) if data.voltage else np.zeros((n, 2))
    return dict(t=data.t, iq0=data.iq, iq1=nxt(data.iq), b0=base, b1=nxt(base), reset=reset,
                u=u)  # fmt: skip


@dataclass(frozen=True)
class Layout:
    """The replayed state of the logged axis: joint angle and rate, with a resonance the
    twist and rotor rate, with a gyro low-pass its output and rate (`_hardware`), with
    the voltage replay the currents i_d, i_q."""

    name: str
    k: int  # its index in params.axes
    two_mass: bool
    filtered: bool
    any_two_mass: bool  # some axis of the config has the fields (PlantState shape)
    any_filtered: bool
    # the config's stiffness (N m/rad) and gyro bandwidth (rad/s): constants that scale
    # the fast states' coordinates
    stiffness: float
    bandwidth: float
    voltage: bool = False

    @classmethod
    def of(cls, params, name, voltage=False):
        hw = params.axis(name).hardware
        return cls(name, params.axes.index(name), bool(hw.resonance.on), bool(hw.gyro.filtered),
                   _hardware.any_axis(params, "resonance"),
                   _hardware.any_axis(params, "gyro", "filtered"),
                   float(hw.resonance.stiffness), float(hw.gyro.bandwidth), voltage)  # fmt: skip

    @property
    def n_fast(self):
        """The first window's fitted states beyond the rate: spring torque (N m) and rotor
        rate less joint rate (deg/s); gyro output less rate (deg/s) and its rate / wn;
        the currents i_d, i_q (A)."""
        return 2 * self.two_mass + 2 * self.filtered + 2 * self.voltage

    @property
    def iy(self):
        """Index of the gyro filter's output in the state (its rate follows)."""
        return 2 + 2 * self.two_mass

    @property
    def ic(self):
        """Index of i_d in the state (i_q follows)."""
        return self.iy + 2 * self.filtered

    @property
    def n(self):
        return 2 + self.n_fast

    def rigid(self):
        """Indices moved together when the rate is reset or corrected: a rate offset of
        the whole axis (rotor and gyro output with it)."""
        return [1] + [3] * self.two_mass + [self.iy] * self.filtered

    def plant_state(self, params, s, iq):
        """The `PlantState` (`unstack` form) of the replayed state ``s`` and current ``iq``,
        every other axis at rest."""
        z = jnp.zeros_like(s[0])
        per = lambda v: tuple(v if j == self.k else z for j in range(len(params.axes)))  # noqa: E731
        i_d, i_q = (s[self.ic], s[self.ic + 1]) if self.voltage else (z, iq)
        fields = dict(angle=per(s[0]), rate=per(s[1]), i_d=per(i_d), i_q=per(i_q))
        if self.any_two_mass:
            fields.update(twist=per(s[2] if self.two_mass else z),
                          rotor_rate=per(s[3] if self.two_mass else z))  # fmt: skip
        if self.any_filtered:
            j = self.iy
            fields.update(gyro=per(s[j] if self.filtered else z),
                          gyro_rate=per(s[j + 1] if self.filtered else z))  # fmt: skip
        return _plant.PlantState(**fields)

    def first(self, rate, fast):
        """The state at the log's first sample from the fitted rate (rad/s) and ``fast``."""
        z = jnp.zeros_like(rate)
        s = [z, rate]
        if self.two_mass:
            s += [fast[0] / self.stiffness, rate + fast[1] / DEG]
        if self.filtered:
            i = 2 * self.two_mass
            s += [rate + fast[i] / DEG, fast[i + 1] * self.bandwidth / DEG]
        if self.voltage:
            s += [fast[self.ic - 2], fast[self.ic - 1]]
        return jnp.stack(s)


def replay(params, data: Data, rate0, fast, xs: dict):
    """The simulated outputs at every log sample, ``(n, outputs)`` (`Data.measured`: the
    gyro rate in deg/s; with the voltage replay the currents i_q, i_d too): the logged
    axis driven by the logged current (linear between samples) or voltages (held), the
    rate set to ``rate0[w]`` (joint rate, deg/s) at window ``w``'s first sample, the
    fast states (`Layout.n_fast`) at ``fast`` at the log's first. The outputs are sampled
    before the step, as the loop's gyro; then, with a Kalman gain, the state is moved
    towards the logged gyro. ``xs``: `Problem.arrays` of ``data``."""
    params = loop_params(params)
    lay = data.layout
    name, k = lay.name, lay.k
    hw = params.axis(name).hardware
    h = float(data.t[1] - data.t[0]) / data.substeps
    has_base = data.base is not None
    gyro = xs["measured"][:, 0] if data.gain else jnp.zeros_like(xs["t"])
    xs = (xs["t"], xs["iq0"], xs["iq1"], xs["b0"], xs["b1"], xs["reset"], gyro, xs["u"])
    motor = params.axis(name).motor
    rate0 = rate0 / DEG
    rigid = np.zeros(lay.n)
    rigid[lay.rigid()] = 1.0
    rigid = jnp.asarray(rigid, rate0.dtype)
    scale = 1.0 + hw.gyro.scale_error  # 0 where the axis has no gyro table
    iy = lay.iy

    def sample(s, x):
        t, iq0, iq1, b0, b1, r, logged, u = x
        shift = rate0[jnp.maximum(r, 0)] - s[1]
        s = jnp.where(r == 0, lay.first(rate0[0], fast),
                      jnp.where(r > 0, s + shift * rigid, s))  # fmt: skip
        diq, db = (iq1 - iq0) / (h * data.substeps), (b1 - b0) / (h * data.substeps)

        def f(tau, s):
            iq = iq0 + diq * tau
            xx = lay.plant_state(params, s, iq)
            exo = _exogenous(params, t + tau, (b0 + db * tau) if has_base else None, db)
            acc, kin = _plant.one_axis_mechanics(params, name, xx, exo)
            ds = [s[1], acc]
            if lay.two_mass:
                ds += [s[3] - s[1], _plant.rotor_acceleration(params, xx, exo, kin, k, name)]
            if lay.filtered:
                ds += list(_hardware.gyro_filter_derivative(hw.gyro, s[iy], s[iy + 1],
                                                            kin.rate(name)))  # fmt: skip
            if lay.voltage:  # eq. (6)-(7) at the rotor's speed, the voltage held
                speed = _plant.friction_rate(params, xx, k, name)
                ds += list(_motor.current_derivatives(motor, s[lay.ic], s[lay.ic + 1], speed,
                                                      u[0], u[1]))  # fmt: skip
            seen = (s[iy] if lay.filtered else kin.rate(name)) * scale * DEG
            if lay.voltage:
                seen = jnp.stack([seen, s[lay.ic + 1], s[lay.ic]])
            return jnp.stack(ds), seen

        # RK4 written as one loop over its stages, so the mechanics appear once in the
        # compiled body (four inlined stages quadrupled the fit's compile time).
        def stage(j, c):
            s0, kk, total, measured = c
            n, i = j // 4, j % 4
            frac = jnp.where(i == 0, 0.0, jnp.where(i == 3, 1.0, 0.5))
            kk, seen = f(n * h + frac * h, s0 + (frac * h) * kk)
            measured = jnp.where(j == 0, seen, measured)
            total = total + jnp.where((i == 0) | (i == 3), 1.0, 2.0) * kk
            last = i == 3
            s0 = jnp.where(last, s0 + (h / 6.0) * total, s0)
            total = jnp.where(last, jnp.zeros_like(total), total)
            kk = jnp.where(last, jnp.zeros_like(kk), kk)
            return s0, kk, total, measured

        z = jnp.zeros_like(s)
        m0 = jnp.zeros((3,) if lay.voltage else (), s.dtype)
        s1, _, _, measured = jax.lax.fori_loop(0, 4 * data.substeps, stage, (s, z, z, m0))
        if data.gain:
            # the sample's innovation corrects the state after its step: the correction's
            # effect on this step's end state is the same to first order in h
            s1 = s1 + (data.gain * (logged - measured) / DEG) * rigid
        return s1, measured

    dtype = jnp.result_type(params.sim.dt)
    _, out = jax.lax.scan(sample, jnp.zeros((lay.n,), dtype), xs)
    return out if lay.voltage else out[:, None]


@dataclass(frozen=True)
class Problem:
    params: object  # the config's Params
    fitted: tuple  # FitParam
    maps: tuple  # LeafMap
    data: Data

    @property
    def n_windows(self):
        return len(self.data.starts)

    @property
    def n_fast(self):
        return self.data.layout.n_fast

    def split(self, y):
        """Coordinates -> (config values, window rates in deg/s, first window's fast
        states)."""
        p, w = len(self.fitted), self.n_windows
        return _params.to_values(self.fitted, y[:p]), y[p : p + w], y[p + w :]

    def arrays(self) -> dict:
        """The log's arrays, the argument ``xs`` of `simulate` and `residual`."""
        return dict(inputs(self.data), measured=self.data.measured())

    def outputs(self, y, xs):
        """The simulated matched outputs ``(n, outputs)`` (`Data.measured`)."""
        values, rate0, fast = self.split(y)
        p = _params.apply(self.params, self.fitted, self.maps, values)
        return replay(p, self.data, rate0, fast, xs)

    def simulate(self, y, xs):
        """The simulated gyro rate (deg/s)."""
        return self.outputs(y, xs)[:, 0]

    def residual(self, y, xs):
        """Simulated less logged, each output over its noise std (`Data.sigma`; the
        current replay's gyro alone stays in deg/s), flattened sample by sample."""
        sigma = jnp.asarray(self.data.sigma, xs["measured"].dtype)[None, :]
        return ((self.outputs(y, xs) - xs["measured"]) / sigma).ravel()

    def gyro_residual(self, res):
        """The gyro's part of a `residual`, in deg/s."""
        k = len(self.data.sigma)
        return np.asarray(res).reshape(-1, k)[:, 0] * self.data.sigma[0]

    def residual_jac(self, y, xs):
        """The residual and its Jacobian, one forward pass with all tangents vmapped."""
        f = lambda u: self.residual(u, xs)  # noqa: E731
        r, cols = jax.vmap(lambda e: jax.jvp(f, (y,), (e,)), out_axes=(None, 1))(
            jnp.eye(y.shape[0], dtype=y.dtype)
        )
        return r, cols

    def solver_residual(self):
        """`residual` as the solver sees it: its linearization is the stored Jacobian of
        `residual_jac`. Measured: the solver's own linearization of the scan (jvps
        through its stored intermediates) took 2.3 s per Levenberg-Marquardt step against
        0.2 s for this Jacobian."""

        @jax.custom_jvp
        def res(y, xs):
            return self.residual(y, xs)

        @res.defjvp
        def _(primals, tangents):
            y, xs = primals
            r, jac = self.residual_jac(y, xs)
            return r, jac @ tangents[0]

        return res

    def start(self, values):
        """The coordinates of ``values`` with each window's rate at its logged gyro rate
        and the fast states at rest relative to it."""
        z = _params.to_coords(self.fitted, values)
        fast = np.zeros(self.n_fast)
        if self.data.voltage:
            fast[-2:] = self.data.id[0], self.data.iq[0]
        return np.concatenate([z, self.data.gyro[self.data.starts], fast])


def solve(problem: Problem, starts, max_steps=100, rtol=None, atol=None, logs=None):
    """Levenberg-Marquardt (optimistix) from each row of ``starts`` (coordinates), all in
    one vmapped call, the Jacobian by forward mode; the Jacobian at each solution comes
    out of the same compiled call. ``logs``: `Problem.arrays` of one log per start
    (leading axis; logs of the same length, times and windows), else the problem's own
    log for every start. Tolerances: 1e-8 in float64, 1e-5 in float32. Returns ``(y,
    residual, steps, ok, jac)`` per start."""
    import optimistix as optx

    # Tolerances the precision can reach (float32 stops short of 1e-8 and would report
    # every start unconverged).
    tol = 1e-8 if jnp.result_type(float) == jnp.float64 else 1e-5
    solver = optx.LevenbergMarquardt(rtol=rtol or tol, atol=atol or tol)
    fn = problem.solver_residual()

    def one(y0, xs):
        sol = optx.least_squares(
            fn, solver, y0, args=xs, max_steps=max_steps, throw=False, options={"jac": "fwd"}
        )
        r, jac = problem.residual_jac(sol.value, xs)
        ok = sol.result == optx.RESULTS.successful
        return sol.value, r, sol.stats["num_steps"], ok, jac

    xs = problem.arrays() if logs is None else logs
    run = jax.jit(jax.vmap(one, in_axes=(0, None if logs is None else 0)))
    return run(jnp.asarray(starts), jax.tree_util.tree_map(jnp.asarray, xs))
