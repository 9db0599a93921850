"""The tiny tuning job the tuning tests share (0.03 s of Case 2, three variants)."""

import copy

import jax
import tomli_w

DTYPE = "float64" if jax.config.jax_enable_x64 else "float32"

# Case 2 at a 5 deg/s reference (no saturated transient: every gain matters), noise-free.
JOB = {
    "name": "tiny",
    "tune": {"dtype": DTYPE, "compare": ["pid"]},
    "gains": {"k1": {"lower": 2.0, "upper": 2000.0}, "L": {"lower": 0.5, "upper": 2000.0}},
    "objective": {"terms": {"rms_error_deg_s": 1.0, "chattering": 0.1},
                  "aggregate": "cvar", "cvar_level": 0.5},
    "smoothing": {"factor": [1.0, 0.3]},
    "gradient": {"window": 0},
    "optimizer": {"steps": 4, "checkpoint_every": 2, "eval_every": 2},
    "cmaes": {"population": 4, "generations": 4, "checkpoint_every": 2},
    "train": {"variants": 3, "horizon": 0.03, "steady_start": 0.01},
    "heldout": {"variants": 3, "horizon": 0.03, "steady_start": 0.01},
    "scenario": [{
        "config": "case2.toml",
        "overrides": {"noise.gyro_std_deg_s": 0.0, "pitch.reference_deg_s.const": 5.0},
        "train": {"pitch.load_torque.sines.0.amp": [0.2, 0.5], "plant.inertia_scale": [0.9, 1.1]},
    }],
}  # fmt: skip


def write_job(path, **changes):
    """The tiny job with top-level tables updated (``gains={...}`` replaces the table)."""
    table = copy.deepcopy(JOB)
    for key, value in changes.items():
        if isinstance(value, dict) and isinstance(table.get(key), dict) and key != "gains":
            table[key] = {**table[key], **value}
        else:
            table[key] = value
    path.write_text(tomli_w.dumps(table))
    return path


class Interrupt(Exception):
    """Raised by `stop_after`'s hook: a run killed after a checkpoint."""


def stop_after(n):
    """An ``on_step`` hook that interrupts a run after step ``n``."""

    def hook(step):
        if step == n:
            raise Interrupt

    return hook
