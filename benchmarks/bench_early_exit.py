"""The switch filter's certified early exit on 10^5 states of P_0 and along rollouts: identical decisions,
the fraction of early exits, the time of both checks, and the rounding slack against the margin.

Run: ``python benchmarks/bench_early_exit.py`` (10^5 states, 2000 rollouts of T = 100), or smaller with
``--n-states`` / ``--n-rollouts``. Exits with status 1 if any decision, action or trajectory differs.
"""

import argparse
import sys
import time

import torch

from toolbox import scenarios
from toolbox.filters import SwitchFilter, worst_successor_value
from toolbox.filters.early_exit import DEFAULT_RTOL, successor_value_lower_bound, worst_value_with_early_exit
from toolbox.rollout import rollout
from toolbox.scenarios.base import OpponentBound


class _OneCandidate(OpponentBound):
    """The single given action at each state (a degenerate box)."""

    def __init__(self, actions):
        self.actions = actions

    def candidates(self, states):
        return self.actions[:, None, :], torch.ones(states.shape[0], 1, dtype=torch.bool)

    def contains(self, states, actions):
        return (actions == self.actions).all(-1)


def compare(sc, states, level, chunk):
    """(differences, exits, rows, seconds full, seconds early exit) over ``states`` in chunks."""
    full_f = SwitchFilter(sc, sc.value, sc.fallback, level=level, early_exit=False)
    fast_f = SwitchFilter(sc, sc.value, sc.fallback, level=level, early_exit=True)
    differences = exits = 0
    full_s = fast_s = 0.0
    for start in range(0, states.shape[0], chunk):
        z = states[start:start + chunk]
        u = sc.task_policy(z)
        t = time.perf_counter()
        full = full_f(z, u)
        full_s += time.perf_counter() - t
        t = time.perf_counter()
        fast = fast_f(z, u)
        fast_s += time.perf_counter() - t
        same = (full.actions == fast.actions).all(-1) & (full.status == fast.status) & (full.intervened == fast.intervened)
        differences += int((~same).sum())
        check = worst_value_with_early_exit(sc, sc.value, sc.inferred_bound(), z, u, level,
                                            enumerate_worst=worst_successor_value)
        exits += int(check.certified.sum())
    return differences, exits, states.shape[0], full_s, fast_s


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n-states", type=int, default=100_000)
    parser.add_argument("--n-rollouts", type=int, default=2000)
    parser.add_argument("--horizon", type=int, default=100)
    parser.add_argument("--level", type=float, default=0.1)
    parser.add_argument("--chunk", type=int, default=20_000)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    sc = scenarios.get("vehicle_pedestrian")
    failed = False
    print(f"vehicle_pedestrian, shipped V, δ = {args.level}, margin = {DEFAULT_RTOL:g} · (1 + |δ|), "
          f"torch threads = {torch.get_num_threads()}")

    initial = sc.sample_initial_states(args.n_states, args.seed)
    diff, exits, rows, full_s, fast_s = compare(sc, initial.states, args.level, args.chunk)
    failed |= diff > 0
    print(f"P_0: {rows:,} states, {diff} differing decisions, early exits {exits / rows:.2%}; "
          f"filter time full {full_s:.1f} s, early exit {fast_s:.1f} s ({full_s / fast_s:.2f} ×)")

    start = sc.sample_initial_states(args.n_rollouts, args.seed + 1)
    runs = {e: rollout(sc, SwitchFilter(sc, sc.value, sc.fallback, level=args.level, early_exit=e), sc.adversary,
                       start, horizon=args.horizon, record=True) for e in (False, True)}
    same_trajectories = torch.equal(runs[False].states, runs[True].states)
    failed |= not same_trajectories
    along = runs[True].states[:, :-1].reshape(-1, sc.state_dim)
    diff, exits, rows, full_s, fast_s = compare(sc, along, args.level, args.chunk)
    failed |= diff > 0
    print(f"rollouts: {args.n_rollouts} × T = {args.horizon}, identical trajectories: {same_trajectories}; "
          f"{rows:,} states along them, {diff} differing decisions, early exits {exits / rows:.2%}; "
          f"filter time full {full_s:.1f} s, early exit {fast_s:.1f} s ({full_s / fast_s:.2f} ×)")

    z = initial.states[:20_000]
    u = sc.task_policy(z)
    candidates, mask = sc.inferred_bound().candidates(z)
    actions = candidates[torch.arange(z.shape[0]), mask.float().argmax(dim=1)]
    bound = _OneCandidate(actions)
    point = worst_successor_value(sc, sc.value, bound, z, u)
    for method in ("crown", "ibp"):
        excess = float((successor_value_lower_bound(sc, sc.value, bound, z, u, method=method) - point).max())
        print(f"rounding ({method}, degenerate boxes, {z.shape[0]:,} states): max(bound − value) = {excess:.3g} "
              f"(margin {DEFAULT_RTOL * (1 + abs(args.level)):.3g})")
    sys.exit(1 if failed else 0)


if __name__ == "__main__":
    main()
