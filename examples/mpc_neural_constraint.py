"""The learned safety value as a constraint inside an MPC, certified like any other filter.

The MPC (``toolbox.deploy.mpc``) solves, with CasADi's Opti and IPOPT, min ‖u − u_task‖² subject to
V(F(z, u, u_o)) ≥ δ for every valid candidate u_o of the inferred bound Û(z), with V the shipped value network
exported to CasADi (``toolbox.networks.to_casadi``). It is a ``SafetyFilter``, so ``verify`` certifies it; here
next to the switch filter, on the same initial states (same seed).

Run: ``python examples/mpc_neural_constraint.py`` (N = 50 trials; about 30 s of CPU time).
"""

import collections

import numpy as np

import toolbox as tb
from toolbox.deploy.mpc import MPCSettings, make_mpc_filter

LEVEL = 0.1


def main(n_samples: int = 50, steps: int | None = None, seed: int = 0) -> dict:
    """Certify the switch filter and the MPC filter at δ = 0.1 on the paper scenario; print what each did.

    Args:
        n_samples: N, trials per certificate.
        steps: the verification horizon T (default: the scenario's, 100 steps).
        seed: the initial-state seed (the same states for both filters).

    Returns:
        The certificates by filter name ("switch", "mpc").
    """
    sc = tb.scenarios.get("vehicle_pedestrian")
    switch = tb.filters.make_filter(sc, "switch", level=LEVEL)
    mpc = make_mpc_filter(sc, level=LEVEL, settings=MPCSettings(horizon=1))
    certificates = {}
    for name, flt in (("switch", switch), ("mpc", mpc)):
        verification = tb.conformal.verify(sc, flt, method="directcp", n_samples=n_samples, confidence=1e-3,
                                           seed=seed, horizon=steps, progress=False)
        c, r = verification.certificate, verification.rollouts
        certificates[name] = c
        print(f"{name:6s} safe {1 - c.n_failures / c.n_samples:.2%}, certified 1−ε = {c.coverage:.2%}, completion "
              f"{float(r.completed.double().mean()):.2%}, interventions {r.intervention_rate:.2%} of steps, "
              f"solver failures {c.n_solver_failures}")
    # the solver's record on the states the MPC's closed loop visits (the first trials, re-run with their states)
    trials = verification.initial_states.subset(slice(0, min(10, n_samples)))
    visited = tb.rollout.rollout(sc, mpc, sc.adversary, trials, horizon=steps, record=True).states
    states = visited[:, :-1].reshape(-1, sc.state_dim)
    decision = mpc.solve(states, sc.task_policy(states))
    solved = np.flatnonzero(decision.solved)
    outcomes = collections.Counter(tb.filters.FilterStatus(int(s)).name for s in decision.output.status[solved])
    print(f"{len(states)} visited states: {decision.n_solves} NLPs solved ({dict(outcomes)}), "
          f"{decision.n_solver_failures} solver failures")
    if solved.size:
        print(f"  IPOPT iterations median {np.median(decision.iterations[solved]):.0f}, solve CPU time median "
              f"{np.median(decision.solve_cpu_s[solved]) * 1e3:.1f} ms, candidates constrained / valid (median) "
              f"{np.median(decision.n_constrained[solved]):.0f} / {np.median(decision.n_candidates[solved]):.0f}")
    return certificates


if __name__ == "__main__":
    main()
