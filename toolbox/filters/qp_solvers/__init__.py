"""Solvers for the projection QP behind the optimisation-type safety filter.

Each of the B instances of a batch is the quadratic program

    u* = argmin_u ½‖u − u_ref‖²   s.t.   a·u ≥ c,   lo ≤ u ≤ hi,

the Euclidean projection of ``u_ref`` onto box ∩ halfspace (the ½ fixes the scale of the
multiplier λ of the halfspace; the minimiser is that of ‖u − u_ref‖²).

Shapes: ``u_ref`` (B, m), ``a`` (B, m), ``c`` (B,), ``lo`` and ``hi`` (m,) or (B, m); bounds may
be infinite. Three backends solve it, one module each beside the shared definitions (:mod:`.problem`: statuses, the typed
:class:`QPSolution`, settings, argument checks and the residual):

* :func:`solve_projection_exact` — exact, batched and loop-free in torch (any dtype/device),
  with :func:`project` / :class:`ProjectionQP` its differentiable twin (:mod:`.exact`);
* :func:`solve_projection_osqp` — OSQP 1.x, one setup reused across a per-instance loop;
* :func:`solve_projection_cvxpy` — cvxpy with Clarabel, a per-instance reference (both in :mod:`.reference`);

:func:`solve_projection` picks one by :class:`QPSolverSettings`, and :func:`solve_projection_small` (:mod:`.small`)
is the exact projection instance by instance in plain Python, the QP filter's path for a few rows.

Conventions shared by all backends: an infeasible instance (max over the box of a·u < c) gets
status ``INFEASIBLE``, multiplier NaN, and ``u`` = the box point maximising a·u that is closest to
``u_ref`` (u_i = hi_i where a_i > 0, lo_i where a_i < 0, clip(u_ref_i) where a_i = 0), which is
also the limit of clip(u_ref + λ a, lo, hi) as λ → ∞. An instance with a NaN anywhere, or an
infinite ``u_ref``, ``a`` or ``c``, gets status ``NAN_INPUT`` and NaN ``u``, multiplier and residual.
"""

from toolbox.filters.qp_solvers.dispatch import solve_projection
from toolbox.filters.qp_solvers.exact import ProjectionQP, project, solve_projection_exact
from toolbox.filters.qp_solvers.problem import BACKENDS, ITERATIVE_RESIDUAL_TOL, QPSolution, QPSolverSettings, QPStatus
from toolbox.filters.qp_solvers.reference import solve_projection_cvxpy, solve_projection_osqp
from toolbox.filters.qp_solvers.small import SMALL_BATCH_ROWS, solve_projection_small, solve_projection_small_unchecked

__all__ = [
    "QPStatus",
    "QPSolution",
    "QPSolverSettings",
    "BACKENDS",
    "ITERATIVE_RESIDUAL_TOL",
    "ProjectionQP",
    "project",
    "solve_projection",
    "solve_projection_exact",
    "solve_projection_osqp",
    "solve_projection_cvxpy",
    "solve_projection_small",
    "solve_projection_small_unchecked",
    "SMALL_BATCH_ROWS",
]
