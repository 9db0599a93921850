"""The benchmark suite's verdicts (benchmarks/run_all.py), on made-up results: no timing."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from benchmarks import run_all  # noqa: E402


def _rec(scenario, speed, batch=4096, dtype="float64"):
    return dict(scenario=scenario, dtype=dtype, batch=batch, variant_steps_per_s=speed,
                compile_s=1.0, setting="jaxlos")  # fmt: skip


def _verdicts(case2, again, two_axis, numpy):
    results = dict(
        throughput=[_rec("case2", case2), _rec(run_all.REPEAT, again), _rec("two_axis", two_axis)],
        baselines=dict(
            records=[dict(implementation="numpy", batch=4096, variant_steps_per_s=numpy)]
        ),  # fmt: skip
    )
    return {line.split(":")[0]: line for line in run_all.targets(results)}


def test_case2_is_measured_twice_and_the_ratios_are_strict():
    """A slow first Case 2 run does not make the 2-DOF ratio look met (the faster of the
    two runs is the reference), and the numpy ratio is met only if both runs meet it."""
    v = _verdicts(case2=2.0e7, again=3.6e7, two_axis=1.4e7, numpy=1.5e6)
    within = next(line for key, line in v.items() if "two_axis" in key)
    assert "2.57x slower" in within and within.endswith("NOT met")
    numpy = next(line for key, line in v.items() if "numpy" in key)
    assert "13.3x and 24.0x" in numpy and numpy.endswith("NOT met")
    both = _verdicts(case2=3.2e7, again=3.6e7, two_axis=2.0e7, numpy=1.5e6)
    assert next(line for key, line in both.items() if "numpy" in key).endswith("-> met")
    assert next(line for key, line in both.items() if "two_axis" in key).endswith("-> met")
    heads = [line for key, line in v.items() if "B=4096:" in line and "case2" in key]
    assert len(heads) == 2 and all(line.endswith("NOT met") for line in heads)
