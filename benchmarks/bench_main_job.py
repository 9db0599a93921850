"""The main job's whole time, two source trees side by side: `jaxlos tune` on each tree's
own default job, from an empty compilation cache, in alternating rounds (the 2-core
machines' speed moves by tens of percent from one minute to the next), then once more
reading the cache of the last run.

    python benchmarks/bench_main_job.py OLD_TREE [NEW_TREE] [--rounds 2] [--out runs/bench_main]

A tree is a checkout's root (``git worktree add /tmp/old COMMIT``; NEW_TREE defaults to
this one), run from its own source with this environment's Python and packages. Prints
each run's seconds (the process, and the job's own "whole job" line) and its held-out
result.
"""

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

# Each tree runs its own source: its jaxlos first on the path, and its top-level tuning/
# folder as the `tune` command (installed, it is jaxlos.tuning; older trees named it so).
RUN = """
import sys
sys.path.insert(0, {tree!r})
from importlib.metadata import EntryPoint
import jaxlos.cli as cli
tune = [EntryPoint(name="tune", value="tuning.cli:register", group="jaxlos.commands")]
cli.entry_points = lambda group: tune
sys.exit(cli.main(["tune", {job!r}, "--out", {out!r}, "--overwrite", "--no-progress"]))
"""


def run(tree: Path, out: Path, cache: Path) -> tuple:
    job = str(tree / "configs" / "tune_default.toml")
    code = RUN.format(tree=str(tree), job=job, out=str(out))
    env = dict(os.environ, JAXLOS_CACHE_DIR=str(cache))
    t0 = time.perf_counter()
    done = subprocess.run([sys.executable, "-c", code], cwd=tree, env=env, capture_output=True,
                          text=True)  # fmt: skip
    seconds = time.perf_counter() - t0
    if done.returncode:
        raise SystemExit(f"{tree}: jaxlos tune failed:\n{done.stdout[-2000:]}{done.stderr[-2000:]}")
    whole = re.search(r"whole job ([\d.]+) s", done.stdout)
    result = re.search(r"held-out objective .*?initial (\S+) -> tuned (\S+)", done.stdout)
    return seconds, float(whole.group(1)) if whole else None, result.groups() if result else None


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("old", type=Path)
    ap.add_argument("new", type=Path, nargs="?", default=ROOT)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--out", type=Path, default=ROOT / "runs" / "bench_main")
    args = ap.parse_args(argv)
    trees = {"old": args.old.resolve(), "new": args.new.resolve()}
    cache = Path(tempfile.mkdtemp())
    rows = []
    for r in range(args.rounds):
        for name, tree in trees.items():
            shutil.rmtree(cache, ignore_errors=True)
            cache.mkdir()
            rows.append((name, f"round {r + 1}, empty cache", *run(tree, args.out / name, cache)))
            print(*rows[-1], flush=True)
    rows.append(("new", "again, its cache", *run(trees["new"], args.out / "new", cache)))
    print(*rows[-1], flush=True)
    shutil.rmtree(cache, ignore_errors=True)
    print("\n| tree | run | process s | whole job s | held-out initial -> tuned |")
    print("|---|---|---|---|---|")
    for name, what, seconds, whole, result in rows:
        res = " -> ".join(result) if result else ""
        print(f"| {name} | {what} | {seconds:.1f} | {whole} | {res} |")


if __name__ == "__main__":
    main()
