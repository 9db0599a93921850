"""The benchmark suite's verdicts (benchmarks/run_all.py), on made-up results: no timing."""

import sys
from pathlib import Path

sys.path.append(str(Path(__file__).resolve().parent.parent))  # after the installed jaxlos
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


def test_user_process_rows_are_planned_and_tabled():
    """The three "user's own process" tasks (defaults, use_fast_cpu(), the command's
    process) are planned, `--only` can pick them by label, and their records table."""
    labels = [t[0] for t in run_all.plan(quick=True, full=False) if "own process" in t[0]]
    assert [label.split("float64 ")[-1] for label in labels] == [
        "(default)", "(use_fast_cpu())", "(jaxlos)"
    ]  # fmt: skip
    rec = dict(setting="use_fast_cpu()", scenario="case2 user scan, map_variants", devices=2,
               variant_steps_per_s=5e7, paired_ratio_to_simulate_batch=0.97, compile_s=3.0,
               max_rel_diff_rms_to_simulate_batch=0.0)  # fmt: skip
    lines = run_all.user_process_table([rec])
    assert "| use_fast_cpu() | user scan, map_variants | 2 | 5.00e+07 | 0.97 | 3.0 |" in lines
    assert run_all.user_process_table([]) == []
