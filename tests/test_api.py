"""The public API: what `jaxlos.__all__` promises, that the README's Python uses only it,
and that the plumbing shared by jaxlos' commands stays in `jaxlos.internal`."""

import re
from pathlib import Path

import jaxlos
import jaxlos.internal

README = Path(__file__).resolve().parent.parent / "README.md"

PUBLIC = {
    # configs and parameters
    "ConfigError", "load_config", "load_batch", "params_from_dict", "read_toml", "merge",
    "find_config", "shipped_configs", "Params", "Smoothing", "Motor", "Signal", "SITES",
    "batch", "cast", "with_values",
    # simulation
    "simulate", "simulate_batch", "map_variants", "sensitivity", "step", "make_step", "step_inputs",
    "init_state", "init_metrics", "update_metrics", "finalize_metrics", "LoopState",
    "SimResult", "StepInputs", "StepOutputs", "METRICS", "SITE_METRICS",
    # physics and numerics
    "joint_accelerations", "kinetic_energy", "pitch_acceleration", "sign", "spow",
    # speed
    "use_fast_cpu", "SlowSettingsWarning",
    # subpackages
    "controllers", "sweep",
}  # fmt: skip
# Subpackages a user imports by name (``from jaxlos import tuning``): not star-exported.
SUBPACKAGES = {"tuning", "freqresp", "sweep", "controllers", "configs"}
PLUMBING = {
    "atomic_write", "write_json", "write_npz", "claim_out_dir", "check_size", "split_chunks",
    "plan_chunks", "chunk_size", "Group", "STRUCTURAL_KEYS", "set_key", "split_key",
    "ConfigReader", "group_by_structure", "parse_draw", "Draw", "draw_values", "spread",
    "MAX_VARIANTS", "MAX_VARIANT_STEPS", "SizeError", "Chunk",
}  # fmt: skip


def test_all_is_the_public_api_and_every_name_exists():
    assert len(jaxlos.__all__) == len(set(jaxlos.__all__))  # no name twice
    assert set(jaxlos.__all__) == PUBLIC
    missing = [n for n in jaxlos.__all__ if not hasattr(jaxlos, n)]
    assert not missing, missing


def test_plumbing_is_in_internal_not_at_the_top():
    at_top = sorted(n for n in PLUMBING if hasattr(jaxlos, n))
    assert not at_top, at_top
    missing = sorted(n for n in PLUMBING if not hasattr(jaxlos.internal, n))
    assert not missing, missing
    assert not hasattr(jaxlos, "gimbal_rates")  # used by nobody outside the gimbal model
    # Every other name at the top is a module (jaxlos' own, or a submodule once imported),
    # private, or the version.
    extra = sorted(
        n for n in vars(jaxlos)
        if not n.startswith("_") and n not in PUBLIC and n not in SUBPACKAGES
        and n not in {"internal", "cli", "commands"}
        and type(getattr(jaxlos, n)).__name__ != "module"
    )  # fmt: skip
    assert not extra, extra


def _python_blocks(text: str) -> list:
    return re.findall(r"```python\n(.*?)```", text, flags=re.S)


def test_the_readme_python_uses_only_public_names():
    blocks = _python_blocks(README.read_text())
    assert blocks, "the README has a Python section"
    used = {m for b in blocks for m in re.findall(r"(?<![\w.])jaxlos\.([A-Za-z_]\w*)", b)}
    imported = {
        n.strip().split(" as ")[0]
        for b in blocks for line in re.findall(r"from jaxlos import ([^\n]+)", b)
        for n in line.split(",")
    }  # fmt: skip
    assert used, "the README's Python calls jaxlos"
    outside = sorted((used | imported) - PUBLIC - SUBPACKAGES)
    assert not outside, outside
