"""Measured logs of one axis: the format (docs/logs.md), its writer and its checked reader.

A log is a table of columns sampled at uniform times ``t`` (s): CSV with a header row
(an optional ``# axis = pitch`` comment line first), or NPZ with the same names and an
``axis`` string. Every problem is a `ConfigError` naming the file and the column, raised
before anything compiles.
"""

import io
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .._config import ConfigError
from .._io import atomic_write, write_npz

DEG = 180.0 / math.pi
AXIS_COLUMNS = ("rate_ref_deg_s", "gyro_deg_s", "iq_a", "id_a", "iq_cmd_a", "uq_v", "ud_v")
BASE_COLUMNS = ("base_p_deg_s", "base_q_deg_s", "base_r_deg_s")
COLUMNS = ("t", *AXIS_COLUMNS, *BASE_COLUMNS)
AXES = ("pitch", "yaw")
# A deg/s column whose RMS is 57.3 times off its reference's, within this factor either
# way, was written in rad/s (or twice converted): refused.
UNIT_BAND = 3.0


@dataclass(frozen=True)
class Log:
    """A checked log: ``columns`` name -> float64 array (log units), ``dt`` its spacing."""

    source: str
    axis: str
    columns: dict
    dt: float

    @property
    def t(self):
        return self.columns["t"]

    def __len__(self):
        return len(self.columns["t"])


def log_columns(traces: dict, k: int, base_deg_s: np.ndarray, every: int = 1) -> dict:
    """The log's columns from a run's traces (`StepOutputs` fields as arrays, axis ``k``)
    and the base rates ``(n, 3)`` in deg/s at the same samples, every ``every``-th kept."""
    cols = {
        "t": traces["time"],
        "rate_ref_deg_s": traces["rate_ref"][:, k] * DEG,
        "gyro_deg_s": traces["rate_meas"][:, k] * DEG,
        # what the drive's current sensor reported, as a real log holds it
        "iq_a": traces["i_q_meas"][:, k],
        "id_a": traces["i_d_meas"][:, k],
        "iq_cmd_a": traces["iq_cmd"][:, k],
        # the voltage of the sample's first current-loop period (all of it when the
        # current loop runs at the rate loop's rate)
        "uq_v": traces["u_q"][:, k],
        "ud_v": traces["u_d"][:, k],
    }
    cols.update({c: base_deg_s[:, j] for j, c in enumerate(BASE_COLUMNS)})
    return {name: np.asarray(v, dtype=np.float64)[::every] for name, v in cols.items()}


def write_log(path, columns: dict, axis: str):
    """Write ``columns`` as CSV (``.csv``) or NPZ (``.npz``), atomically."""
    path = Path(path)
    if path.suffix == ".npz":
        write_npz(path, axis=np.asarray(axis), **columns)
        return
    names = list(columns)
    table = np.column_stack([columns[n] for n in names])
    buf = io.StringIO()
    buf.write(f"# axis = {axis}\n")
    np.savetxt(buf, table, delimiter=",", header=",".join(names), comments="", fmt="%.12g")
    atomic_write(path, buf.getvalue())


def check_log_path(path, source="--log"):
    if Path(path).suffix not in (".csv", ".npz"):
        raise ConfigError(source, str(path), "a log file name ending in .csv or .npz")


def read_log(path, axis: str | None = None) -> Log:
    """Read and check a log file (format, times, finiteness); ``axis`` overrides the file's.

    Raises `ConfigError` naming the file and the column."""
    path = Path(path)
    check_log_path(path, path)
    if not path.is_file():
        raise ConfigError(path, "<file>", "an existing log file (.csv or .npz)")
    if path.suffix == ".npz":
        columns, file_axis = _read_npz(path)
    else:
        columns, file_axis = _read_csv(path)
    if axis is not None and file_axis is not None and axis != file_axis:
        raise ConfigError(path, "axis", f"the axis --axis names ({axis!r})", file_axis)
    axis = axis or file_axis
    if axis is None:
        raise ConfigError(path, "axis", "the axis named in the file ('# axis = pitch' as the "
                          "CSV's first line, an 'axis' entry in an NPZ) or by --axis")  # fmt: skip
    if axis not in AXES:
        raise ConfigError(path, "axis", "pitch or yaw", axis)
    unknown = [c for c in columns if c not in COLUMNS]
    if unknown:
        raise ConfigError(path, unknown[0], "a log column: " + ", ".join(COLUMNS))
    if "t" not in columns:
        raise ConfigError(path, "t", "a column 't' (time in s, uniform)")
    n = len(columns["t"])
    for name, v in columns.items():
        if v.shape != (n,):
            raise ConfigError(path, name, f"one value per row ({n} rows)", f"shape {v.shape}")
        bad = np.flatnonzero(~np.isfinite(v))
        if bad.size:
            raise ConfigError(
                path, name, "finite numbers (no NaN or inf)", f"{v[bad[0]]} in row {bad[0]}"
            )
    if n < 3:
        raise ConfigError(path, "t", "at least 3 samples", n)
    d = np.diff(columns["t"])
    if np.any(d <= 0):
        i = int(np.flatnonzero(d <= 0)[0])
        raise ConfigError(
            path, "t", "increasing times (s)",
            f"t[{i}] = {columns['t'][i]:.9g} then t[{i + 1}] = {columns['t'][i + 1]:.9g}",
        )  # fmt: skip
    dt = float(np.median(d))
    off = np.abs(d - dt)
    # Uniform to a thousandth of the spacing (a CSV of 12 significant digits keeps that).
    if np.any(off > 1e-3 * dt):
        i = int(np.argmax(off))
        raise ConfigError(
            path, "t", f"uniform times (spacing {dt:.6g} s)",
            f"t[{i + 1}] - t[{i}] = {d[i]:.6g} s",
        )  # fmt: skip
    return Log(str(path), axis, columns, dt)


