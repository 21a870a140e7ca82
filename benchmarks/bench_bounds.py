"""Which bounds pay: the fraction of P_0 states the early exit certifies, and the time, for each way of
bounding V over the successor box (shipped V, δ = 0.1).

Run: ``python benchmarks/bench_bounds.py`` (N = 20000 states of P_0; ``--n`` for fewer).

Rows: the belief part of the successor box from the natural interval extension of Bayes' rule (the
interval twin of F_opponent) or from ``belief_update_bounds``; V's MLP bounded by IBP, by the CROWN-style
linear bounds, or by the cascade the filter uses (IBP, then linear bounds where IBP does not decide).
The reference is the fraction of states the full enumeration keeps (no bound can certify more).
"""

import argparse
import time

import torch

from toolbox import scenarios
from toolbox.filters import worst_successor_value
from toolbox.filters.early_exit import DEFAULT_RTOL
from toolbox.networks.bounds import network_interval


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=20_000)
    parser.add_argument("--level", type=float, default=0.1)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    sc = scenarios.get("vehicle_pedestrian")
    V, bound = sc.value, sc.inferred_bound()
    z = sc.sample_initial_states(args.n, args.seed).states
    u = sc.task_policy(z)
    threshold = args.level + DEFAULT_RTOL * (1 + abs(args.level))

    start = time.perf_counter()
    worst = worst_successor_value(sc, V, bound, z, u)
    full_s = time.perf_counter() - start
    print(f"{args.n} P_0 states, δ = {args.level}: the full enumeration keeps {float((worst >= args.level).float().mean()):.1%} "
          f"({full_s:.2f} s)")

    low, high, _ = bound.bounding_box(z)
    sc.successor_box(z, u, low, high)  # lowers the box twins once
    boxes = {}
    start = time.perf_counter()
    ego = sc.ego_successors(z, u)
    opp_lo, opp_hi = sc.opponent_successor_interval(z, low, high)
    boxes["natural interval of Bayes' rule"] = (torch.cat([ego, opp_lo], -1), torch.cat([ego, opp_hi], -1),
                                                time.perf_counter() - start)
    start = time.perf_counter()
    s_lo, s_hi = sc.successor_box(z, u, low, high)
    boxes["belief_update_bounds"] = (s_lo, s_hi, time.perf_counter() - start)
    for belief, (lo, hi, box_s) in boxes.items():
        for name, options in (("IBP", dict(method="ibp")), ("linear bounds", dict(method="crown", lower_only=True)),
                              ("cascade", dict(method="crown", lower_only=True, refine_below=threshold))):
            start = time.perf_counter()
            lower, _ = network_interval(V, lo, hi, **options)
            bound_s = time.perf_counter() - start
            sound = bool((lower[~torch.isnan(lower)] <= worst[~torch.isnan(lower)] + DEFAULT_RTOL).all())
            print(f"belief: {belief:32s} V: {name:14s} certified {float((lower >= threshold).float().mean()):6.1%}   "
                  f"successor box {box_s:5.2f} s + V bound {bound_s:5.2f} s   bound ≤ enumerated min: {sound}")


if __name__ == "__main__":
    main()
