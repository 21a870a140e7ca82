"""Opponent-set refinement and QP re-linearisation on rollout states of the 18-D vehicle–pedestrian scenario.

Run: ``python benchmarks/bench_refinement.py`` (about 10 min on one thread with the defaults).

The states: closed-loop rollouts of the shipped δ switch filter against the shipped adversary from
``--starts`` draws of P_0 (seed ``--seed``), T = 100, every ``--stride``-th step of every trajectory;
the task action is π_task at each state. On these states, side by side in one run:

* Refinement (:mod:`toolbox.filters.refinement`): the switch filter's decisions with the vertex-only
  check (refine_steps = 0) and with 2, 4 and 8 projected-gradient steps per plausible box; how many
  decisions change (vertex check keeps, refined check falls back — the only direction possible), how
  many values drop, by how much, and the cost of one batched call relative to the vertex-only filter.
  The same for the QP filter (its TASK / PROJECTED rows that become another status).
* Refinement over δ: on the same states, min_k V at the task action with the vertex check and with 4
  refinement steps; for each δ of a grid, how many decisions differ (refined < δ ≤ vertex value).
* Re-linearisation: the QP filter's statuses with 0, 1, 2 and 3 re-linearisation rounds, in the
  states' float32 and with ``float64_linearisation``, and the cost relative to 0 rounds, both on all
  states and on the rows the task action fails (where the rounds act).

``--sections`` selects the parts (default all: refinement,sweep,relinearisation).

Times are the median of ``--repeats`` calls on all states at once, on ``--threads`` torch threads.
"""

import argparse
import time

import numpy as np
import torch

import toolbox.scenarios as scenarios
from toolbox.filters import FilterStatus, QPFilter, SwitchFilter, worst_successor_value
from toolbox.rollout import rollout
from timing import median_seconds


def rollout_states(sc, level: float, starts: int, stride: int, seed: int) -> torch.Tensor:
    initial = sc.sample_initial_states(starts, np.random.default_rng(seed))
    switch = SwitchFilter(sc, sc.value, sc.fallback, level=level)
    result = rollout(sc, switch, sc.adversary, initial, record=True)
    return result.states[:, ::stride].reshape(-1, sc.state_dim).contiguous()


