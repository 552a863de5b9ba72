#!/usr/bin/env python3
"""Paired lockstep benchmark of two source trees: before/after in one run.

    git worktree add /tmp/before 445ffdc && git worktree add /tmp/after HEAD
    python tools/bench_paired.py /tmp/before /tmp/after [--rounds 9]

Each round starts one process per tree (their order alternating), each with the tree first on
``PYTHONPATH``: one warm-up run, then ``run_closed_loop`` on the tree's ``tools/bench.py``
``LOCKSTEP_SPEC`` and that file's stage loop (``_stage_run('tcc-lockstep')``) twice each.  Prints the
medians per tree and the median of the per-round ratios after/before: on these machines the load drifts
within minutes, and a ratio of two runs taken seconds apart is what survives it.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

CHILD = """
import json, statistics, sys, time
sys.path.insert(0, sys.argv[1] + "/tools")
import bench
from tcc_tools.runner import RunSpec, run_closed_loop
spec = RunSpec(**bench.LOCKSTEP_SPEC)
run_closed_loop(spec)
rtf, cpu, stages = [], [], []
for _ in range(2):
    c0 = time.process_time()
    m = run_closed_loop(spec).metrics
    cpu.append(m["duration_s"] / (time.process_time() - c0))
    rtf.append(m["realtime_factor"])
    stages.append(bench._stage_run("tcc-lockstep"))
out = {"realtime factor": statistics.median(rtf), "realtime factor (CPU)": statistics.median(cpu)}
out.update({"stage " + k: statistics.median(s[k] for s in stages) for k in stages[0]})
print(json.dumps(out))
"""


def measure(tree: Path) -> dict[str, float]:
    env = {**os.environ, "PYTHONPATH": str(tree)}
    done = subprocess.run(
        [sys.executable, "-c", CHILD, str(tree)], env=env, cwd=tree, capture_output=True, text=True, check=False
    )
    if done.returncode != 0:
        raise SystemExit(f"bench_paired: error: the run in {tree} failed: {done.stderr.strip().splitlines()[-1:]}")
    return dict(json.loads(done.stdout.strip().splitlines()[-1]))


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("before", type=Path, help="source tree of the reference (e.g. a git worktree)")
    p.add_argument("after", type=Path, help="source tree to compare with it")
    p.add_argument("--rounds", type=int, default=9)
    args = p.parse_args()
    if args.rounds < 1:
        p.exit(2, f"bench_paired: error: --rounds must be at least 1, got {args.rounds}\n")
    for tree in (args.before, args.after):
        if not (tree / "tools" / "bench.py").is_file():
            p.exit(2, f"bench_paired: error: {tree} is not a tcc-hil source tree (no tools/bench.py)\n")
    runs: dict[Path, list[dict[str, float]]] = {args.before: [], args.after: []}
    for r in range(args.rounds):
        for tree in (args.before, args.after) if r % 2 == 0 else (args.after, args.before):
            runs[tree].append(measure(tree))
    print(f"{'':28}{'before':>12}{'after':>12}{'after/before':>14}   (medians; ratio: of the {args.rounds} pairs)")
    for key in runs[args.before][0]:
        a = [x[key] for x in runs[args.before]]
        b = [x[key] for x in runs[args.after]]
        ratio = statistics.median(y / x for x, y in zip(a, b, strict=True))
        print(f"{key:28}{statistics.median(a):12.2f}{statistics.median(b):12.2f}{ratio:14.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
