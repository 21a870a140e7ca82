"""Latency and throughput of the safety filters on the 18-D vehicle–pedestrian scenario.

Run: ``python benchmarks/bench_filters.py`` (with the package installed, ``pip install -e .``).

* Online: the median time of one call on one state (B = 1), for a state whose task action is kept
  and for one that needs the QP (the switch filter overrides it instead): on the single-state fast
  path (``toolbox.filters.online``: CasADi's own evaluation, the MLP of V in torch), which the filters
  take by themselves at B = 1, and on the batched torch path (``online=False``) it replaces.
* Verification: states per second of one call on N = 20000 states (cvxpy on a subsample, scaled).
* Per QP: the exact batched solver, OSQP and cvxpy on the filter's own QP instances at those states,
  and the single-instance paths (plain-Python closed form, batched exact solver at B = 1).
* Exact fallback vs network fallback (issue 9): the switch filter with π^shield = the max–min over
  E(z) ∪ {network} against the network alone, batched (N states) and at one state, as ratios; and the
  gameplay filter's one-state latency (``--skip-fallback`` leaves this section out).

The shipped networks are used if they exist; otherwise freshly initialised V and π^shield
(width 128, depth 3, on "belief_features") stand in, which the output says. δ defaults to the
median worst-case value at the task action, so that about half of the states go to the QP.
"""

import argparse
import time

import numpy as np
import torch

import toolbox.scenarios as scenarios
from toolbox.filters import (FilterStatus, GameplayFilter, GameplaySettings, MaxMinFallback, QPFilter,
                             QPSolverSettings, SwitchFilter)
from toolbox.filters.online import OnlineBackendCache
from toolbox.filters.qp_solvers import solve_projection_small
from toolbox.filters.qp_solvers import solve_projection_cvxpy, solve_projection_exact, solve_projection_osqp
from toolbox.networks import NetworkSpec, PolicyNetwork, ValueNetwork
from timing import median_seconds


def networks(sc, seed: int):
    """(V, π^shield, description): the shipped networks, or fresh ones if none are shipped."""
    try:
        return sc.value, sc.fallback, "shipped networks"
    except FileNotFoundError:
        pass
    torch.manual_seed(seed)
    features = sc.feature_function("belief_features")
    d = int(features(torch.zeros(1, sc.state_dim, dtype=sc.dtype)).shape[-1])
    low, high = tuple(sc.ego_control_low.tolist()), tuple(sc.ego_control_high.tolist())
    value = ValueNetwork(NetworkSpec("value", "belief_features", d, 1, width=128, depth=3), features)
    fallback = PolicyNetwork(NetworkSpec("policy", "belief_features", d, sc.ego_control_dim, width=128, depth=3,
                                         action_low=low, action_high=high), features)
    for module in (value, fallback):
        module.to(sc.dtype).eval().requires_grad_(False)
    return value, fallback, "NO shipped networks: freshly initialised V and π^shield (width 128, depth 3)"


