"""The iterative reference backends of the projection QP: OSQP 1.x and cvxpy with Clarabel, instance by instance."""

from __future__ import annotations

import math

import numpy as np
import torch

from toolbox.filters.qp_solvers.problem import (ITERATIVE_RESIDUAL_TOL, ProjectionInputs, QPSolution, QPStatus,
                                                box_maximiser, constraint_residual, downgrade_inaccurate,
                                                nonfinite_rows, validated_inputs)

__all__ = ["solve_projection_osqp", "solve_projection_cvxpy"]


def _numpy_inputs(x: ProjectionInputs):
    return tuple(t.detach().to(device="cpu", dtype=torch.float64).numpy() for t in x)


def _assemble(x: ProjectionInputs, u, lam, status, backend: str, residual_tol: float) -> QPSolution:
    """Wraps per-instance numpy results; residuals are recomputed here for every instance."""
    like = x.u_ref
    u = torch.as_tensor(u, dtype=like.dtype, device=like.device)
    lam = torch.as_tensor(lam, dtype=like.dtype, device=like.device)
    status = torch.as_tensor(status, dtype=torch.int64, device=like.device)
    with torch.no_grad():
        x = ProjectionInputs(*(t.detach() for t in x))
        residual = constraint_residual(u, x)
        residual = torch.where(torch.isnan(u).any(1), math.nan, residual)
        status = downgrade_inaccurate(status, u, residual, x, residual_tol)
    return QPSolution(u=u, status=status, multiplier=lam, residual=residual, backend=backend)


def _empty_results(x: ProjectionInputs):
    B, m = x.u_ref.shape
    u = np.full((B, m), np.nan)
    lam = np.full(B, np.nan)
    status = np.full(B, int(QPStatus.NAN_INPUT), dtype=np.int64)
    solvable = ~nonfinite_rows(x).cpu().numpy()
    infeasible_u = box_maximiser(*(t.detach() for t in (x.u_ref, x.a, x.lo, x.hi)))
    return u, lam, status, solvable, infeasible_u.to("cpu", torch.float64).numpy()


def solve_projection_osqp(
    u_ref,
    a,
    c,
    lo,
    hi,
    *,
    eps_abs: float = 1e-10,
    eps_rel: float = 1e-10,
    max_iter: int = 100_000,
    polish: bool = True,
    verbose: bool = False,
    residual_tol: float = ITERATIVE_RESIDUAL_TOL,
) -> QPSolution:
    """Solves each instance with OSQP 1.x, reusing one setup (updates of q, l, u and A's values).

    The problem is min ½uᵀIu − u_refᵀu s.t. [c/‖a‖; lo] ≤ [aᵀ/‖a‖; I] u ≤ [∞; hi]; λ = −y₀/‖a‖.
    Settings are pinned for reproducibility: the given eps_abs / eps_rel / max_iter / polish /
    verbose, no warm start between instances, and a fixed adaptive-rho interval (OSQP's
    default interval depends on wall-clock setup time). Statuses: solved → OPTIMAL, solved
    inaccurate → INACCURATE, primal infeasible → INFEASIBLE (u = the box maximiser, see the
    module docstring), anything else → SOLVER_ERROR (u NaN); ``n_failures`` counts them.

    Args:
        u_ref: (B, m) reference actions, as in `solve_projection_exact`.
        a: (B, m) halfspace normals.
        c: (B,) halfspace offsets (a·u ≥ c).
        lo: (m,) or (B, m) lower corners of the box.
        hi: (m,) or (B, m) upper corners of the box.
        eps_abs: OSQP absolute tolerance.
        eps_rel: OSQP relative tolerance.
        max_iter: OSQP ADMM iteration cap.
        polish: OSQP solution polishing.
        verbose: OSQP's own progress output. With it off, OSQP 1.x's C library still prints "Polishing
            not needed" (to the process's stdout) where polishing finds no active set; the toolbox does
            not redirect the process-wide file descriptor 1 around the solve (unsafe beside other
            threads): pass ``polish=False`` for a silent solve.
        residual_tol: relative residual above which OPTIMAL becomes INACCURATE.

    Returns:
        The :class:`QPSolution` (backend "osqp"), in u_ref's dtype and device.
    """
    import osqp
    import scipy.sparse as sparse

    x = validated_inputs(u_ref, a, c, lo, hi)
    r_np, a_np, c_np, lo_np, hi_np = _numpy_inputs(x)
    u, lam, status, solvable, infeasible_u = _empty_results(x)
    m = r_np.shape[1]
    P = sparse.identity(m, format="csc")
    indptr = np.arange(0, 2 * m + 1, 2)
    indices = np.stack([np.zeros(m, dtype=np.int64), 1 + np.arange(m)], axis=1).ravel()
    a_values = np.ones(2 * m)  # column j of [aᵀ; I] stores (a_j, 1), zeros kept explicitly
    # pinned for reproducibility: no warm start, a fixed adaptive-rho interval (the default depends on setup time)
    settings = dict(eps_abs=eps_abs, eps_rel=eps_rel, max_iter=max_iter, polishing=polish, verbose=bool(verbose),
                    warm_starting=False, adaptive_rho_interval=25)
    solver = None
    for b in np.flatnonzero(solvable):
        norm = float(np.linalg.norm(a_np[b])) or 1.0  # unit-norm halfspace row: better OSQP scaling
        a_values[0::2] = a_np[b] / norm
        lower = np.concatenate([c_np[b : b + 1] / norm, lo_np[b]])
        upper = np.concatenate([[np.inf], hi_np[b]])
        try:
            if solver is None:
                A = sparse.csc_matrix((a_values.copy(), indices, indptr), shape=(m + 1, m))
                solver = osqp.OSQP()
                solver.setup(P, -r_np[b], A, lower, upper, **settings)
            else:
                solver.update(q=-r_np[b], l=lower, u=upper, Ax=a_values.copy())
            result = solver.solve(raise_error=False)
        except osqp.OSQPException:
            solver = None  # set up afresh for the next instance
            status[b] = QPStatus.SOLVER_ERROR
            continue
        code = result.info.status_val
        if code in (osqp.SolverStatus.OSQP_SOLVED, osqp.SolverStatus.OSQP_SOLVED_INACCURATE):
            u[b] = result.x
            lam[b] = -result.y[0] / norm
            solved = code == osqp.SolverStatus.OSQP_SOLVED
            status[b] = QPStatus.OPTIMAL if solved else QPStatus.INACCURATE
        elif code == osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE:
            u[b] = infeasible_u[b]
            status[b] = QPStatus.INFEASIBLE
        else:
            status[b] = QPStatus.SOLVER_ERROR
    return _assemble(x, u, lam, status, "osqp", residual_tol)


