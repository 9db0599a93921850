"""TOML scenario configs -> `Params`, validated once, outside jit.

Every problem is a `ConfigError` naming the file, the key and what was expected, raised
before anything compiles. Units are SI with angles in rad, except keys whose names say
``_deg`` / ``_deg_s``, converted here. Scalar numbers may also be numpy arrays (one
value per variant): the sweep machinery builds whole batches through this one loader.
"""

import copy
import math
import re
import reprlib
import tomllib
import warnings
from pathlib import Path

import numpy as np

from . import _hardware, _signals
from ._motor import Motor
from ._params import MODES, SITES, Axis, Base, Params, Plant, Sim, Smoothing
from .controllers import CONTROLLERS, STWGains, stw

DEG = math.pi / 180.0

# Paper Section IV and Table I.
J_A_NOMINAL = [[0.0835, 0.0, 0.0], [0.0, 0.125035, 0.0], [0.0, 0.0, 0.0835]]
# The paper gives no outer-gimbal inertia; a frame a little heavier than the inner one.
J_K_NOMINAL = [[0.12, 0.0, 0.0], [0.0, 0.10, 0.0], [0.0, 0.0, 0.15]]
ZERO3 = [[0.0] * 3 for _ in range(3)]
MOTOR = dict(Rs=1.52, L=0.004, n_p=4.0, phi=0.0931, Udc=200.0, iq_max=5.0)
FRICTION = 7.403e-5  # B2, N m s / rad; B1 taken equal
_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")


class ConfigError(ValueError):
    """A config problem: ``file: key: expected ..., got ...``."""

    def __init__(self, source, key, expected, got=None):
        self.source, self.key, self.expected = str(source), key, expected
        msg = f"{source}: key '{key}': expected {expected}"
        if isinstance(got, (np.ndarray, np.generic)):
            got = got.tolist()  # 0.05, not array(0.05)
        if got is not None:
            msg += f", got {_GOT.repr(got)}"
        super().__init__(msg)


# How an error shows the value it got: a value nested thousands of levels deep (which the
# loaders refuse) must not overflow the stack in its own error message.
_GOT = reprlib.Repr()
_GOT.maxlevel, _GOT.maxdict, _GOT.maxlist, _GOT.maxtuple = 8, 24, 24, 24
_GOT.maxstring = _GOT.maxother = 400


class _Reader:
    """Walks one TOML table, recording what was read so unknown keys can be reported."""

    def __init__(self, source, table, prefix=""):
        self.source, self.table, self.prefix = source, table, prefix
        if not isinstance(table, dict):
            raise ConfigError(source, prefix.rstrip(".") or "<root>", "a table", table)
        self.used = set()

    def key(self, name):
        return self.prefix + name

    def error(self, name, expected, got=None):
        return ConfigError(self.source, self.key(name), expected, got)

    def has(self, name):
        return name in self.table

    def raw(self, name, default=None):
        self.used.add(name)
        return self.table.get(name, default)

    def sub(self, name):
        self.used.add(name)
        return _Reader(self.source, self.table.get(name, {}), self.key(name) + ".")

    def number(self, name, default=None, *, positive=False, nonnegative=False, integer=False):
        value = self.raw(name, default)
        if value is None:
            raise self.error(name, "a value (required)")
        if isinstance(value, bool) or not _is_numeric(value):
            raise self.error(name, "an integer" if integer else "a number", value)
        if type(value) is float or (type(value) is int and abs(value) <= 2**53):
            return self._one_number(name, value, positive, nonnegative, integer)
        arr = np.asarray(value, dtype=float)
        if not np.all(np.isfinite(arr)):
            raise self.error(name, "a finite number", value)
        if integer and not np.all(arr == np.round(arr)):
            raise self.error(name, "an integer", value)
        if positive and not np.all(arr > 0):
            raise self.error(name, "a number > 0", value)
        if nonnegative and not np.all(arr >= 0):
            raise self.error(name, "a number >= 0", value)
        return arr

    def _one_number(self, name, value, positive, nonnegative, integer):
        # `number`'s checks on one Python number, without numpy's (a sweep or a tuning
        # job loads every scenario hundreds of times)
        x = float(value)
        if not math.isfinite(x):
            raise self.error(name, "a finite number", value)
        if integer and not x.is_integer():
            raise self.error(name, "an integer", value)
        if positive and not x > 0:
            raise self.error(name, "a number > 0", value)
        if nonnegative and not x >= 0:
            raise self.error(name, "a number >= 0", value)
        return np.asarray(x)

    def string(self, name, default, choices):
        value = self.raw(name, default)
        if not isinstance(value, str) or value not in choices:
            raise self.error(name, "one of " + ", ".join(repr(c) for c in choices), value)
        return value

    def boolean(self, name, default):
        value = self.raw(name, default)
        if not isinstance(value, bool):
            raise self.error(name, "true or false", value)
        return value

    def matrix3(self, name, default):
        value = self.raw(name, default)
        try:
            arr = np.asarray(value, dtype=float)
        except (TypeError, ValueError):
            arr = None
        if arr is None or arr.shape != (3, 3) or not np.all(np.isfinite(arr)):
            raise self.error(name, "a 3x3 array of numbers [[..], [..], [..]] in kg m^2", value)
        return arr

    def done(self):
        unknown = sorted(set(self.table) - self.used)
        if unknown:
            known = ", ".join(sorted(self.used)) or "none"
            raise self.error(unknown[0], f"no such key here (known keys: {known})")