def make_filters(sc, value, fallback, level: float, *, online: bool) -> dict:
    """The benchmarked filters; ``online=False`` keeps them on the batched path at B = 1 too."""
    return {
        "switch": SwitchFilter(sc, value, fallback, level=level, online=online),
        "QP exact": QPFilter(sc, value, fallback, level=level, online=online),
        "QP OSQP": QPFilter(sc, value, fallback, level=level, solver=QPSolverSettings(backend="osqp"), online=online),
        "QP cvxpy": QPFilter(sc, value, fallback, level=level, solver=QPSolverSettings(backend="cvxpy"),
                             online=online),
    }


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--states", type=int, default=20_000, help="N for throughput")
    parser.add_argument("--cvxpy-states", type=int, default=1_000, help="states for the cvxpy filter throughput")
    parser.add_argument("--online-calls", type=int, default=500, help="B = 1 calls timed per filter (>= 200)")
    parser.add_argument("--osqp-qps", type=int, default=2_000, help="QP instances timed for OSQP")
    parser.add_argument("--cvxpy-qps", type=int, default=200, help="QP instances timed for cvxpy")
    parser.add_argument("--level", type=float, default=None, help="δ (default: median worst-case value)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--skip-fallback", action="store_true", help="leave out the exact-fallback section")
    parser.add_argument("--only-fallback", action="store_true", help="run only the exact-fallback section")
    args = parser.parse_args()
    if args.online_calls < 200:
        parser.error("--online-calls must be >= 200")
    torch.set_num_threads(args.threads)

    sc = scenarios.get("vehicle_pedestrian")
    value, fallback, source = networks(sc, args.seed)
    states = sc.sample_initial_states(args.states, np.random.default_rng(args.seed)).states
    task = sc.task_policy(states)
    with torch.no_grad():
        worst = SwitchFilter(sc, value, fallback, level=0.0)(states, task).value
    level = float(worst.median()) if args.level is None else args.level
    print(f"vehicle_pedestrian, {source}; {sc.dtype}, torch {torch.__version__}, {torch.get_num_threads()} thread(s)")
    print(f"δ = {level:.4g}" + (" (median worst-case value at the task action)" if args.level is None else ""))

    if not args.skip_fallback:
        bench_exact_fallback(sc, value, fallback, states, task, args.online_calls)
    if args.only_fallback:
        return

    filters = make_filters(sc, value, fallback, level, online=True)

    # ---- throughput (verification) ---------------------------------------------------------------
    print("\nthroughput, one call on N states")
    outputs = {}
    for name, f in filters.items():
        n = min(args.cvxpy_states, args.states) if name == "QP cvxpy" else args.states
        f(states[:64], task[:64])  # warm-up (imports, first-call setup)
        start = time.perf_counter()
        outputs[name] = f(states[:n], task[:n])
        seconds = time.perf_counter() - start
        counts = {s.name: int((outputs[name].status == s).sum()) for s in FilterStatus}
        counts = {k: v for k, v in counts.items() if v}
        print(f"  {name:<9} N={n:<6} {seconds:8.2f} s  {n / seconds:9.0f} states/s   {counts}")
    exact_out, osqp_out = outputs["QP exact"], outputs["QP OSQP"]
    agree = torch.equal(exact_out.status, osqp_out.status)
    diff = (exact_out.actions - osqp_out.actions).abs().max().item()
    print(f"  exact vs OSQP filter: statuses agree={agree}, max |Δu| = {diff:.1e}")

    # ---- per QP, on the filter's own instances ---------------------------------------------------
    problem = filters["QP exact"].projection_problem(states, task)
    inputs = (problem.u_ref, problem.a, problem.c, problem.lo, problem.hi)
    P = problem.rows.numel()
    sub = lambda n: tuple(t[:n] for t in inputs[:3]) + inputs[3:]  # noqa: E731
    solve_projection_exact(*inputs)
    exact_s = median_seconds(lambda: solve_projection_exact(*inputs), repeats=7) / P
    n_osqp, n_cvxpy = min(args.osqp_qps, P), min(args.cvxpy_qps, P)
    solve_projection_osqp(*sub(8))
    osqp_s = median_seconds(lambda: solve_projection_osqp(*sub(n_osqp)), repeats=3) / n_osqp
    solve_projection_cvxpy(*sub(4))
    cvxpy_s = median_seconds(lambda: solve_projection_cvxpy(*sub(n_cvxpy)), repeats=1) / n_cvxpy
    one = sub(1)
    small_s = median_seconds(lambda: solve_projection_small(*one), repeats=2000)
    exact_one_s = median_seconds(lambda: solve_projection_exact(*one), repeats=500)
    print(f"\nper QP, on the {P} QPs of the N={args.states} batch (m_e = {sc.ego_control_dim}, {sc.dtype})")
    print(f"  exact batched (B={P}):        {exact_s * 1e6:9.3f} us")
    print(f"  OSQP loop ({n_osqp} QPs):          {osqp_s * 1e6:9.1f} us   = {osqp_s / exact_s:6.0f} x exact batched")
    print(f"  cvxpy/Clarabel ({n_cvxpy} QPs):     {cvxpy_s * 1e6:9.1f} us   = {cvxpy_s / exact_s:6.0f} x exact batched"
          f", {cvxpy_s / osqp_s:.1f} x OSQP")
    print(f"  exact batched solver, B=1:     {exact_one_s * 1e6:9.1f} us")
    print(f"  plain-Python closed form, B=1: {small_s * 1e6:9.1f} us   (the QP filter's online path)")

    # ---- online latency (one state) --------------------------------------------------------------
    status = exact_out.status
    kept = int((status == FilterStatus.TASK).nonzero()[0])
    projected_rows = (status == FilterStatus.PROJECTED).nonzero()
    projected = int(projected_rows[0]) if projected_rows.numel() else int((status != FilterStatus.TASK).nonzero()[0])
    print(f"\nonline latency, one state (median of {args.online_calls} calls; cvxpy: of {args.online_calls // 4})")
    print(f"  {'':<9} {'fast path':^25} {'batched path (online=False)':^27}")
    print(f"  {'':<9} {'task kept':>12} {'needs QP':>12} {'task kept':>13} {'needs QP':>12}")
    latency = {}
    batched_filters = make_filters(sc, value, fallback, level, online=False)
    for name, f in filters.items():
        row = []
        for flt in (f, batched_filters[name]):
            for i in (kept, projected):
                z1, u1 = states[i:i + 1], task[i:i + 1]
                for _ in range(5):
                    flt(z1, u1)
                calls = args.online_calls if name != "QP cvxpy" else args.online_calls // 4
                row.append(median_seconds(lambda: flt(z1, u1), repeats=calls))
        latency[name] = row
        print(f"  {name:<9} {row[0] * 1e3:9.3f} ms {row[1] * 1e3:9.3f} ms {row[2] * 1e3:10.3f} ms "
              f"{row[3] * 1e3:9.3f} ms")

    z1, u1 = states[projected:projected + 1], task[projected:projected + 1]
    cache = OnlineBackendCache()

    def bind():
        return cache.bind(sc, value, filters["QP exact"].bound, fallback, z1, u1)

    backend = bind()
    worst, k = backend.worst_case(u1[0])
    print("  where one fast-path QP-filter call goes (successors once per state; V's check at u_task and u*,")
    print(f"  its gradient at ū; K = {backend.candidates.shape[0]} candidates, {int(backend.mask.sum())} valid, "
          f"{backend.valid.size} distinct here):")
    parts = {
        "F, φ: opponent part, once per state": median_seconds(bind, repeats=500),
        "F, φ: ego part + MLP, per check": median_seconds(lambda: backend.worst_case(u1[0]), repeats=500),
        "∇_u V∘F (CasADi J, autograd MLP)": median_seconds(lambda: backend.value_and_slope(u1[0], k), repeats=500),
        "projection QP (closed form)": small_s,
        "π^shield (when it acts)": median_seconds(lambda: backend.fallback(np.array([0])), repeats=500),
    }
    for name, seconds in parts.items():
        print(f"    {name:<38} {seconds * 1e3:7.3f} ms")
    bound = sc.inferred_bound()
    with torch.no_grad():
        candidates, mask = bound.candidates(z1)
        successors = sc.successors(z1, u1, candidates)[0][mask[0]]
        parts = {
            "bound candidates Û(z)": median_seconds(lambda: bound.candidates(z1), repeats=100),
            f"successors F(z, u, u_o^k), K={successors.shape[0]}": median_seconds(
                lambda: sc.successors(z1, u1, candidates), repeats=100),
            "V on the K successors": median_seconds(lambda: value(successors), repeats=100),
        }
    print("  the batched path's parts at B = 1 (torch twins; it evaluates them at u_task, ū and u*):")
    for name, seconds in parts.items():
        print(f"    {name:<38} {seconds * 1e3:7.3f} ms")
    target = latency["QP exact"][1]
    verdict = "meets" if target < 1e-3 else "misses"
    print(f"\nonline QP-filter call {target * 1e3:.3f} ms (batched path {latency['QP exact'][3] * 1e3:.2f} ms): "
          f"{verdict} the 1 ms target; switch {max(latency['switch'][:2]) * 1e3:.3f} ms; "
          f"exact batched QP is {osqp_s / exact_s:.0f}x faster per QP than OSQP (target >= 20x)")


