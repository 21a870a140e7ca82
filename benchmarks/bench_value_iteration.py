"""Bellman targets per second of value iteration: the full grid ("before") against the pruned search of
:mod:`toolbox.synthesis.targets` ("after", what training runs), side by side, with the same numbers.

Run: ``python benchmarks/bench_value_iteration.py --threads 1,2`` (add ``--states 512 --rollouts 8`` for a
quick run).

Two measurements on the shipped V (as the target network) with its separable features, as training runs them;
the modes alternate within each repeat so that they share the machine's load, and the median of ``--repeats``
is reported:

1. **targets on a batch** (fresh P_0 states, as the iteration's fresh/wide/replay batch): ``bellman_targets``
   (every entry of the grid) against :func:`~toolbox.synthesis.targets.batch_targets` (the pruned search);
2. **collected rollouts** (``collect_rollouts``, the on-policy data of each iteration, league on as in
   training): ``fast=False`` (every step's full grid) against ``fast=True``. Targets/s counts the targets the
   iteration keeps (states of live trajectories).

Every repeat checks that "after" equals "before" bit for bit (and stops if not). The V evaluations of the grid
and of the search are printed for the batch. Times are wall seconds; ``--threads`` sets torch's threads.

``--sweep 32,128,512`` also times the collection ("after") at several trajectory counts, alternating within each
repeat: a step's cost is nearly fixed (its lowered CasADi programs and network calls cost about the same for 10
live rows as for 100), so targets per second grow with the live rows per step. This is what limits the collected
rollouts at the full preset's 32 trajectories.
"""

import argparse
import statistics
import time

import numpy as np
import torch

from toolbox import scenarios
from toolbox.filters.maxmin import ego_candidates
from toolbox.streams import generator
from toolbox.synthesis import targets
from toolbox.synthesis.targets import batch_targets, pruned_targets
from toolbox.synthesis.value_iteration import ValueIterationSettings, bellman_targets, collect_rollouts, shaped_margin


def _modes(sc, states, separable, settings, levers: bool):
    target, bound, rows = sc.value, sc.inferred_bound(), settings.chunk_rows

    def rollouts(fast, search_from=targets.SEARCH_FROM_ROWS):
        shipped, targets.SEARCH_FROM_ROWS = targets.SEARCH_FROM_ROWS, search_from
        try:
            return collect_rollouts(sc, target, bound, settings, generator(0, "value_data"), 0.99,
                                    torch.Generator().manual_seed(0), separable, fast=fast)
        finally:
            targets.SEARCH_FROM_ROWS = shipped

    modes = {
        "batch/before": lambda: (states, bellman_targets(sc, target, bound, states, 0.99, rows, separable)[0]),
        "batch/after": lambda: (states, batch_targets(sc, target, bound, states, 0.99, rows, separable)),
        "rollouts/before": lambda: rollouts(False),
        "rollouts/after": lambda: rollouts(True),
    }
    if levers:  # the search on every step, however small (SEARCH_FROM_ROWS = 0)
        modes["rollouts/search everywhere"] = lambda: rollouts(True, 0)
    return modes


def _evaluations(sc, states, separable, chunk_rows):
    ego = ego_candidates(sc, states)
    g_s = shaped_margin(sc.margin(states, check=False))
    found = pruned_targets(sc, sc.value, sc.inferred_bound(), states, ego, g_s, 0.99, chunk_rows, separable)
    full = int(sc.inferred_bound().candidates(states)[1].sum()) * ego.shape[1]
    return full, found.evaluations


