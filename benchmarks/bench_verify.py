"""DirectCP on the 18-D scenario with the shipped switch filter: wall time against two floors, with and
without the certified early exit.

Run: ``python benchmarks/bench_verify.py`` (N = 20000, T = 100), or ``--n 2000`` for a quick run.

Printed from one run:

* wall: `toolbox.conformal.verify` end to end (region sampling, N rollouts of T steps, certificate), for
  the switch filter with ``early_exit=False`` (every candidate of Û(z) enumerated) and ``early_exit=True``;
* 2-pass floor: an 18-256-256-256-1 ReLU MLP on N states, 2T passes (V and π^shield once per step):
  the time a filter needing one V and one π^shield evaluation per state and step cannot beat;
* enumeration floor: V on exactly as many (state, candidate) rows, in the same call sizes, as the
  enumerating filter evaluated during its rollouts, plus π^shield on the rows it was called on;
* the ratios, and the fraction of filter calls' rows that exited early;
* the closed loop one trajectory at a time on ``--naive`` trajectories (default 20; 0 skips it), scaled to N.

Target (issue 13): DirectCP at N = 20000, T = 100 with the shipped switch filter ≤ 4 × the 2-pass floor.
Uses the shipped networks; when they are not available, freshly initialised networks of the shipped
architecture, and says so.
"""

import argparse
import time

import numpy as np
import torch

from toolbox import scenarios
from toolbox.conformal import verify
from toolbox.filters import SwitchFilter
from toolbox.filters import switch as switch_module
from toolbox.networks import NetworkSpec, OpponentPolicyNetwork, PolicyNetwork, ValueNetwork
from toolbox.rollout import rollout


class CountingFunction:
    """Calls ``function`` and records the number of rows of every call."""

    def __init__(self, function):
        self.function = function
        self.__wrapped__ = function  # computes the same function: verify's identity check sees through it
        self.rows: list[int] = []

    def __call__(self, states: torch.Tensor) -> torch.Tensor:
        self.rows.append(int(states.shape[:-1].numel()))
        return self.function(states)

    def describe(self) -> str:
        describe = getattr(self.function, "describe", None)
        return describe() if callable(describe) else type(self.function).__name__


class ExitCounter:
    """Wraps the switch filter's early-exit check and counts the rows it certified."""

    def __init__(self, check):
        self.check = check
        self.rows = 0
        self.certified = 0

    def __call__(self, *args, **kwargs):
        result = self.check(*args, **kwargs)
        self.rows += int(result.certified.numel())
        self.certified += int(result.certified.sum())
        return result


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