def counts(status: torch.Tensor) -> dict:
    return {s.name: int((status == s).sum()) for s in FilterStatus if int((status == s).sum())}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--starts", type=int, default=200, help="rollouts whose states are used")
    parser.add_argument("--stride", type=int, default=5, help="every stride-th step of each trajectory")
    parser.add_argument("--level", type=float, default=0.1, help="δ of the rollouts and of the filters")
    parser.add_argument("--repeats", type=int, default=3, help="timed calls per configuration")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--sections", default="refinement,sweep,relinearisation")
    args = parser.parse_args()
    sections = set(args.sections.split(","))
    torch.set_num_threads(args.threads)
    sc = scenarios.get("vehicle_pedestrian")
    states = rollout_states(sc, args.level, args.starts, args.stride, args.seed)
    task = sc.task_policy(states)
    print(f"vehicle_pedestrian, shipped networks, {sc.dtype}, torch {torch.__version__}, "
          f"{torch.get_num_threads()} thread(s); δ = {args.level:g}")
    print(f"{states.shape[0]} rollout states ({args.starts} rollouts of the δ switch filter vs the shipped "
          f"adversary, seed {args.seed}, every {args.stride}th step)")

    # ---- refinement ---------------------------------------------------------------------------------
    for name, make in () if "refinement" not in sections else (("switch", lambda k: SwitchFilter(sc, sc.value, sc.fallback, level=args.level,
                                                          refine_steps=k)),
                       ("QP", lambda k: QPFilter(sc, sc.value, sc.fallback, level=args.level, refine_steps=k))):
        print(f"\nrefinement, {name} filter (decision changes relative to the vertex-only check)")
        print(f"{'refine_steps':>12} {'kept':>7} {'changed':>8} {'values lowered':>15} {'max drop':>9} "
              f"{'time s':>8} {'cost ratio':>10}")
        base = None
        for k in (0, 2, 4, 8):
            f = make(k)
            with torch.no_grad():
                out = f(states, task)
                seconds = median_seconds(lambda: f(states, task), args.repeats)
            kept = ~out.intervened
            if base is None:
                base, base_seconds = out, seconds
            changed = int((~base.intervened & out.intervened).sum())
            lowered = (base.value - out.value) > 1e-6
            both = (base.status == FilterStatus.TASK) & (out.status == FilterStatus.TASK)
            drop = float((base.value - out.value)[both].max()) if bool(both.any()) else 0.0
            print(f"{k:>12} {int(kept.sum()):>7} {changed:>8} {int(lowered.sum()):>15} {drop:>9.2e} "
                  f"{seconds:>8.3f} {seconds / base_seconds:>10.2f}")
        print(f"  statuses at refine_steps=8: {counts(out.status)}")

    # ---- refinement over δ ----------------------------------------------------------------------------
    if "sweep" in sections:
        bound = sc.inferred_bound()
        with torch.no_grad():
            start = time.perf_counter()
            vertex = worst_successor_value(sc, sc.value, bound, states, task)
            vertex_seconds = time.perf_counter() - start
            start = time.perf_counter()
            refined = worst_successor_value(sc, sc.value, bound, states, task, refine_steps=4)
            refined_seconds = time.perf_counter() - start
        print(f"\nrefinement over δ (4 steps, all {states.shape[0]} states; one call each: vertex "
              f"{vertex_seconds:.2f} s, refined {refined_seconds:.2f} s, ratio {refined_seconds / vertex_seconds:.2f})")
        print(f"{'δ':>6} {'vertex keeps':>12} {'refined keeps':>13} {'changed':>8}")
        for level in (0.0, 0.1, 0.2, 0.3, 0.4, 0.5):
            keeps, keeps_refined = int((vertex >= level).sum()), int((refined >= level).sum())
            print(f"{level:>6g} {keeps:>12} {keeps_refined:>13} {keeps - keeps_refined:>8}")
        lowered = vertex - refined
        print(f"  values lowered by > 1e-6: {int((lowered > 1e-6).sum())}, by > 0.01: {int((lowered > 0.01).sum())}, "
              f"max {float(lowered.max()):.3g}")

    if "relinearisation" not in sections:
        return
    # ---- re-linearisation -------------------------------------------------------------------------
    failing = QPFilter(sc, sc.value, sc.fallback, level=args.level)(states, task).intervened
    rows = failing.nonzero(as_tuple=True)[0]
    print(f"\nQP re-linearisation (statuses of the {rows.numel()} rows the task action fails; time on all states "
          f"and on those rows only)")
    print(f"{'rounds':>6} {'float64 lin.':>12} {'projected':>9} {'rejected':>8} {'infeasible':>10} {'time s':>8} "
          f"{'cost ratio':>10} {'rows s':>8} {'rows ratio':>10}")
    base_seconds = base_rows = None
    for float64 in (False, True):
        for rounds in (0, 1, 2, 3):
            f = QPFilter(sc, sc.value, sc.fallback, level=args.level, relinearisations=rounds,
                         float64_linearisation=float64)
            with torch.no_grad():
                out = f(states, task)
                seconds = median_seconds(lambda: f(states, task), args.repeats)
                rows_seconds = median_seconds(lambda: f(states[rows], task[rows]), 3 * args.repeats)
            base_seconds = base_seconds or seconds
            base_rows = base_rows or rows_seconds
            c = counts(out.status)
            print(f"{rounds:>6} {str(float64):>12} {c.get('PROJECTED', 0):>9} {c.get('QP_REJECTED', 0):>8} "
                  f"{c.get('QP_INFEASIBLE', 0):>10} {seconds:>8.3f} {seconds / base_seconds:>10.2f} "
                  f"{rows_seconds:>8.3f} {rows_seconds / base_rows:>10.2f}")


if __name__ == "__main__":
    main()
