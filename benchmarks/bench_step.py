"""One closed-loop step of the vehicle–pedestrian scenario for N states: torch twin vs ``casadi.Function.map``
vs a per-sample CasADi loop.

The step is one CasADi Function built from the scenario's own Functions,
``step_all(z, u_e, u_o) -> (z', g(z'), inside)``: the joint step F (dynamics and belief update), the margin
g at z', and the Inference Hypothesis u_o ∈ Û(z) at the default thresholds. It is evaluated (a) by its
torch twin (``toolbox.symbolic.lowering.lower``) on (N, ·) tensors, (b) by ``step_all.map(N)`` on numpy
arrays, (c) by calling ``step_all`` once per sample on a subsample, scaled up to N.

Run: ``python benchmarks/bench_step.py`` (with the package installed, ``pip install -e .``);
``--compile`` also times the twin fused by ``torch.compile`` (as ``TOOLBOX_COMPILE=1``; ~40 s to compile).
Times are medians over repeats; the ratios are of medians measured in this one run. The eager twin is
memory-bound (one (N,) tensor per SX instruction), so it suffers more than map from other jobs on the cores.
"""

import argparse
import statistics
import time

import casadi as ca
import numpy as np
import torch

from toolbox.scenarios.vehicle_pedestrian import VehiclePedestrian
from toolbox.symbolic.lowering import lower


def build_step_all(scenario: VehiclePedestrian) -> ca.Function:
    """(z, u_e, u_o) -> (z', g(z'), inside): F (paper eq. 3), the margin g, and u_o ∈ Û(z) (paper eq. 5)."""
    system, h = scenario.system, scenario.system.hypotheses
    z = ca.SX.sym("z", system.state_dim)
    u_e = ca.SX.sym("u_e", system.ego.control_dim)
    u_o = ca.SX.sym("u_o", system.opponent.control_dim)
    (z_next,) = system.joint_step().call([z, u_e, u_o])
    g_next = scenario.margin_function.call([z_next])[0]
    n = system.physical_dim
    (inside,) = h.inferred_bound_contains().call([z[n:], z[:n], u_o, ca.DM(h.thresholds)])
    return ca.Function("step_all", [z, u_e, u_o], [z_next, g_next, inside], ["z", "u_e", "u_o"],
                       ["z_next", "g", "inside"])


COMPILED = "(a') torch twin compiled, float64"


def interleaved_medians(functions, repeats: int) -> list[float]:
    """Median wall time of each function, timed round-robin so that all see the same load on shared cores."""
    for fn in functions:  # warm-up
        fn()
    times = [[] for _ in functions]
    for _ in range(repeats):
        for fn, record in zip(functions, times):
            start = time.perf_counter()
            fn()
            record.append(time.perf_counter() - start)
    return [statistics.median(record) for record in times]


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=20_000, help="N states per step")
    parser.add_argument("--loop", type=int, default=500, help="samples evaluated by the per-sample loop")
    parser.add_argument("--repeats", type=int, default=7, help="timed repeats of each method, round-robin")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--compile", action="store_true", help="also time the torch.compile'd twin (float64)")
    args = parser.parse_args()
    torch.set_num_threads(1)

    scenario = VehiclePedestrian(dtype=torch.float64)
    rng = np.random.default_rng(args.seed)
    N = args.batch
    z = scenario.sample_initial_states(N, rng).states.numpy()
    u_e = rng.uniform(-6.0, 4.0, (N, 2))
    u_o = rng.uniform([-0.75, -8.0], [0.75, 2.0], (N, 2))

    step_all = build_step_all(scenario)
    twin = lower(step_all)
    mapped = step_all.map(N)
    print(f"step_all: {step_all.n_instructions()} SX instructions; N = {N}; torch threads = {torch.get_num_threads()}")

    tensors64 = [torch.from_numpy(np.ascontiguousarray(a)) for a in (z, u_e, u_o)]
    tensors32 = [t.float() for t in tensors64]
    columns = [np.ascontiguousarray(a.T) for a in (z, u_e, u_o)]  # CasADi's map takes (rows, N)

    # agreement first, so the timings compare like with like
    expected = [np.asarray(y).T for y in mapped(*columns)]
    for got, want, name in zip(twin(*tensors64), expected, step_all.name_out()):
        np.testing.assert_allclose(got.numpy(), want, rtol=1e-12, atol=1e-14, err_msg=name)
    n_loop = min(args.loop, N)
    for i in range(0, n_loop, max(n_loop // 10, 1)):
        row = step_all(z[i], u_e[i], u_o[i])
        np.testing.assert_allclose(np.asarray(row[0]).ravel(), expected[0][i], rtol=1e-12, atol=1e-14)

    def loop():
        for i in range(n_loop):
            step_all(z[i], u_e[i], u_o[i])

    methods = {  # label → (callable, states it evaluates)
        "(a) torch twin, float64": (lambda: twin(*tensors64), N),
        "(a) torch twin, float32": (lambda: twin(*tensors32), N),
        "(b) casadi Function.map(N), float64": (lambda: mapped(*columns), N),
        f"(c) per-sample casadi loop, {n_loop} scaled to N": (loop, n_loop),
    }
    if args.compile:
        compiled = lower(step_all, compile=True)
        start = time.perf_counter()
        for got, want in zip(compiled(*tensors64), expected):
            np.testing.assert_allclose(got.numpy(), want, rtol=1e-12, atol=1e-14)
        print(f"torch.compile of the twin took {time.perf_counter() - start:.0f} s")
        methods[COMPILED] = (lambda: compiled(*tensors64), N)
    seconds = {label: t * N / n for (label, (_, n)), t in
               zip(methods.items(), interleaved_medians([fn for fn, _ in methods.values()], args.repeats))}
    twin64_s, twin32_s, map_s, loop_s = list(seconds.values())[:4]

    print(f"{'method':<44}{'per step (ms)':>14}{'per state (µs)':>16}")
    for label, t in seconds.items():
        print(f"{label:<44}{1e3 * t:>14.1f}{1e6 * t / N:>16.2f}")
    print(f"map / twin64 = {map_s / twin64_s:.1f}x   loop / twin64 = {loop_s / twin64_s:.0f}x   "
          f"twin64 / twin32 = {twin64_s / twin32_s:.2f}x   loop / map = {loop_s / map_s:.1f}x")
    if args.compile:
        print(f"map / compiled twin64 = {map_s / seconds[COMPILED]:.1f}x")
    print(f"target twin >= 10x faster than map: {'met' if map_s / twin64_s >= 10 else 'NOT met'} (eager float64)")


if __name__ == "__main__":
    main()