def bench_exact_fallback(sc, value, network, states, task, online_calls: int) -> None:
    """Extra cost of the exact fallback over the network fallback, and the gameplay filter's latency (δ = 0)."""
    bound = sc.inferred_bound()
    shield = MaxMinFallback(sc, value, bound, network)
    switch_net = SwitchFilter(sc, value, network, level=0.0, bound=bound)
    switch_exact = SwitchFilter(sc, value, shield, level=0.0, bound=bound)
    gameplay = GameplayFilter(sc, value, shield, level=0.0, bound=bound, settings=GameplaySettings())
    n = states.shape[0]
    print(f"\nexact fallback vs network fallback (switch filter, δ = 0, N = {n} P_0 states)")
    for f in (switch_net, switch_exact, gameplay):
        f(states[:64], task[:64])  # warm-up
    with torch.no_grad():
        t_net = median_seconds(lambda: switch_net(states, task), repeats=3)
        t_exact = median_seconds(lambda: switch_exact(states, task), repeats=3)
        out = switch_net(states, task)
        fallback_rows = out.intervened.nonzero()[:, 0]
        z_fb = states[fallback_rows]
        t_pol_net = median_seconds(lambda: network(z_fb), repeats=3)
        t_pol_exact = median_seconds(lambda: shield(z_fb), repeats=3)
        t_game = median_seconds(lambda: gameplay(states, task), repeats=1)
        game = gameplay(states, task)
    share = fallback_rows.numel() / n
    print(f"  one filter call on N states: network fallback {t_net:7.3f} s, exact {t_exact:7.3f} s "
          f"= {t_exact / t_net:5.2f} x  ({100 * share:.2f} % of the states fall back)")
    print(f"  π^shield alone on the {fallback_rows.numel()} fallback states: network {t_pol_net * 1e3:8.2f} ms, "
          f"exact {t_pol_exact * 1e3:8.2f} ms = {t_pol_exact / t_pol_net:6.1f} x "
          f"({t_pol_exact / max(fallback_rows.numel(), 1) * 1e6:.0f} us per fallback state)")
    counts = {s.name: int((game.status == s).sum()) for s in FilterStatus if bool((game.status == s).any())}
    print(f"  gameplay filter (H = {gameplay.settings.horizon}, gate band {gameplay.settings.gate_band:g}): "
          f"{t_game:7.3f} s = {t_game / t_net:5.2f} x the switch filter with the network fallback   {counts}")
    fb = int(fallback_rows[0])
    kept = int((~out.intervened).nonzero()[0, 0])
    gated_rows = ((out.value >= 0) & (out.value < gameplay.settings.gate_band)).nonzero()[:, 0]
    gated = int(gated_rows[0]) if gated_rows.numel() else kept
    calls = max(online_calls // 5, 40)
    print(f"  one state (median of {calls} calls; the switch filter's check on its CasADi fast path)")
    rows = {}
    for name, f, i in (("switch, network fallback", switch_net, fb), ("switch, exact fallback", switch_exact, fb),
                       ("π^shield network alone", None, fb), ("π^shield exact alone", None, fb),
                       ("gameplay, task kept, no game", gameplay, kept), ("gameplay, game played", gameplay, gated),
                       ("gameplay, falls back", gameplay, fb)):
        z1, u1 = states[i], task[i]
        if f is None:
            policy = network if "network" in name else shield
            call = lambda: policy(z1[None])  # noqa: E731
        else:
            call = lambda: f(z1, u1)  # noqa: E731
        for _ in range(3):
            call()
        rows[name] = median_seconds(call, repeats=calls)
        print(f"    {name:<30} {rows[name] * 1e3:8.3f} ms")
    print(f"  one state, switch filter: exact / network fallback = "
          f"{rows['switch, exact fallback'] / rows['switch, network fallback']:.1f} x where it falls back")


if __name__ == "__main__":
    main()
