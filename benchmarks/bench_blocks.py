"""Cost of evaluating the MLPs in canonical row blocks (bit-identical rows) against one product per batch.

Run: ``python benchmarks/bench_blocks.py`` (add ``--n 400 --horizon 10`` for a quick run).

Two measurements, each side by side in this one run, alternating the two modes to share the machine's load:

1. the shipped value network V alone, on batches of 1 … 40 000 rows;
2. closed-loop rollouts of the shipped switch filter against the shipped adversary (N trials, T steps, one
   shard), i.e. what a certificate costs.

"blocked" is the default (`toolbox.networks.BLOCK_ROWS` rows per block); "whole" sets ``block_rows = None`` on
every network (one matrix product per call, not bit-reproducible across batch sizes). Times are CPU seconds
of this process (``time.process_time``), which other processes on a shared machine disturb less than wall
time; the ratio blocked / whole is the cost of determinism.
"""

import argparse
import time

import numpy as np
import torch

from toolbox import scenarios
from toolbox.filters import make_filter
from toolbox.networks import BLOCK_ROWS
from toolbox.rollout import rollout


def set_blocks(networks, rows):
    for network in networks:
        network.body.block_rows = rows


def cpu_time(fn, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        start = time.process_time()
        fn()
        best = min(best, time.process_time() - start)
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=2000, help="trials of the rollout measurement")
    parser.add_argument("--horizon", type=int, default=20, help="steps of the rollout measurement")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    torch.set_num_threads(1)
    sc = scenarios.get("vehicle_pedestrian")
    networks = [sc.value, sc.fallback, sc.adversary, sc.inference_score]
    print(f"block rows {BLOCK_ROWS}; CPU seconds, best of {args.repeats}; one torch thread")

    states = sc.sample_initial_states(40000, np.random.default_rng(0)).states
    print(f"{'rows':>7} {'whole ms':>9} {'blocked ms':>11} {'blocked/whole':>14}")
    with torch.no_grad():
        for rows in (1, 10, 100, 1000, 10000, 40000):
            z = states[:rows]
            repeats = max(args.repeats, 2000 // rows)
            times = {}
            for mode in (None, BLOCK_ROWS):
                set_blocks(networks, mode)
                times[mode] = cpu_time(lambda: sc.value(z), repeats)
            print(f"{rows:7d} {1e3 * times[None]:9.3f} {1e3 * times[BLOCK_ROWS]:11.3f} "
                  f"{times[BLOCK_ROWS] / times[None]:14.2f}")

    flt = make_filter(sc, "switch", level=0.1)
    initial = sc.sample_initial_states(args.n, np.random.default_rng(1))
    rollout(sc, flt, sc.adversary, sc.sample_initial_states(8, np.random.default_rng(2)), horizon=2)  # warm-up
    times = {None: float("inf"), BLOCK_ROWS: float("inf")}
    for _ in range(args.repeats):
        for mode in (None, BLOCK_ROWS):
            set_blocks(networks, mode)
            times[mode] = min(times[mode], cpu_time(lambda: rollout(sc, flt, sc.adversary, initial,
                                                                    horizon=args.horizon), 1))
    set_blocks(networks, BLOCK_ROWS)
    print(f"rollouts, switch filter, N = {args.n}, T = {args.horizon}: whole {times[None]:.2f} s, "
          f"blocked {times[BLOCK_ROWS]:.2f} s, blocked/whole {times[BLOCK_ROWS] / times[None]:.2f}")


if __name__ == "__main__":
    main()