def _cvxpy_problem(m: int, lo_finite: np.ndarray, hi_finite: np.ndarray):
    """The parametrised (DPP) problem min ½‖u − u_ref‖² s.t. a·u ≥ c and the finite bounds, as (problem,
    variable, parameters by name, the halfspace constraint)."""
    import cvxpy as cp

    variable = cp.Variable(m)
    params = dict(u_ref=cp.Parameter(m), a=cp.Parameter(m), c=cp.Parameter())
    halfspace = params["a"] @ variable >= params["c"]
    constraints = [halfspace]
    if lo_finite.any():
        params["lo"] = cp.Parameter(int(lo_finite.sum()))
        constraints.append(variable[np.flatnonzero(lo_finite)] >= params["lo"])
    if hi_finite.any():
        params["hi"] = cp.Parameter(int(hi_finite.sum()))
        constraints.append(variable[np.flatnonzero(hi_finite)] <= params["hi"])
    objective = cp.Minimize(0.5 * cp.sum_squares(variable - params["u_ref"]))
    return cp.Problem(objective, constraints), variable, params, halfspace


def solve_projection_cvxpy(
    u_ref,
    a,
    c,
    lo,
    hi,
    *,
    tolerance: float = 1e-10,
    max_iter: int = 200,
    verbose: bool = False,
    residual_tol: float = ITERATIVE_RESIDUAL_TOL,
) -> QPSolution:
    """Reference solve of each instance with cvxpy and the Clarabel interior-point solver.

    One parametrised (DPP) problem min ½‖u − u_ref‖² s.t. a·u ≥ c, u ≥ lo, u ≤ hi is built per
    pattern of finite bounds and re-solved per instance; λ is the dual of a·u ≥ c. Statuses:
    optimal → OPTIMAL, optimal inaccurate → INACCURATE, infeasible → INFEASIBLE (u = the box
    maximiser, see the module docstring), anything else or a solver exception → SOLVER_ERROR.

    Args:
        u_ref: (B, m) reference actions, as in `solve_projection_exact`.
        a: (B, m) halfspace normals.
        c: (B,) halfspace offsets (a·u ≥ c).
        lo: (m,) or (B, m) lower corners of the box.
        hi: (m,) or (B, m) upper corners of the box.
        tolerance: Clarabel tol_gap_abs, tol_gap_rel, tol_feas, tol_infeas_abs, tol_infeas_rel.
        max_iter: Clarabel iteration cap.
        verbose: Clarabel's own output.
        residual_tol: relative residual above which OPTIMAL becomes INACCURATE.

    Returns:
        The :class:`QPSolution` (backend "cvxpy"), in u_ref's dtype and device.
    """
    import cvxpy as cp

    x = validated_inputs(u_ref, a, c, lo, hi)
    r_np, a_np, c_np, lo_np, hi_np = _numpy_inputs(x)
    u, lam, status, solvable, infeasible_u = _empty_results(x)
    m = r_np.shape[1]
    clarabel_settings = dict(tol_gap_abs=tolerance, tol_gap_rel=tolerance, tol_feas=tolerance, tol_infeas_abs=tolerance,
                             tol_infeas_rel=tolerance, max_iter=max_iter, verbose=bool(verbose))
    problems = {}
    for b in np.flatnonzero(solvable):
        lo_finite, hi_finite = np.isfinite(lo_np[b]), np.isfinite(hi_np[b])
        key = (lo_finite.tobytes(), hi_finite.tobytes())
        if key not in problems:
            problems[key] = _cvxpy_problem(m, lo_finite, hi_finite)
        problem, variable, params, halfspace = problems[key]
        params["u_ref"].value, params["a"].value, params["c"].value = r_np[b], a_np[b], c_np[b]
        if "lo" in params:
            params["lo"].value = lo_np[b][lo_finite]
        if "hi" in params:
            params["hi"].value = hi_np[b][hi_finite]
        try:
            problem.solve(solver=cp.CLARABEL, **clarabel_settings)
        except cp.error.SolverError:
            status[b] = QPStatus.SOLVER_ERROR
            continue
        if problem.status in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE):
            u[b] = variable.value
            lam[b] = float(halfspace.dual_value)
            status[b] = QPStatus.OPTIMAL if problem.status == cp.OPTIMAL else QPStatus.INACCURATE
        elif problem.status == cp.INFEASIBLE:
            u[b] = infeasible_u[b]
            status[b] = QPStatus.INFEASIBLE
        else:
            status[b] = QPStatus.SOLVER_ERROR
    return _assemble(x, u, lam, status, "cvxpy", residual_tol)