# The reader's public name: `tuning` reads its job files with it.
ConfigReader = _Reader

def _is_numeric(value):
    if isinstance(value, (int, float, np.integer, np.floating)):
        return True
    return isinstance(value, np.ndarray) and value.dtype.kind in "iuf"


def _check_inertia(r: _Reader, name, J, accepted=False):
    """Symmetric positive definite, else an error; a warning if it could not be a real
    rigid body (principal moments break the triangle inequality, as the paper's Case 1),
    unless the config accepts that (``plant.accept_non_rigid_inertia``)."""
    if not np.allclose(J, J.T, atol=1e-12):
        raise r.error(name, "a symmetric inertia matrix", J.tolist())
    eig = np.linalg.eigvalsh(J)
    if eig[0] <= 0:
        raise r.error(name, "a positive definite inertia matrix", f"eigenvalues {eig.tolist()}")
    if eig[0] + eig[1] < eig[2] and not accepted:
        warnings.warn(
            f"{r.source}: key '{r.key(name)}': principal moments {np.round(eig, 5).tolist()} "
            "break the triangle inequality (no real rigid body has them); accepted as given "
            f"(set {r.key('accept_non_rigid_inertia')} = true to accept it without this "
            "warning)",
            stacklevel=2,  # one location: shown once per session
        )


def _signal(r: _Reader, name, default_const=0.0, scale=1.0, chirps=True) -> _signals.Signal:
    """A signal table: ``{const = c, steps = [{amp, t0, rise}], sines = [{amp, freq_hz,
    phase_deg}], chirps = [{amp, f0_hz, f1_hz, duration, t0}]}``; ``scale`` converts the
    amplitudes (deg/s -> rad/s). ``chirps=False`` where a closed-form integral is needed."""
    if not r.has(name):
        r.used.add(name)
        return _signals.constant(default_const * scale)
    s = r.sub(name)
    const = s.number("const", 0.0) * scale
    rows = {"steps": [], "sines": [], "chirps": []}
    for kind, found in rows.items():
        items = s.raw(kind, [])
        if not isinstance(items, list):
            raise s.error(kind, "a list of tables", items)
        if kind == "chirps" and items and not chirps:
            raise s.error(kind, "no chirps here (the angle needs a closed-form integral)", items)
        for i, item in enumerate(items):
            t = _Reader(r.source, item, f"{s.key(kind)}.{i}.")
            if kind == "steps":
                found.append(
                    (t.number("amp") * scale, t.number("t0", 0.0, nonnegative=True),
                     t.number("rise", 0.01, positive=True))
                )  # fmt: skip
            elif kind == "sines":
                found.append(
                    (t.number("amp") * scale, t.number("freq_hz", nonnegative=True),
                     t.number("phase_deg", 0.0) * DEG)
                )  # fmt: skip
            else:
                found.append(
                    (t.number("amp") * scale, t.number("f0_hz", nonnegative=True),
                     t.number("f1_hz", nonnegative=True), t.number("t0", 0.0, nonnegative=True),
                     t.number("duration", positive=True))
                )  # fmt: skip
            t.done()
    s.done()

    def columns(found, n):
        if not found:
            return [np.zeros((0,))] * n
        cols = list(zip(*found))
        return [np.stack(np.broadcast_arrays(*c), axis=-1) for c in cols]

    cols = [columns(rows[k], n) for k, n in (("steps", 3), ("sines", 3), ("chirps", 5))]
    return _signals.Signal(np.asarray(const), *cols[0], *cols[1], *cols[2])