def _read_csv(path):
    text = path.read_text()
    axis, lines = None, text.splitlines()
    body = []
    for line in lines:
        s = line.strip()
        if s.startswith("#"):
            key, sep, value = s.lstrip("#").partition("=")
            if sep and key.strip() == "axis":
                axis = value.strip()
            continue
        if s:
            body.append(s)
    if not body:
        raise ConfigError(path, "<header>", "a header row of column names")
    names = [c.strip() for c in body[0].split(",")]
    if len(set(names)) != len(names):
        dup = next(c for c in names if names.count(c) > 1)
        raise ConfigError(path, dup, "each column once in the header")
    rows = []
    for i, line in enumerate(body[1:]):
        cells = line.split(",")
        if len(cells) != len(names):
            raise ConfigError(path, "<row>", f"{len(names)} values per row", f"{len(cells)} in "
                              f"data row {i}")  # fmt: skip
        rows.append(cells)
    columns = {}
    for j, name in enumerate(names):
        try:
            columns[name] = np.array([float(r[j]) for r in rows], dtype=np.float64)
        except ValueError:
            bad = next(r[j] for r in rows if not _is_float(r[j]))
            raise ConfigError(path, name, "numbers", bad) from None
    return columns, axis


def _is_float(s):
    try:
        float(s)
    except ValueError:
        return False
    return True


def _read_npz(path):
    try:
        data = np.load(path, allow_pickle=False)
    except (ValueError, OSError) as e:
        raise ConfigError(path, "<file>", f"a readable .npz file ({e})") from None
    with data:
        axis = str(data["axis"]) if "axis" in data.files else None
        columns = {}
        for name in data.files:
            if name == "axis":
                continue
            v = data[name]
            if v.dtype.kind not in "iuf":
                raise ConfigError(path, name, "numbers", f"dtype {v.dtype}")
            columns[name] = np.asarray(v, dtype=np.float64)
    return columns, axis


def check_against(log: Log, rate_period: float, required, references: dict) -> int:
    """Check ``log`` against the scenario it is fitted to: its spacing a whole multiple of
    the rate-loop period (returned), the ``required`` columns present, and the deg/s
    columns in deg/s. ``references``: column -> what it should resemble (an array over
    the log's samples in deg/s, or the name of another column).

    The unit rule: where a column and its reference both move (RMS above 1e-9), an RMS
    ratio within a factor `UNIT_BAND` of 180/pi (or pi/180) says rad/s in a deg/s
    column, and the log is refused. A genuine deg/s log of the scenario stays far from
    that: the gyro tracks its reference, the base rates follow the scenario's."""
    src = log.source
    ratio = log.dt / rate_period
    if ratio < 1 - 1e-6 or abs(ratio - round(ratio)) > 1e-6 * ratio:
        raise ConfigError(
            src, "t",
            f"samples at the config's rate loop ({1 / rate_period:g} Hz) or a whole fraction "
            f"of it (spacing {rate_period:g} s times an integer)",
            f"spacing {log.dt:.6g} s ({1 / log.dt:.6g} Hz)",
        )  # fmt: skip
    for name in required:
        if name not in log.columns:
            raise ConfigError(src, name, f"a column '{name}' (required by the fit)")
    for name, ref in references.items():
        if name not in log.columns:
            continue
        ref = log.columns.get(ref) if isinstance(ref, str) else ref
        if ref is None:
            continue
        a, b = _rms(log.columns[name]), _rms(ref)
        if a < 1e-9 or b < 1e-9:
            continue
        for factor, unit in ((1 / DEG, "rad/s"), (DEG, "deg/s converted twice (x 57.3)")):
            if factor / UNIT_BAND < a / b < factor * UNIT_BAND:
                raise ConfigError(
                    src, name,
                    f"deg/s (its RMS is {a / b:.4g} x that of what it should follow: "
                    f"looks like {unit})",
                )  # fmt: skip
    return int(round(ratio))


def _rms(x):
    return float(np.sqrt(np.mean(np.square(x))))
