"""What each hardware effect costs when it is on (docs/model.md, section 12): Case 2 with
one effect's table from configs/hardware.toml added, against Case 2 as shipped, in one
process, timed alternately (the machine's slow and fast phases fall on both); the figure
is the median of the paired time ratios.

    python benchmarks/hardware_cost.py [--dtype float64] [--batch 4096] [--rounds 10]
"""

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
EFFECTS = ("friction", "resonance", "gyro", "current_sensor")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--dtype", default="float64", choices=("float64", "float32"))
    ap.add_argument("--batch", type=int, default=4096)
    ap.add_argument("--rounds", type=int, default=10)
    ap.add_argument("--effects", default=",".join(EFFECTS + ("all",)))
    args = ap.parse_args(argv)

    sys.path.insert(0, str(ROOT))
    import jaxlos

    jaxlos.use_fast_cpu()
    import jax
    import jax.numpy as jnp
    import numpy as np

    jax.config.update("jax_enable_x64", args.dtype == "float64")
    hardware = jaxlos.read_toml(ROOT / "configs" / "hardware.toml")["pitch"]
    base = jaxlos.read_toml(ROOT / "configs" / "case2.toml")
    n_rate = max(32, int(round(4e6 / (2 * args.batch) / 32)) * 32)
    horizon = n_rate / 10000
    variants = {"off": {}}
    for e in args.effects.split(","):
        tables = EFFECTS if e == "all" else (e,)
        variants[e] = {f"pitch.{t}": hardware[t] for t in tables}
    calls = {}
    for name, over in variants.items():
        over = {**over, "sim.horizon": horizon, "metrics.steady_start": horizon / 2}
        table = jaxlos.merge(base, over)
        params = jaxlos.cast(jaxlos.params_from_dict(table, name), jnp.dtype(args.dtype))
        batch = jax.tree_util.tree_map(jnp.asarray, jaxlos.batch(params, args.batch))
        t0 = time.perf_counter()
        compiled = jaxlos.simulate_batch.lower(batch).compile()
        compile_s = time.perf_counter() - t0
        jax.block_until_ready(compiled(batch))
        calls[name] = (compiled, batch, params.sim.n_rate * params.sim.n_current * args.batch,
                       compile_s)  # fmt: skip
    seconds = {name: [] for name in calls}
    for _ in range(args.rounds):
        for name, (compiled, batch, _, _) in calls.items():
            t0 = time.perf_counter()
            jax.block_until_ready(compiled(batch))
            seconds[name].append(time.perf_counter() - t0)
    off = np.asarray(seconds["off"])
    print(f"Case 2, {args.dtype}, B={args.batch}, {args.rounds} rounds")
    print("| effect on | variant-steps/s | cost vs off (median paired) | compile s |")
    print("|---|---|---|---|")
    for name, (_, _, steps, compile_s) in calls.items():
        t = np.asarray(seconds[name])
        cost = 100 * (np.median(t / off) - 1)
        print(f"| {name} | {steps / np.median(t):.3g} | {cost:+.0f}% | {compile_s:.1f} |")


if __name__ == "__main__":
    main()