def _gains(r: _Reader, spec):
    """The ``gains`` table of an axis for registry entry ``spec``: its defaults filled in,
    every gain positive except those the controller says may be zero."""
    g = r.sub("gains")
    for key in g.table:
        if key not in spec.defaults:
            raise g.error(key, "a gain of this controller: " + ", ".join(spec.defaults))
    values = {
        k: g.number(k, v, nonnegative=k in spec.may_be_zero, positive=k not in spec.may_be_zero)
        for k, v in spec.defaults.items()
    }
    g.done()
    return spec.gains(**values)


def _axis(r: _Reader, name, motor: Motor, default_ref, body_inertia) -> Axis:
    a = r.sub(name)
    controller = a.string("controller", "sosmc_ftdo", tuple(CONTROLLERS))
    spec = CONTROLLERS[controller]
    gains = _gains(a, spec)
    c = a.sub("current_gains")
    current = STWGains(**{k: c.number(k, v, positive=True) for k, v in stw.DEFAULTS.items()})
    c.done()
    viscous, hardware = _hardware.read_axis(a, body_inertia, FRICTION)
    axis = Axis(
        gains=gains,
        current_gains=current,
        motor=motor,
        friction=viscous,
        reference=_signal(a, "reference_deg_s", default_ref, DEG),
        load=_signal(a, "load_torque"),
        prescribed_rate=_signal(a, "prescribed_rate_deg_s", 0.0, DEG, chirps=False),
        hardware=hardware,
        controller=controller,
    )
    a.done()
    return axis


def params_from_dict(table: dict, source="<dict>") -> Params:
    """Build `Params` from a parsed config table (see `configs/` for the keys)."""
    check_depth(table, source)
    root = _Reader(source, table)
    root.raw("name"), root.raw("description")

    s = root.sub("sim")
    mode = s.string("mode", "pitch", MODES)
    horizon = float(s.number("horizon", 2.0, positive=True))
    current_hz = float(s.number("current_loop_hz", 20000.0, positive=True))
    rate_hz = float(s.number("rate_loop_hz", 10000.0, positive=True))
    ratio = current_hz / rate_hz
    if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
        raise s.error(
            "rate_loop_hz",
            f"a rate loop whose period is a whole multiple of the current-loop period "
            f"(current_loop_hz / rate_loop_hz = {ratio:g} is not a positive integer)",
            rate_hz,
        )
    n_current = int(round(ratio))
    if not horizon * rate_hz < 2.0**62:  # (inf and NaN too): past any count of steps
        raise s.error("horizon", f"fewer than 2^62 rate-loop periods ({1 / rate_hz:g} s)",
                      horizon)  # fmt: skip
    n_rate = int(math.floor(horizon * rate_hz + 1e-9))
    if n_rate < 1:
        raise s.error("horizon", f"at least one rate-loop period ({1 / rate_hz:g} s)", horizon)
    substeps = int(s.number("substeps", 1, positive=True, integer=True))
    delay = int(s.number("delay_samples", 0, nonnegative=True, integer=True))
    seed = s.number("seed", 0, nonnegative=True, integer=True)
    if np.any(seed >= 2.0**63):  # past int64: the cast would wrap
        raise s.error("seed", "an integer in [0, 2^63)", seed)
    seed = seed.astype(np.int64)
    anti_windup = s.boolean("anti_windup", False)
    if s.has("smoothing_eps"):
        raise s.error(
            "smoothing_eps",
            "no single width any more: one per site in the [smoothing] table ("
            + ", ".join(f"smoothing.{k}" for k in SITES) + ")",
            s.table["smoothing_eps"],
        )
    s.done()

    sm = root.sub("smoothing")
    smoothing = Smoothing(*(sm.number(k, 0.0, nonnegative=True) for k in SITES))
    sm.done()

    n = root.sub("noise")
    gyro_std = n.number("gyro_std_deg_s", 0.0, nonnegative=True) * DEG
    n.done()

    m = root.sub("metrics")
    steady_start = m.number("steady_start", min(0.5, horizon / 2), nonnegative=True)
    if np.any(steady_start >= horizon):
        raise m.error("steady_start", f"a time before the horizon ({horizon} s)", steady_start)
    metric_values = dict(
        steady_start=steady_start,
        settle_band=m.number("settle_band_deg_s", 1.0, positive=True) * DEG,
        observer_band=m.number("observer_band", 0.5, positive=True),
        diverge_rate=m.number("diverge_rate_deg_s", 3000.0, positive=True) * DEG,
    )
    m.done()

    p = root.sub("plant")
    J_A_nom = p.matrix3("J_A_nominal", J_A_NOMINAL)
    dJ_A = p.matrix3("dJ_A", ZERO3)
    J_K_nom = p.matrix3("J_K_nominal", J_K_NOMINAL)
    dJ_K = p.matrix3("dJ_K", ZERO3)
    accepted = p.boolean("accept_non_rigid_inertia", False)
    _check_inertia(p, "J_A_nominal", J_A_nom, accepted)
    _check_inertia(p, "J_K_nominal", J_K_nom, accepted)
    _check_inertia(p, "dJ_A", J_A_nom + dJ_A, accepted)
    _check_inertia(p, "dJ_K", J_K_nom + dJ_K, accepted)
    plant = Plant(J_A_nom, dJ_A, J_K_nom, dJ_K, p.number("inertia_scale", 1.0, positive=True))
    p.done()

    mo = root.sub("motor")
    motor = Motor(**{k: mo.number(k, v, positive=True) for k, v in MOTOR.items()})
    circular = mo.string("voltage_limit", "circular", ("circular", "per_axis")) == "circular"
    mo.done()

    b = root.sub("base")
    base = Base(*(_signal(b, f"{c}_deg_s", 0.0, DEG) for c in "pqr"))
    b.done()

    # The body inertia each axis' motor drives at zero joint angles (a resonance given by
    # its frequency needs it).
    J_A, J_K, scale = J_A_nom + dJ_A, J_K_nom + dJ_K, plant.inertia_scale
    pitch = _axis(root, "pitch", motor, 60.0, scale * J_A[1, 1])
    yaw = _axis(root, "yaw", motor, 0.0, scale * (J_K[2, 2] + J_A[2, 2]))
    root.done()

    sim = Sim(
        dt=np.asarray(1.0 / current_hz), gyro_std=gyro_std, seed=seed,
        **metric_values, mode=mode, n_rate=n_rate, n_current=n_current, substeps=substeps,
        delay=delay, anti_windup=anti_windup,
        gyro_noise=bool(np.any(gyro_std > 0)) or any(np.any(a.hardware.gyro.arw > 0)
                                                     for a in (pitch, yaw)),
        circular_voltage_limit=circular,
    )  # fmt: skip
    _check_frequencies(source, base, pitch, yaw, current_hz, rate_hz)
    return Params(sim=sim, plant=plant, base=base, pitch=pitch, yaw=yaw, smoothing=smoothing)


