"""The filters' fast paths against the plain computation they replace, side by side (CPU time, medians), with the
outputs checked identical:

* the exact fallback: ``MaxMinFallback.__call__`` (the pruned max–min, `toolbox.filters.maxmin.maxmin_choice`)
  against ``decide`` (the full grid), on the states where the switch filter falls back along rollouts;
* the switch filter's early exit against enumerating every row, by batch size, on states along rollouts: the
  break-even batch behind `toolbox.filters.early_exit.MIN_ROWS`.

Run: ``python benchmarks/bench_fast_paths.py`` (about 3 minutes on one core), ``--rollouts`` to change the states.
Exits with status 1 if an action or a status differs.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import torch

from toolbox import scenarios
from toolbox.filters import make_fallback, make_filter
from toolbox.filters.early_exit import early_exit_rows
from toolbox.filters.numerics import enumerate_worst
from toolbox.rollout import rollout
from toolbox.rollout.opponents import free_adversary


def cpu(f, repeats: int = 3) -> float:
    """Median CPU seconds of ``f()``."""
    times = []
    for _ in range(repeats):
        t = time.process_time()
        f()
        times.append(time.process_time() - t)
    return statistics.median(times)


def states_along_rollouts(sc, model: str, n: int, level: float = 0.1) -> torch.Tensor:
    """Every state of n rollouts of T = 40 from P_0 under the δ = 0.1 switch filter against the model's opponent."""
    flt = make_filter(sc, "switch", level=level)
    opponent = sc.adversary if model == "typed" else free_adversary(sc, make_filter(sc, "switch", level=0.0))
    r = rollout(sc, flt, opponent, sc.sample_initial_states(n, 1), horizon=40, record=True)
    assert r.states is not None
    return r.states.reshape(-1, sc.state_dim)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rollouts", type=int, default=100)
    args = p.parse_args()
    torch.set_num_threads(1)
    ok = True
    print("exact fallback, on the states where the δ = 0.1 switch filter falls back")
    print(f"{'regime':<34} {'rows':>6} {'full grid':>10} {'pruned':>9} {'ratio':>6}  same")
    for name, model in (("vehicle_pedestrian", "typed"), ("vehicle_pedestrian", "free"),
                        ("vehicle_pedestrian_narrow", "typed"), ("vehicle_pedestrian_narrow", "free")):
        sc = scenarios.get(name)
        with torch.no_grad():
            z = states_along_rollouts(sc, model, args.rollouts)
            out = make_filter(sc, "switch", level=0.1)(z, sc.task_policy(z))
            z = z[out.intervened][:3000]
            shield = make_fallback(sc)
            same = torch.equal(shield(z), shield.decide(z).actions)
            full = cpu(lambda: shield.decide(z))
            fast = cpu(lambda: shield(z))
        ok &= same
        print(f"{name + ' / ' + model:<34} {z.shape[0]:>6} {full:>9.3f}s {fast:>8.3f}s {full / fast:>6.2f}  {same}")
    print("\nswitch check at δ = 0.1: the early exit (bound, then enumerate the rest) against enumerating every row")
    print(f"{'regime':<34} {'rows':>6} {'certified':>9} {'enumerate':>10} {'early exit':>11} {'ratio':>6}")
    for name, model in (("vehicle_pedestrian_narrow", "typed"), ("vehicle_pedestrian_narrow", "free")):
        sc = scenarios.get(name)
        bound = sc.inferred_bound()
        with torch.no_grad():
            z_all = states_along_rollouts(sc, model, 2500 // 40 + 1)
            z_all = z_all[torch.randperm(z_all.shape[0], generator=torch.Generator().manual_seed(0))]
            for rows in (64, 250, 500, 1000, 1500, 2500):
                z = z_all[:rows]
                u = sc.task_policy(z)

                def with_exit():
                    certified, _ = early_exit_rows(sc, sc.value, bound, z, u, 0.1)
                    rest = (~certified).nonzero(as_tuple=True)[0]
                    return certified, enumerate_worst(sc, sc.value, bound, z[rest], u[rest])

                certified, rest = with_exit()
                full = enumerate_worst(sc, sc.value, bound, z, u)
                same = torch.equal(rest.value, full.value[~certified]) and bool((full.value[certified] >= 0.1).all())
                ok &= same
                t_full, t_exit = cpu(lambda: enumerate_worst(sc, sc.value, bound, z, u)), cpu(with_exit)
                print(f"{name + ' / ' + model:<34} {rows:>6} {float(certified.float().mean()):>9.1%} "
                      f"{t_full:>9.3f}s {t_exit:>10.3f}s {t_full / t_exit:>6.2f}" + ("" if same else "  DIFFERENT"))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