def _sweep(sc, separable, counts, repeats: int) -> None:
    """Targets/s of one collection ("after") at each trajectory count of ``counts``, medians of ``repeats``."""
    seconds: dict = {}
    kept: dict = {}
    horizon = ValueIterationSettings().rollout_horizon
    with torch.no_grad():
        for _ in range(repeats):
            for n in counts:
                start = time.perf_counter()
                z, _ = collect_rollouts(sc, sc.value, sc.inferred_bound(), ValueIterationSettings(rollouts=n),
                                        generator(0, "value_data"), 0.99, torch.Generator().manual_seed(0), separable,
                                        fast=True)
                seconds.setdefault(n, []).append(time.perf_counter() - start)
                kept[n] = int(z.shape[0])
    base = counts[0]
    print(f"\ncollection by trajectories (after; median of {repeats}; rows/step = targets / horizon {horizon})")
    print(f"{'trajectories':>12} {'targets':>8} {'rows/step':>9} {'seconds':>8} {'targets/s':>9} "
          f"{'vs ' + str(base):>8}")
    rate = {n: kept[n] / statistics.median(seconds[n]) for n in counts}
    for n in counts:
        print(f"{n:>12} {kept[n]:>8} {kept[n] / horizon:>9.1f} {statistics.median(seconds[n]):>8.2f} "
              f"{rate[n]:>9.0f} {rate[n] / rate[base]:>7.2f}×")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="vehicle_pedestrian")
    parser.add_argument("--states", type=int, default=4096, help="P_0 states of measurement 1 (an iteration's batch)")
    parser.add_argument("--rollouts", type=int, default=32, help="trajectories of measurement 2 (the full preset's)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", default="1", help="comma-separated torch thread counts, e.g. 1,2")
    parser.add_argument("--sweep", default=None,
                        help="comma-separated trajectory counts: also time one collection at each (e.g. 32,128,512)")
    parser.add_argument("--levers", action="store_true",
                        help="also time the rollouts with the search on every step (what SEARCH_FROM_ROWS buys)")
    args = parser.parse_args()
    sc = scenarios.get(args.scenario)
    separable = sc.separable_features("belief_features")
    if separable is None:
        raise SystemExit(f"scenario {args.scenario!r} declares no separable features (training then runs the full "
                         "grid: nothing to compare)")
    states = sc.sample_initial_states(args.states, np.random.default_rng(0)).states
    threads = [int(t) for t in args.threads.split(",")]
    settings = ValueIterationSettings(rollouts=args.rollouts)
    modes = _modes(sc, states, separable, settings, args.levers)
    print(f"scenario {args.scenario}; median wall seconds of {args.repeats}; torch threads {threads}")
    times: dict = {}
    kept: dict = {}
    with torch.no_grad():
        modes["batch/after"]()  # warm-up: lazy imports and lowered programs
        for _ in range(args.repeats):
            for t in threads:
                torch.set_num_threads(t)
                out = {}
                for name, fn in modes.items():
                    start = time.perf_counter()
                    out[name] = fn()
                    times.setdefault((name, t), []).append(time.perf_counter() - start)
                    kept[name] = int(out[name][0].shape[0])
                for what in ("batch", "rollouts"):
                    (zb, yb), (za, ya) = out[f"{what}/before"], out[f"{what}/after"]
                    if not (torch.equal(zb, za) and torch.equal(yb, ya)):
                        raise SystemExit(f"{what}: after differs from before (max |Δy| = {(yb - ya).abs().max()})")
        full, pruned = _evaluations(sc, states, separable, settings.chunk_rows)
    print(f"batch: V evaluations {full} (grid) → {pruned} (search), {full / max(pruned, 1):.1f}× fewer; "
          "after = before bit for bit in every repeat")
    for t in threads:
        print(f"\n{t} thread(s)")
        print(f"{'measurement':<12} {'targets':>8} {'before s':>9} {'after s':>8} {'before/s':>9} {'after/s':>9} "
              f"{'after/before':>12}")
        for what in ("batch", "rollouts"):
            b, a = (statistics.median(times[(f"{what}/{m}", t)]) for m in ("before", "after"))
            n = kept[f"{what}/after"]
            print(f"{what:<12} {n:>8} {b:>9.2f} {a:>8.2f} {n / b:>9.0f} {n / a:>9.0f} {b / a:>11.2f}×")
        n_all = kept["batch/after"] + kept["rollouts/after"]
        b_all = sum(statistics.median(times[(f"{w}/before", t)]) for w in ("batch", "rollouts"))
        a_all = sum(statistics.median(times[(f"{w}/after", t)]) for w in ("batch", "rollouts"))
        if args.levers:
            lever = statistics.median(times[("rollouts/search everywhere", t)])
            print(f"{'  (search everywhere)':<12} {kept['rollouts/after']:>8} {'':>9} {lever:>8.2f} {'':>9} "
                  f"{kept['rollouts/after'] / lever:>9.0f} "
                  f"{statistics.median(times[('rollouts/before', t)]) / lever:>11.2f}×")
        print(f"{'iteration':<12} {n_all:>8} {b_all:>9.2f} {a_all:>8.2f} {n_all / b_all:>9.0f} {n_all / a_all:>9.0f} "
              f"{b_all / a_all:>11.2f}×   (one batch + one collection, as an iteration's targets)")
    if args.sweep:
        counts = [int(c) for c in args.sweep.split(",")]
        if not counts or min(counts) < 1:
            raise SystemExit(f"--sweep takes positive trajectory counts, got {args.sweep!r}")
        torch.set_num_threads(threads[0])
        _sweep(sc, separable, counts, args.repeats)


if __name__ == "__main__":
    main()
