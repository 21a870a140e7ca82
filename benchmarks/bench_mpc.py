"""The MPC filter with the neural safety constraint next to the switch and QP filters, on the paper scenario.

Run: ``OMP_NUM_THREADS=1 python benchmarks/bench_mpc.py --n-samples 300`` (from the clone, with the package
on the path).

For each filter at δ = 0.1 (switch, QP, MPC; π^shield the exact max–min fallback), one DirectCP certificate
(``toolbox.conformal.verify``) on the same N initial states (same seed) against the shipped adversary: the
safe rate 1 − k/N, the certified 1 − ε at β, the completion rate, the interventions and the solver failures.
For the MPC, every IPOPT solve of the closed loop is recorded (the filter's ``solve`` is what ``filter``
returns): the median and 90th-percentile solve time, the iterations and the return statuses. Because this
machine is shared and noisy, the same states are also timed through the switch filter's one-state call,
interleaved with the solves (warm: the median of 5 calls each), and the ratio is printed next to the absolute
times. Last, on 30 of those states, the MPC's variants (every candidate in one NLP instead of constraint
generation, a horizon of 5 with ego-state tracking, the exact Hessian) side by side, as ratios to the default.
"""

import argparse
import collections
import os
import statistics
import time

import numpy as np
import torch

import toolbox.scenarios as scenarios
from toolbox.conformal import verify
from toolbox.deploy.mpc import MPCSettings, make_mpc_filter
from toolbox.filters import FilterStatus, SafetyFilter, make_filter
from timing import median_seconds


class RecordingMPC(SafetyFilter):
    """The MPC filter, keeping every call's solver record (the certificate names the MPC filter itself)."""

    def __init__(self, mpc, switch):
        self.mpc, self.switch = mpc, switch
        self.scenario, self.value, self.fallback, self.bound, self.level = (mpc.scenario, mpc.value, mpc.fallback,
                                                                             mpc.bound, mpc.level)
        self.times, self.iterations, self.statuses, self.switch_times, self.outcomes = [], [], [], [], []
        self.solved_states, self.cpu_times = [], []

    def describe(self):
        return self.mpc.describe()

    def filter(self, states, task_actions):
        decision = self.mpc.solve(states, task_actions)
        solved = np.flatnonzero(decision.solved)
        self.times += decision.solve_time_s[solved].tolist()
        self.cpu_times += decision.solve_cpu_s[solved].tolist()
        self.iterations += decision.iterations[solved].tolist()
        self.statuses += [decision.solver_status[i] for i in solved]
        self.outcomes += [FilterStatus(int(decision.output.status[i])).name for i in solved]
        self.solved_states += [(states[i].clone(), task_actions[i].clone()) for i in solved]
        for i in solved:  # the same state through the switch filter's one-state call (warm), for the ratio
            self.switch.filter(states[i], task_actions[i])
            self.switch_times.append(median_seconds(lambda: self.switch.filter(states[i], task_actions[i]), 5))
        return decision.output


def summary(name, verification, seconds):
    c, r = verification.certificate, verification.rollouts
    n = c.n_samples
    return (f"{name:7s} safe {1 - c.n_failures / n:7.2%} (k = {c.n_failures:3d}), 1−ε = {c.coverage:7.2%}, "
            f"completion {float(r.completed.double().mean()):7.2%}, interventions {r.intervention_rate:6.2%} of "
            f"steps, solver failures on {c.n_solver_failures} trials ({int(r.solver_failures.sum())} steps), inference "
            f"failures {c.n_inference_failures}, "
            f"{seconds:6.1f} s")


VARIANTS = {"H=1, constraint generation (default)": MPCSettings(),
            "H=1, every candidate in one NLP": MPCSettings(active_set=False),
            "H=5, q=1 (ego-state tracking)": MPCSettings(horizon=5, state_weight=1.0),
            "H=1, exact Hessian": MPCSettings(hessian="exact")}


def variants(sc, level, rows) -> None:
    """The MPC's settings side by side on the same closed-loop states, each state through every variant in turn."""
    filters = {name: make_mpc_filter(sc, level=level, settings=settings) for name, settings in VARIANTS.items()}
    times = {name: [] for name in filters}
    outcomes = {name: collections.Counter() for name in filters}
    for z, u in rows:
        for name, flt in filters.items():
            decision = flt.solve(z[None], u[None])
            outcomes[name][FilterStatus(int(decision.output.status[0])).name] += 1
            times[name].append(decision.solve_cpu_s[0] if decision.solved[0] else np.nan)
    base = np.asarray(times[next(iter(filters))])
    print(f"variants on {len(rows)} of these states (interleaved):")
    for name in filters:
        t = np.asarray(times[name])
        print(f"  {name:38s} CPU time median {np.nanmedian(t) * 1e3:7.1f} ms, ratio to the default {np.nanmedian(t / base):5.2f}×, "
              f"{dict(outcomes[name])}")


def main(n_samples: int, seed: int, level: float, confidence: float, settings: MPCSettings,
         n_variant_states: int = 30) -> None:
    torch.set_num_threads(1)
    sc = scenarios.get("vehicle_pedestrian")
    switch = make_filter(sc, "switch", level=level)
    filters = {"switch": switch, "qp": make_filter(sc, "qp", level=level),
               "mpc": RecordingMPC(make_mpc_filter(sc, level=level, settings=settings), switch)}
    print(f"vehicle_pedestrian, δ = {level}, DirectCP, N = {n_samples}, β = {confidence}, seed {seed}, "
          f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")
    print(f"MPC: {filters['mpc'].describe()}")
    certificates = {}
    for name, flt in filters.items():
        start = time.perf_counter()
        verification = verify(sc, flt, method="directcp", n_samples=n_samples, confidence=confidence, seed=seed,
                              progress=False)
        certificates[name] = verification.certificate
        print(summary(name, verification, time.perf_counter() - start), flush=True)
    mpc = filters["mpc"]
    times = np.asarray(mpc.times)
    if times.size:
        ratio = statistics.median(times) / statistics.median(mpc.switch_times)
        print(f"MPC solves: {times.size}, solve time median {np.median(times) * 1e3:.1f} ms, 90th percentile "
              f"{np.percentile(times, 90) * 1e3:.1f} ms, max {times.max() * 1e3:.1f} ms (CPU time: median "
              f"{np.median(mpc.cpu_times) * 1e3:.1f} ms, 90th percentile {np.percentile(mpc.cpu_times, 90) * 1e3:.1f} ms); "
              f"iterations median "
              f"{np.median(mpc.iterations):.0f}; IPOPT statuses {dict(collections.Counter(mpc.statuses))}; "
              f"outcomes {dict(collections.Counter(mpc.outcomes))}")
        print(f"switch one-state call on the same states (warm, median of 5 each): median "
              f"{statistics.median(mpc.switch_times) * 1e3:.2f} ms; "
              f"MPC solve / switch call = {ratio:.0f}×")
        variants(sc, level, mpc.solved_states[:n_variant_states])
    else:
        print("MPC solves: none (no state needed one)")
    print(f"load average at the end {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n-samples", type=int, default=300)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--level", type=float, default=0.1)
    parser.add_argument("--confidence", type=float, default=1e-3)
    parser.add_argument("--horizon", type=int, default=1)
    parser.add_argument("--state-weight", type=float, default=0.0)
    args = parser.parse_args()
    main(args.n_samples, args.seed, args.level, args.confidence,
         MPCSettings(horizon=args.horizon, state_weight=args.state_weight))
