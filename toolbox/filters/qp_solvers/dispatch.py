"""The projection QP solved by the backend its settings name."""

from __future__ import annotations

from toolbox.filters.qp_solvers.exact import project
from toolbox.filters.qp_solvers.problem import ITERATIVE_RESIDUAL_TOL, QPSolution, QPSolverSettings
from toolbox.filters.qp_solvers.reference import solve_projection_cvxpy, solve_projection_osqp

__all__ = ["solve_projection"]


def solve_projection(u_ref, a, c, lo, hi, settings: QPSolverSettings | None = None) -> QPSolution:
    """Solves the batched projection QP with the backend chosen in ``settings``.

    Args:
        u_ref: (B, m) reference actions, as in `solve_projection_exact`.
        a: (B, m) halfspace normals.
        c: (B,) halfspace offsets (a·u ≥ c).
        lo: (m,) or (B, m) lower corners of the box.
        hi: (m,) or (B, m) upper corners of the box.
        settings: backend and tolerances; None means ``QPSolverSettings()`` (exact).

    Returns:
        The :class:`QPSolution`; for "exact" it is differentiable in u (via :func:`project`).
    """
    settings = QPSolverSettings() if settings is None else settings
    if not isinstance(settings, QPSolverSettings):
        raise ValueError(f"settings must be a QPSolverSettings, got {type(settings).__name__}")
    if settings.backend == "exact":
        return project(u_ref, a, c, lo, hi, residual_tol=settings.residual_tol)
    tol = ITERATIVE_RESIDUAL_TOL if settings.residual_tol is None else settings.residual_tol
    if settings.backend == "osqp":
        return solve_projection_osqp(
            u_ref, a, c, lo, hi,
            eps_abs=settings.tolerance,
            eps_rel=settings.tolerance,
            max_iter=settings.max_iter,
            polish=settings.polish,
            verbose=settings.verbose,
            residual_tol=tol,
        )
    return solve_projection_cvxpy(
        u_ref, a, c, lo, hi, tolerance=settings.tolerance, max_iter=settings.max_iter, verbose=settings.verbose,
        residual_tol=tol
    )
