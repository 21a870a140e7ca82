"""DirectCP on the 18-D scenario with the switch filter: batched wall time vs the network floor vs a naive loop.

Run: ``python benchmarks/bench_verify.py`` (N = 20000, T = 100), or ``--n 2000`` for a quick run.

Three figures from one run:

* wall: `toolbox.conformal.verify` end to end (region sampling, N rollouts of T steps, certificate);
* network floor: V evaluated on exactly as many (state, candidate) rows, in the same call sizes, as the
  filter evaluated during those rollouts, plus π^shield on the rows it was called on: the time no
  implementation of this filter with these networks can beat;
* naive: the same closed loop one trajectory at a time (batch size 1) on a few trajectories, scaled to N.

Targets: wall / floor ≤ 2 and naive / batched ≥ 50. Uses the shipped networks; when they are not
available yet, freshly initialised networks of the same architecture (3 × 128 ReLU MLPs on the belief
features), which cost the same to evaluate, and says so.
"""

import argparse
import time

import numpy as np
import torch

from toolbox import scenarios
from toolbox.conformal import verify
from toolbox.filters import SwitchFilter
from toolbox.networks import NetworkSpec, OpponentPolicyNetwork, PolicyNetwork, ValueNetwork
from toolbox.rollout import rollout


class CountingFunction:
    """Calls ``function`` and records the number of rows of every call."""

    def __init__(self, function):
        self.function = function
        self.rows: list[int] = []

    def __call__(self, states: torch.Tensor) -> torch.Tensor:
        self.rows.append(int(states.shape[:-1].numel()))
        return self.function(states)

    def describe(self) -> str:
        describe = getattr(self.function, "describe", None)
        return describe() if callable(describe) else type(self.function).__name__


def networks(scenario):
    """(V, π^shield, π_o, note): the shipped networks, or fresh ones of the same architecture."""
    try:
        return scenario.value, scenario.fallback, scenario.adversary, "shipped networks"
    except FileNotFoundError:
        pass
    torch.manual_seed(0)
    features = scenario.feature_function("belief_features")
    width = int(features(torch.zeros(1, scenario.state_dim, dtype=scenario.dtype)).shape[-1])
    ego_low, ego_high = scenario.ego_control_low.tolist(), scenario.ego_control_high.tolist()
    opp_low, opp_high = scenario.opponent_control_low.tolist(), scenario.opponent_control_high.tolist()
    value = ValueNetwork(NetworkSpec("value", "belief_features", width, 1, width=128, depth=3), features)
    fallback = PolicyNetwork(NetworkSpec("policy", "belief_features", width, len(ego_low), width=128, depth=3,
                                         action_low=tuple(ego_low), action_high=tuple(ego_high)), features)
    adversary = OpponentPolicyNetwork(
        NetworkSpec("opponent_policy", "belief_features", width + scenario.n_types, len(opp_low), width=128, depth=3,
                    action_low=tuple(opp_low), action_high=tuple(opp_high), n_types=scenario.n_types), features)
    modules = [m.to(scenario.dtype).eval().requires_grad_(False) for m in (value, fallback, adversary)]
    return (*modules, "FRESHLY INITIALISED networks (shipped ones not found), 3 × 128 ReLU on belief_features")


@torch.no_grad()
def replay_seconds(function, call_rows: list[int], pool: torch.Tensor) -> float:
    """Time ``function`` on calls of the recorded sizes, inputs sliced from ``pool`` (the cost is data-independent)."""
    start = time.perf_counter()
    for rows in call_rows:
        if rows:
            function(pool[:rows])
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=20_000, help="N, rollouts certified")
    parser.add_argument("--horizon", type=int, default=100, help="T, steps per rollout")
    parser.add_argument("--naive", type=int, default=20, help="trajectories rolled out one at a time")
    parser.add_argument("--shard-size", type=int, default=2000)
    parser.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)

    scenario = scenarios.get("vehicle_pedestrian")
    value, fallback, adversary, note = networks(scenario)
    if note == "shipped networks":
        level, level_note = 0.1, "δ = 0.1"
    else:  # a fresh V has no meaningful scale: put δ at its median on P_0, so about half of P_0 is in Ω_δ
        probe = scenario.sample_initial_states(4096, np.random.default_rng(args.seed + 1)).states
        level = float(value(probe).median())
        level_note = f"δ = {level:.4g} (median of the fresh V on P_0)"
    counted_value, counted_fallback = CountingFunction(value), CountingFunction(fallback)
    safety_filter = SwitchFilter(scenario, counted_value, counted_fallback, level=level)

    print(f"scenario vehicle_pedestrian, DirectCP, switch filter, N = {args.n}, T = {args.horizon}, "
          f"{level_note}, torch threads = {torch.get_num_threads()}")
    print(f"networks: {note}")
    certificate = verify(scenario, safety_filter, method="directcp", n=args.n, confidence=1e-5, seed=args.seed,
                         value=value,  # the region sampler's V calls are not part of the filter's rows
                         opponent=adversary, horizon=args.horizon, shard_size=args.shard_size, progress=False)
    wall_s = certificate.wall_time_s
    print(certificate)

    pool = scenario.sample_initial_states(max(counted_value.rows + counted_fallback.rows + [1]),
                                          np.random.default_rng(args.seed + 2)).states
    floor_value_s = replay_seconds(value, counted_value.rows, pool)
    floor_fallback_s = replay_seconds(fallback, counted_fallback.rows, pool)
    floor_s = floor_value_s + floor_fallback_s

    naive_initial = scenario.sample_initial_states(args.naive, np.random.default_rng(args.seed + 3))
    plain_filter = SwitchFilter(scenario, value, fallback, level=level)
    start = time.perf_counter()
    for i in range(args.naive):
        rollout(scenario, plain_filter, adversary, naive_initial.subset(slice(i, i + 1)), horizon=args.horizon)
    naive_s = (time.perf_counter() - start) * args.n / args.naive

    rows_value, rows_fallback = sum(counted_value.rows), sum(counted_fallback.rows)
    print(f"wall time (verify, end to end)   {wall_s:10.2f} s")
    print(f"network floor                    {floor_s:10.2f} s   (V on {rows_value:,} (state, candidate) rows in "
          f"{len(counted_value.rows)} calls: {floor_value_s:.2f} s; π^shield on {rows_fallback:,} rows: "
          f"{floor_fallback_s:.2f} s)")
    print(f"naive loop (batch 1), scaled     {naive_s:10.2f} s   "
          f"({args.naive} trajectories, × {args.n / args.naive:g})")
    print(f"wall / floor   = {wall_s / floor_s:6.2f}   (target ≤ 2)")
    print(f"naive / batched = {naive_s / wall_s:6.1f}   (target ≥ 50)")


if __name__ == "__main__":
    main()
