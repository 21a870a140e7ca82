"""Per-QP time of the exact batched projection solver vs OSQP vs cvxpy (Clarabel).

Run: ``python benchmarks/bench_qp.py`` (with the package installed, ``pip install -e .``).
The exact solver runs on B = 20000 instances at once; OSQP and cvxpy loop over subsamples of
500 and 100 instances; all times are scaled to one QP. Also reports the single-instance (B = 1)
latency of the exact solver, the median over many calls.
"""

import argparse

import numpy as np
import torch

from toolbox.filters.qp_solvers import (
    QPStatus,
    solve_projection_cvxpy,
    solve_projection_exact,
    solve_projection_osqp,
)
from timing import median_seconds


def random_instances(rng: np.random.Generator, B: int, m: int = 2):
    """Mixed instances: inactive, active (with and without active box bounds) and infeasible."""
    u_ref = torch.tensor(rng.normal(0.0, 1.5, (B, m)))
    a = torch.tensor(rng.normal(size=(B, m)))
    lo = torch.tensor(-rng.uniform(0.5, 1.5, (B, m)))
    hi = torch.tensor(rng.uniform(0.5, 1.5, (B, m)))
    phi_0 = (a * torch.clamp(u_ref, lo, hi)).sum(1)
    phi_max = torch.where(a > 0, a * hi, a * lo).sum(1)
    c = phi_0 + torch.tensor(rng.uniform(-0.5, 1.2, B)) * (phi_max - phi_0)
    return u_ref, a, c, lo, hi


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=20_000, help="B for the exact batched solver")
    parser.add_argument("--osqp", type=int, default=500, help="instances solved by OSQP")
    parser.add_argument("--cvxpy", type=int, default=100, help="instances solved by cvxpy")
    parser.add_argument("--single-calls", type=int, default=2000, help="B = 1 exact calls timed")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    inputs = random_instances(np.random.default_rng(args.seed), args.batch)
    sub = lambda n: tuple(t[:n] for t in inputs)  # noqa: E731
    solve_projection_exact(*inputs)  # warm-up
    exact_s = median_seconds(lambda: solve_projection_exact(*inputs), repeats=15) / args.batch
    osqp_solution = solve_projection_osqp(*sub(args.osqp))  # warm-up (imports) and check
    osqp_s = median_seconds(lambda: solve_projection_osqp(*sub(args.osqp)), repeats=3) / args.osqp
    cvxpy_solution = solve_projection_cvxpy(*sub(args.cvxpy))
    cvxpy_s = median_seconds(lambda: solve_projection_cvxpy(*sub(args.cvxpy)), repeats=3) / args.cvxpy
    single = sub(1)
    for _ in range(50):
        solve_projection_exact(*single)
    single_s = median_seconds(lambda: solve_projection_exact(*single), repeats=args.single_calls)

    exact = solve_projection_exact(*inputs)
    for name, other in (("osqp", osqp_solution), ("cvxpy", cvxpy_solution)):
        n = len(other.status)
        agree = torch.equal(other.status, exact.status[:n])
        err = (other.u - exact.u[:n]).abs().max().item()
        print(f"check {name:>5}: statuses agree={agree}, max |u - u_exact| = {err:.1e}, failures = {other.n_failures}")
    counts = {s.name: int((exact.status == s).sum()) for s in QPStatus}
    print(f"exact statuses on B={args.batch}: {counts}")
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, float64, m=2")
    print(f"{'solver':<32}{'median per QP':>16}")
    print(f"{f'exact batched (B={args.batch})':<32}{exact_s * 1e6:>13.3f} us")
    print(f"{f'osqp loop ({args.osqp} instances)':<32}{osqp_s * 1e6:>13.1f} us")
    print(f"{f'cvxpy/Clarabel ({args.cvxpy} instances)':<32}{cvxpy_s * 1e6:>13.1f} us")
    print(f"{'exact single instance (B=1)':<32}{single_s * 1e6:>13.1f} us")
    print(f"ratio osqp / exact batched : {osqp_s / exact_s:10.0f}x  (target >= 20x)")
    print(f"ratio cvxpy / exact batched: {cvxpy_s / exact_s:10.0f}x")
    print(f"ratio osqp / exact B=1     : {osqp_s / single_s:10.2f}x")


if __name__ == "__main__":
    main()
