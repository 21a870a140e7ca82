"""Bellman targets per second of value iteration, before and after issue 9's speed-ups, side by side.

Run: ``python benchmarks/bench_value_iteration.py`` (add ``--states 512 --rollouts 8`` for a quick run).

Two measurements on the shipped V (as the target network), each mode alternated with the others in this one
run so that they share the machine's load; the median of ``--repeats`` is reported:

1. **targets on a batch** (``bellman_targets`` on P_0 states): the whole feature map per (ego, opponent) pair
   ("before") against the features that read only the opponent/belief part evaluated once per opponent
   candidate ("separable");
2. **collected rollouts** (``collect_rollouts``, the on-policy data of each iteration, which steps only the
   live rows): the whole feature map per pair ("before") against separable features ("after"). Targets/s
   counts the targets the iteration keeps (states of live trajectories). (Issue 9's other speed-up, stepping
   only the live rows, is no longer an option; its measurement is in docs/results.md.)

With ``--threads 1,2`` each mode also runs with 2 torch threads. Times are wall seconds.
"""

import argparse
import statistics
import time
from dataclasses import replace

import numpy as np
import torch

from toolbox import scenarios
from toolbox.streams import generator
from toolbox.synthesis.value_iteration import ValueIterationSettings, collect_rollouts, bellman_targets


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="vehicle_pedestrian")
    parser.add_argument("--states", type=int, default=2048, help="P_0 states of measurement 1")
    parser.add_argument("--rollouts", type=int, default=32, help="trajectories of measurement 2 (the full preset's)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", default="1", help="comma-separated torch thread counts, e.g. 1,2")
    args = parser.parse_args()
    sc = scenarios.get(args.scenario)
    target, bound = sc.value, sc.inferred_bound()
    separable = sc.separable_features("belief_features")
    if separable is None:
        raise SystemExit(f"scenario {args.scenario!r} declares no separable features")
    states = sc.sample_initial_states(args.states, np.random.default_rng(0)).states
    threads = [int(t) for t in args.threads.split(",")]
    print(f"scenario {args.scenario}; median wall seconds of {args.repeats}; torch threads {threads}")

    times: dict = {}
    kept: dict = {}
    base = ValueIterationSettings(rollouts=args.rollouts)
    modes = {
        "batch/before": lambda: bellman_targets(sc, target, bound, states, 0.99, base.chunk_rows),
        "batch/separable": lambda: bellman_targets(sc, target, bound, states, 0.99, base.chunk_rows, separable),
        "rollouts/before": lambda: collect_rollouts(sc, target, bound, replace(base, league_fraction=0.0),
                                                     generator(0, "value_data"), 0.99, torch.Generator().manual_seed(0)),
        "rollouts/after": lambda: collect_rollouts(sc, target, bound, replace(base, league_fraction=0.0),
                                                    generator(0, "value_data"), 0.99, torch.Generator().manual_seed(0),
                                                    separable),
    }
    with torch.no_grad():
        for _ in range(args.repeats):
            for t in threads:
                torch.set_num_threads(t)
                for name, fn in modes.items():
                    start = time.perf_counter()
                    out = fn()
                    times.setdefault((name, t), []).append(time.perf_counter() - start)
                    kept[name] = int(out[0].shape[0])
    for t in threads:
        print(f"\n{t} thread(s)")
        print(f"{'measurement':<18} {'targets':>8} {'before s':>9} {'after s':>8} {'before/s':>9} {'after/s':>9} "
              f"{'speed-up':>9}")
        for what, after in (("batch", "separable"), ("rollouts", "after")):
            b = statistics.median(times[(f"{what}/before", t)])
            a = statistics.median(times[(f"{what}/{after}", t)])
            n = kept[f"{what}/{after}"]
            print(f"{what:<18} {n:>8} {b:>9.2f} {a:>8.2f} {n / b:>9.0f} {n / a:>9.0f} {b / a:>8.2f}×")
    if len(threads) > 1:
        t0, t1 = threads[0], threads[-1]
        a0 = statistics.median(times[("rollouts/after", t0)])
        a1 = statistics.median(times[("rollouts/after", t1)])
        print(f"\nrollouts/after, {t1} threads against {t0}: {a0 / a1:.2f}×")


if __name__ == "__main__":
    main()