def _check_frequencies(source, base, pitch, yaw, current_hz, rate_hz):
    """Sine and chirp frequencies: refused above the current loop's Nyquist frequency (the
    plant is stepped at that rate and would see an alias, 20000.5 Hz acting as 0.5 Hz);
    a warning above the rate loop's, whose samples see them aliased."""
    signals = {f"base.{c}_deg_s": getattr(base, c) for c in "pqr"}
    for name, axis in (("pitch", pitch), ("yaw", yaw)):
        signals.update({f"{name}.reference_deg_s": axis.reference, f"{name}.load_torque":
                        axis.load, f"{name}.prescribed_rate_deg_s": axis.prescribed_rate})
    for name, sig in signals.items():
        terms = [("sines.{}.freq_hz", sig.sine_freq), ("chirps.{}.f0_hz", sig.chirp_f0),
                 ("chirps.{}.f1_hz", sig.chirp_f1)]  # fmt: skip
        for key, freqs in terms:
            freqs = np.asarray(freqs)
            for i in range(freqs.shape[-1]):
                f = float(np.max(freqs[..., i]))
                where = f"{name}.{key.format(i)}"
                if f > current_hz / 2:
                    raise ConfigError(
                        source, where, f"a frequency up to the current loop's Nyquist "
                        f"frequency, {current_hz / 2:g} Hz (sim.current_loop_hz / 2)", f,
                    )  # fmt: skip
                if f > rate_hz / 2:
                    warnings.warn(
                        f"{source}: key '{where}': {f:g} Hz is above the rate loop's Nyquist "
                        f"frequency ({rate_hz / 2:g} Hz): its samples see an alias; accepted "
                        "as given", stacklevel=3,
                    )  # fmt: skip


# Tables and lists inside one another: a real config nests five levels; thousands would
# overflow Python's stack in the parser or in `merge`.
MAX_DEPTH = 64


def read_toml(path) -> dict:
    """Parse a TOML file; a missing file, bad TOML or one nested past `MAX_DEPTH` is a
    `ConfigError` naming it."""
    path = Path(path)
    deep = f"TOML nested at most {MAX_DEPTH} tables or lists deep"
    try:
        with open(path, "rb") as f:
            table = tomllib.load(f)
    except RecursionError:
        raise ConfigError(path, "<file>", deep) from None
    except FileNotFoundError:
        raise ConfigError(path, "<file>", "an existing TOML file") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(path, "<file>", f"valid TOML ({e})") from None
    except (UnicodeDecodeError, IsADirectoryError) as e:
        raise ConfigError(path, "<file>", f"a readable TOML file ({e})") from None
    check_depth(table, path)
    return table