@torch.no_grad()
def two_pass_floor_seconds(n: int, horizon: int, dtype: torch.dtype, seed: int) -> float:
    """2T passes of an 18-256-256-256-1 ReLU MLP on n states."""
    torch.manual_seed(seed)
    layers = [torch.nn.Linear(18, 256), torch.nn.ReLU(), torch.nn.Linear(256, 256), torch.nn.ReLU(),
              torch.nn.Linear(256, 256), torch.nn.ReLU(), torch.nn.Linear(256, 1)]
    mlp = torch.nn.Sequential(*layers).to(dtype).eval().requires_grad_(False)
    x = torch.randn(n, 18, dtype=dtype)
    mlp(x)  # warm-up
    start, cpu = time.perf_counter(), time.process_time()
    for _ in range(2 * horizon):
        mlp(x)
    two_pass_floor_seconds.cpu_s = time.process_time() - cpu  # CPU time of the process (1 thread: robust to load)
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=20_000, help="N, rollouts certified")
    parser.add_argument("--horizon", type=int, default=100, help="T, steps per rollout")
    parser.add_argument("--naive", type=int, default=20, help="trajectories rolled out one at a time (0: skip)")
    parser.add_argument("--shard-size", type=int, default=2000)
    parser.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--skip-enumeration", action="store_true",
                        help="time only the early-exit filter and the 2-pass floor (before and after it)")
    parser.add_argument("--fallback", choices=("exact", "network"), default="network",
                        help="π^shield of the early-exit filter with --skip-enumeration: the fallback network "
                             "(default, as in the earlier runs) or the exact max–min with it as a candidate (the "
                             "filter make_filter deploys)")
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
    print(f"scenario vehicle_pedestrian, DirectCP, switch filter, N = {args.n}, T = {args.horizon}, "
          f"{level_note}, torch threads = {torch.get_num_threads()}")
    print(f"networks: {note}")

    def run(safety_filter):
        return verify(scenario, safety_filter, method="directcp", n_samples=args.n, confidence=1e-5, seed=args.seed,
                      value=value,  # the region sampler's V calls are not part of the filter's rows
                      opponent=adversary, horizon=args.horizon, shard_size=args.shard_size,
                      progress=False).certificate

    if args.skip_enumeration:
        floor_before = two_pass_floor_seconds(args.n, args.horizon, scenario.dtype, args.seed)
        cpu_before = two_pass_floor_seconds.cpu_s
        counter = ExitCounter(switch_module.worst_value_with_early_exit)
        switch_module.worst_value_with_early_exit = counter
        cpu = time.process_time()
        try:
            shield = fallback
            if args.fallback == "exact":
                from toolbox.filters import MaxMinFallback

                shield = MaxMinFallback(scenario, value, scenario.inferred_bound(), fallback)
            fast = run(SwitchFilter(scenario, value, shield, level=level, early_exit=True))
        finally:
            switch_module.worst_value_with_early_exit = counter.check
        cpu_verify = time.process_time() - cpu
        floor_after = two_pass_floor_seconds(args.n, args.horizon, scenario.dtype, args.seed)
        cpu_after = two_pass_floor_seconds.cpu_s
        print(fast)
        print(f"wall, early exit (early_exit=True)    {fast.wall_time_s:9.2f} s   "
              f"(early exits on {counter.certified / max(counter.rows, 1):.1%} of {counter.rows:,} filtered rows)")
        print(f"2-pass floor, before / after          {floor_before:9.2f} s / {floor_after:.2f} s")
        print(f"early exit: wall / 2-pass floor = {fast.wall_time_s / floor_before:.2f} (floor before) / "
              f"{fast.wall_time_s / floor_after:.2f} (floor after)   (target ≤ 4)")
        print(f"CPU time (1 thread, insensitive to other jobs): verify {cpu_verify:.2f} s, 2-pass floor "
              f"{cpu_before:.2f} s / {cpu_after:.2f} s: ratio {cpu_verify / cpu_before:.2f} / {cpu_verify / cpu_after:.2f}")
        return

    # (1) the enumerating filter, with V and π^shield counted (a counted V has no interval twin: no early exit)
    counted_value, counted_fallback = CountingFunction(value), CountingFunction(fallback)
    full = run(SwitchFilter(scenario, counted_value, counted_fallback, level=level, early_exit=False))
    # (2) the shipped filter with the certified early exit, its exits counted
    counter = ExitCounter(switch_module.worst_value_with_early_exit)
    switch_module.worst_value_with_early_exit = counter
    try:
        fast = run(SwitchFilter(scenario, value, fallback, level=level, early_exit=True))
    finally:
        switch_module.worst_value_with_early_exit = counter.check
    same = (full.n_samples, full.n_failures, full.violation, full.n_inference_failures) == (
        fast.n_samples, fast.n_failures, fast.violation, fast.n_inference_failures)
    print(full)
    print(f"same certificate with the early exit: {same}")

    pool = scenario.sample_initial_states(max(counted_value.rows + counted_fallback.rows + [1]),
                                          np.random.default_rng(args.seed + 2)).states
    floor_value_s = replay_seconds(value, counted_value.rows, pool)
    floor_fallback_s = replay_seconds(fallback, counted_fallback.rows, pool)
    enumeration_s = floor_value_s + floor_fallback_s
    two_pass_s = two_pass_floor_seconds(args.n, args.horizon, scenario.dtype, args.seed)

    rows_value, rows_fallback = sum(counted_value.rows), sum(counted_fallback.rows)
    print(f"wall, enumerating (early_exit=False)  {full.wall_time_s:9.2f} s")
    print(f"wall, early exit (early_exit=True)    {fast.wall_time_s:9.2f} s   "
          f"(early exits on {counter.certified / max(counter.rows, 1):.1%} of {counter.rows:,} filtered rows)")
    print(f"2-pass floor                          {two_pass_s:9.2f} s   (18-256-256-256-1 MLP on {args.n} states, "
          f"{2 * args.horizon} passes)")
    print(f"enumeration floor                     {enumeration_s:9.2f} s   (V on {rows_value:,} (state, candidate) "
          f"rows in {len(counted_value.rows)} calls: {floor_value_s:.2f} s; π^shield on {rows_fallback:,} rows: "
          f"{floor_fallback_s:.2f} s)")
    print(f"enumeration floor / 2-pass floor      {enumeration_s / two_pass_s:9.2f}")
    for name, wall in (("enumerating", full.wall_time_s), ("early exit ", fast.wall_time_s)):
        print(f"{name}: wall / 2-pass floor = {wall / two_pass_s:6.2f} (target ≤ 4)   "
              f"wall / enumeration floor = {wall / enumeration_s:6.2f}")
    print(f"speed-up of the early exit            {full.wall_time_s / fast.wall_time_s:9.2f} ×")

    if args.naive:
        naive_initial = scenario.sample_initial_states(args.naive, np.random.default_rng(args.seed + 3))
        plain_filter = SwitchFilter(scenario, value, fallback, level=level)
        start = time.perf_counter()
        for i in range(args.naive):
            rollout(scenario, plain_filter, adversary, naive_initial.subset(slice(i, i + 1)), horizon=args.horizon)
        naive_s = (time.perf_counter() - start) * args.n / args.naive
        print(f"naive loop (batch 1), scaled          {naive_s:9.2f} s   ({args.naive} trajectories, "
              f"× {args.n / args.naive:g}); naive / batched (early exit) = {naive_s / fast.wall_time_s:.1f}")


if __name__ == "__main__":
    main()
