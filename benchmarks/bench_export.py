"""Latency of the compiled switch decision (generated C, one state, one core) next to the Python one-state call.

Side by side in one run, state by state: for each of N P_0 states (with the task action), the C function
``toolbox_switch_decide`` through ctypes, then ``flt.filter(z, u)`` (the certified filter's one-state call,
the CasADi fast path), each the median of ``--repeats`` calls. Prints the medians over the states, overall
and by the decision's status, and their ratio; the ctypes call overhead alone (``toolbox_switch_identity``)
is printed too.

    OMP_NUM_THREADS=1 python benchmarks/bench_export.py [--scenario vehicle_pedestrian] [--n 200] [--repeats 5]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time

import numpy as np
import torch

from toolbox import scenarios
from toolbox.deploy.codegen import export_switch, load_compiled
from toolbox.filters import FilterStatus, make_filter


def _median_call(call, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        call()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="vehicle_pedestrian")
    parser.add_argument("--level", type=float, default=0.1)
    parser.add_argument("--n", type=int, default=200, help="P_0 states (default 200)")
    parser.add_argument("--repeats", type=int, default=5, help="calls per state and path (median)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=None, help="export directory (default: a temporary one)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)

    sc = scenarios.get(args.scenario)
    flt = make_filter(sc, "switch", level=args.level)
    with tempfile.TemporaryDirectory() as scratch:
        out = args.out or scratch
        start = time.perf_counter()
        export_switch(flt, out)
        exported = time.perf_counter() - start
        start = time.perf_counter()
        compiled = load_compiled(out)
        built = time.perf_counter() - start
        print(f"export {exported:.1f} s, compile {built:.1f} s ({compiled.path.name})")

        states = sc.sample_initial_states(args.n, args.seed).states
        task_actions = sc.task_policy(states)
        decide, pointers, (z_buffer, u_buffer, _, status_buffer, _) = compiled.raw_decide
        identity = compiled.identity_call
        rows: list[tuple[int, float, float]] = []
        overhead = []
        with torch.no_grad():
            flt.filter(states[0], task_actions[0])  # builds the one-state evaluator
            for z, u in zip(states, task_actions):
                z_buffer[:] = z.to(torch.float64).numpy()
                u_buffer[:] = u.to(torch.float64).numpy()
                t_c = _median_call(lambda: decide(*pointers), args.repeats)
                status = int(status_buffer[0])
                t_py = _median_call(lambda: flt.filter(z, u), args.repeats)
                overhead.append(_median_call(identity, args.repeats))
                rows.append((status, t_c, t_py))

    def report(label: str, selected: list[tuple[int, float, float]]) -> None:
        if not selected:
            return
        c = statistics.median(r[1] for r in selected) * 1e6
        py = statistics.median(r[2] for r in selected) * 1e6
        print(f"{label:<22} n={len(selected):>5}  compiled C {c:9.1f} µs   Python flt.filter {py:9.1f} µs   "
              f"ratio {py / c:6.2f}×")

    print(f"{args.scenario}, δ = {args.level}, {len(rows)} P_0 states with the task action, median of "
          f"{args.repeats} calls each, one thread")
    report("all", rows)
    for status in sorted({r[0] for r in rows}):
        report(FilterStatus(status).name.lower(), [r for r in rows if r[0] == status])
    print(f"ctypes call overhead (toolbox_switch_identity): {statistics.median(overhead) * 1e6:.2f} µs")
    print(f"compiled C per-state p90: {np.percentile([r[1] for r in rows], 90) * 1e6:.1f} µs")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
