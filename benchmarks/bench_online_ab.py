"""One-state filter latency (and batch time) of this checkout against another commit, measured side by side in one run.

Run: ``python benchmarks/bench_online_ab.py --against f506c77`` (any commit of this repository).

The other commit is checked out into a temporary git worktree. Both trees are then measured in fresh
subprocesses, alternately, ``--rounds`` times each. The measurement is the median of ``--calls`` one-state
calls of the shipped switch and QP filters (δ = ``--level``) at the first P_0 state whose task action is kept
and at the first where the filter intervenes (for the QP filter also the first whose projected action is
accepted), and the median of 3 calls on a batch of 4000 P_0 states. The table gives, per case, the median over rounds of each
tree's median, and the ratio this/other. Alternating the trees spreads the machine's noise over both.

``--clock cpu`` times each call by the process's CPU time (``time.process_time``) instead of the wall clock: on a
machine shared with other work (every measurement is one-threaded), wall-clock medians of the same tree can
differ by 1.5× between rounds, CPU time much less.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

MEASURE = r"""
import json, statistics, sys, time
import numpy as np, torch
import toolbox.scenarios as scenarios
from toolbox.filters import QPFilter, SwitchFilter
torch.set_num_threads(1)
level, calls = float(sys.argv[1]), int(sys.argv[2])
clock = time.process_time if sys.argv[3] == "cpu" else time.perf_counter
sc = scenarios.get("vehicle_pedestrian")
states = sc.sample_initial_states(200, np.random.default_rng(0)).states
task = sc.task_policy(states)
result = {}
for name, cls in (("switch", SwitchFilter), ("QP exact", QPFilter)):
    f = cls(sc, sc.value, sc.fallback, level=level)
    out = f(states, task)
    cases = [("task kept", int((out.status == 0).nonzero()[0][0])),
             ("intervenes", int((out.status != 0).nonzero()[0][0]))]
    if bool((out.status == 2).any()):  # FilterStatus.PROJECTED: the QP's action passed the true check
        cases.append(("projected", int((out.status == 2).nonzero()[0][0])))
    for case, i in cases:
        z, u = states[i], task[i]
        for _ in range(20):
            f(z, u)
        times = []
        for _ in range(calls):
            start = clock()
            f(z, u)
            times.append(clock() - start)
        result[f"{name}, {case}"] = statistics.median(times) * 1e3
    big = sc.sample_initial_states(4000, np.random.default_rng(1)).states
    big_task = sc.task_policy(big)
    f(big, big_task)
    times = []
    for _ in range(3):
        start = clock()
        f(big, big_task)
        times.append(clock() - start)
    result[f"{name}, batch of 4000"] = statistics.median(times) * 1e3
print(json.dumps(result))
"""


def measure(tree: Path, level: float, calls: int, clock: str) -> dict:
    env_python = sys.executable
    out = subprocess.run([env_python, "-c", MEASURE, str(level), str(calls), clock], cwd=tree, capture_output=True,
                         text=True, check=True, env={"PYTHONPATH": str(tree), "PATH": "/usr/bin:/bin"})
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--against", required=True, help="the commit to compare with (e.g. a tag or hash)")
    parser.add_argument("--rounds", type=int, default=3, help="alternating measurements per tree")
    parser.add_argument("--calls", type=int, default=300, help="one-state calls per measurement")
    parser.add_argument("--level", type=float, default=0.5992, help="δ (default: bench_filters.py's median)")
    parser.add_argument("--clock", choices=("wall", "cpu"), default="wall",
                        help="time calls by the wall clock or by the process's CPU time")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        other = Path(tmp) / "other"
        subprocess.run(["git", "worktree", "add", "--detach", str(other), args.against], cwd=ROOT, check=True,
                       capture_output=True)
        try:
            runs: dict[str, list[dict]] = {"this": [], "other": []}
            for _ in range(args.rounds):
                runs["this"].append(measure(ROOT, args.level, args.calls, args.clock))
                runs["other"].append(measure(other, args.level, args.calls, args.clock))
        finally:
            subprocess.run(["git", "worktree", "remove", "--force", str(other)], cwd=ROOT, check=False,
                           capture_output=True)
    print(f"one-state latency ({args.clock} clock), median of {args.calls} calls, median over {args.rounds} alternating "
          f"rounds (this checkout vs {args.against})")
    print(f"  {'case':24s} {'this':>10s} {'other':>10s} {'this/other':>11s}")
    for case in runs["this"][0]:
        this = statistics.median(r[case] for r in runs["this"])
        other_ms = statistics.median(r[case] for r in runs["other"])
        print(f"  {case:24s} {this:8.3f} ms {other_ms:8.3f} ms {this / other_ms:10.2f}×")


if __name__ == "__main__":
    main()