def check_depth(table, source):
    """A table nested past `MAX_DEPTH` (from a file or from Python) is a `ConfigError`:
    copying or printing it would overflow the stack."""
    key = too_deep(table)
    if key is not None:
        raise ConfigError(source, key, f"TOML nested at most {MAX_DEPTH} tables or lists deep")


def too_deep(value, limit=MAX_DEPTH):
    """The dotted key of the first value nested past ``limit`` levels, else None (walked
    without recursion: the point is a value too deep for it)."""
    stack = [(value, 0, "")] if isinstance(value, (dict, list)) else []
    while stack:
        node, depth, key = stack.pop()
        if depth > limit:
            return key if len(key) <= 60 else key[:60] + "..."
        items = node.items() if isinstance(node, dict) else enumerate(node)
        for k, v in items:
            if isinstance(v, (dict, list)):
                stack.append((v, depth + 1, f"{key}.{k}" if key else str(k)))
    return None


def split_key(key, source="<overrides>", where=None) -> list:
    """``"pitch.load_torque.sines.0.amp"`` -> ``["pitch", "load_torque", "sines", 0, "amp"]``.

    The one key syntax of scenario overrides, ``--set``, sweep specs and tuning jobs:
    names joined by dots, a whole number picking an item of a list (no brackets, so a key
    needs no quoting in a shell)."""
    where = key if where is None else where
    example = "a dotted config key such as 'pitch.load_torque.sines.0.amp'"
    if not isinstance(key, str) or not key:
        raise ConfigError(source, where, example, key)
    parts = []
    for part in key.split("."):
        if part.isdigit() and parts:
            parts.append(int(part))
        elif _NAME.match(part):
            parts.append(part)
        else:
            dotted = re.sub(r"\[(\d+)\]", r".\1", key)
            hint = f" (list items by number: '{dotted}')" if dotted != key else ""
            raise ConfigError(source, where, example + hint, key)
    return parts


def set_key(table: dict, key: str, value, source="<overrides>", where=None, merge_tables=False):
    """Set ``key`` (see `split_key`) in ``table`` in place. Missing tables are created (the
    loader then rejects names it does not know); a list item must exist. With
    ``merge_tables``, a table value is merged into a table already there."""
    where = key if where is None else where
    parts = split_key(key, source, where)
    node, path = table, ""
    for depth, part in enumerate(parts):
        last = depth == len(parts) - 1
        if isinstance(node, list):
            if not isinstance(part, int) or part >= len(node):
                raise ConfigError(
                    source, where,
                    f"a key of the config: '{path}' is a list of {len(node)} entries, so "
                    f"index {part} in '{key}' does not exist",
                    key,
                )  # fmt: skip
        elif not isinstance(node, dict) or isinstance(part, int):
            kind = "a table" if isinstance(node, dict) else "not a table"
            raise ConfigError(
                source, where, f"a key of the config: '{path}' is {kind}, not a list", key
            )
        elif not last and part not in node:
            node[part] = {}
        if last:
            if merge_tables and isinstance(value, dict):
                old = node[part] if isinstance(node, list) or part in node else None
                if not isinstance(old, dict):
                    node[part] = old = {}
                for k, v in value.items():
                    set_key(old, k, v, source, f"{where}.{k}", merge_tables=True)
            else:
                node[part] = value
        else:
            node = node[part]
        path += ("." if path else "") + str(part)


def merge(table: dict, overrides: dict, source="<overrides>") -> dict:
    """Deep-merge ``overrides`` (nested tables or dotted keys, see `split_key`) into a copy
    of ``table``.

    Neither input is modified, nor shares a list or table with the result."""
    check_depth(table, source)
    check_depth(overrides, source)
    out = copy.deepcopy(table)
    for key, value in overrides.items():
        set_key(out, key, copy.deepcopy(value), source, merge_tables=True)
    return out


def load_config(path, overrides: dict | None = None) -> Params:
    """Load a scenario config (TOML) into `Params`, validated.

    Args:
        path: the TOML file.
        overrides: values replacing the file's, as nested tables or dotted keys
            (``{"noise.gyro_std_deg_s": 0.0, "pitch.controller": "pid"}``).
    """
    table = read_toml(path)
    if overrides:
        table = merge(table, overrides, source=path)
    return params_from_dict(table, source=path)
