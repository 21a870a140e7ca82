"""The projection QP's shared definitions: statuses, the typed solution, settings, and the argument checks, residual
and conventions every backend applies (see :mod:`toolbox.filters.qp_solvers`)."""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import NamedTuple

import torch

__all__ = ["BACKENDS", "ITERATIVE_RESIDUAL_TOL", "QPStatus", "QPSolution", "QPSolverSettings", "ProjectionInputs",
           "validated_inputs", "nonfinite_rows", "constraint_residual", "downgrade_inaccurate", "box_maximiser",
           "default_exact_tol"]

BACKENDS = ("exact", "osqp", "cvxpy")
ITERATIVE_RESIDUAL_TOL = 1e-7  # accepted relative violation for OSQP / Clarabel solutions


class QPStatus(enum.IntEnum):
    """Outcome of one projection QP."""

    OPTIMAL = 0  # solved; residual within tolerance
    INFEASIBLE = 1  # box ∩ halfspace is empty
    SOLVER_ERROR = 2  # the backend failed (max_iter, numerical trouble, exception); u is NaN
    NAN_INPUT = 3  # an input of this instance is NaN (or u_ref, a, c infinite); u is NaN
    INACCURATE = 4  # a solution was returned but its residual exceeds the tolerance


@dataclass(frozen=True, eq=False)
class QPSolution:
    """Batched result of the projection QP.

    Attributes:
        u: (B, m) solutions u*.
        status: (B,) int64 codes of :class:`QPStatus`.
        multiplier: (B,) λ ≥ 0 of the halfspace a·u ≥ c for the objective ½‖u − u_ref‖²;
            NaN where infeasible, NaN input or solver error.
        residual: (B,) max constraint violation of ``u``, max(0, c − a·u, max_i(lo_i − u_i),
            max_i(u_i − hi_i)), computed for every instance (NaN for NaN inputs / solver errors).
        backend: "exact" | "osqp" | "cvxpy".
    """

    u: torch.Tensor
    status: torch.Tensor
    multiplier: torch.Tensor
    residual: torch.Tensor
    backend: str

    @property
    def n_failures(self) -> int:
        """Number of instances with SOLVER_ERROR, NAN_INPUT or INACCURATE status."""
        ok = (self.status == QPStatus.OPTIMAL) | (self.status == QPStatus.INFEASIBLE)
        return int((~ok).sum())

    @property
    def n_infeasible(self) -> int:
        """Number of instances whose box ∩ halfspace is empty."""
        return int((self.status == QPStatus.INFEASIBLE).sum())


@dataclass(frozen=True, kw_only=True)
class QPSolverSettings:
    """Settings of :func:`solve_projection`.

    Attributes:
        backend: "exact" (batched torch, differentiable), "osqp" or "cvxpy" (Clarabel).
        tolerance: accuracy target of the iterative backends (OSQP eps_abs and eps_rel;
            Clarabel gap and feasibility tolerances). Unused by "exact".
        max_iter: iteration cap of the iterative backends (ADMM or interior-point iterations).
        polish: OSQP solution polishing.
        verbose: the iterative backends' own output (OSQP, Clarabel); see :func:`solve_projection_osqp`.
        residual_tol: largest accepted violation, relative to
            1 + max(|c|, Σ|a_i u_i|, Σ|a_i u_ref_i|, ‖u‖∞),
            before an optimal status is downgraded to INACCURATE; None means 64 machine epsilons
            of the dtype for "exact" and 1e-7 for the iterative backends.
    """

    backend: str = "exact"
    tolerance: float = 1e-10
    max_iter: int = 100_000
    polish: bool = True
    verbose: bool = False
    residual_tol: float | None = None

    def __post_init__(self):
        if self.backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {self.backend!r}")
        if not (math.isfinite(self.tolerance) and self.tolerance > 0):
            raise ValueError(f"tolerance must be finite and > 0, got {self.tolerance}")
        if self.max_iter < 1:
            raise ValueError(f"max_iter must be >= 1, got {self.max_iter}")
        if self.residual_tol is not None and not (
            math.isfinite(self.residual_tol) and self.residual_tol > 0
        ):
            raise ValueError(f"residual_tol must be None or finite and > 0, got {self.residual_tol}")


class ProjectionInputs(NamedTuple):
    """The arguments of one batch of projection QPs, checked and cast to u_ref's dtype and device."""

    u_ref: torch.Tensor  # (B, m)
    a: torch.Tensor  # (B, m)
    c: torch.Tensor  # (B,)
    lo: torch.Tensor  # (B, m), broadcast view
    hi: torch.Tensor  # (B, m), broadcast view


def _as_tensor(name, value, like):
    if not isinstance(value, torch.Tensor):
        try:
            value = torch.as_tensor(value)
        except (TypeError, ValueError, RuntimeError) as error:
            raise ValueError(f"{name} must be a tensor or array, got {type(value).__name__}") from error
    if not (value.is_floating_point() or value.dtype in (torch.int32, torch.int64, torch.bool)):
        raise ValueError(f"{name} must be a real tensor, got dtype {value.dtype}")
    return value.to(dtype=like.dtype, device=like.device)


def validated_inputs(u_ref, a, c, lo, hi) -> ProjectionInputs:
    """Checks shapes and bounds; casts everything to u_ref's dtype and device (differentiably)."""
    if not isinstance(u_ref, torch.Tensor):
        u_ref = torch.as_tensor(u_ref)
    if not u_ref.is_floating_point():
        raise ValueError(f"u_ref must be a floating-point tensor, got dtype {u_ref.dtype}")
    if u_ref.ndim != 2 or u_ref.shape[1] < 1:
        raise ValueError(f"u_ref must have shape (B, m) with m >= 1, got {tuple(u_ref.shape)}")
    B, m = u_ref.shape
    a, c, lo, hi = (_as_tensor(n, v, u_ref) for n, v in (("a", a), ("c", c), ("lo", lo), ("hi", hi)))
    if a.shape != (B, m):
        raise ValueError(f"a must have shape (B, m) = {(B, m)}, got {tuple(a.shape)}")
    if c.shape != (B,):
        raise ValueError(f"c must have shape (B,) = {(B,)}, got {tuple(c.shape)}")
    for name, bound in (("lo", lo), ("hi", hi)):
        if bound.shape not in ((m,), (B, m)):
            raise ValueError(f"{name} must have shape (m,) = {(m,)} or (B, m) = {(B, m)}, got {tuple(bound.shape)}")
    if torch.any(lo == math.inf):
        raise ValueError("lo must be < +inf in every coordinate")
    if torch.any(hi == -math.inf):
        raise ValueError("hi must be > -inf in every coordinate")
    if torch.any(lo > hi):
        raise ValueError("lo must be <= hi in every coordinate (got lo > hi)")
    return ProjectionInputs(u_ref, a, c, lo.expand(B, m), hi.expand(B, m))


def nonfinite_rows(x: ProjectionInputs) -> torch.Tensor:
    """(B,) True where an input is NaN, or u_ref, a, c is infinite."""
    probe = (x.u_ref * 0.0 + x.a * 0.0).sum(1) + x.c * 0.0  # NaN iff NaN or ±inf among them
    return torch.isnan(probe) | (torch.isnan(x.lo) | torch.isnan(x.hi)).any(1)


def constraint_residual(u, x: ProjectionInputs) -> torch.Tensor:
    """(B,) max(0, c − a·u, max_i(lo_i − u_i), max_i(u_i − hi_i))."""
    halfspace = x.c - (x.a * u).sum(1)
    box = torch.maximum(x.lo - u, u - x.hi).amax(1)
    return torch.clamp(torch.maximum(halfspace, box), min=0.0)


def downgrade_inaccurate(status, u, residual, x: ProjectionInputs, tol: float) -> torch.Tensor:
    """OPTIMAL → INACCURATE where residual > tol · (1 + max(|c|, Σ|a_i u_i|, Σ|a_i u_ref_i|, ‖u‖∞))."""
    scale = torch.maximum((x.a * u).abs().sum(1), (x.a * x.u_ref).abs().sum(1))
    scale = 1.0 + torch.maximum(torch.maximum(scale, x.c.abs()), u.abs().amax(1))
    too_large = (status == QPStatus.OPTIMAL) & (residual > tol * scale)
    return status.masked_fill(too_large, int(QPStatus.INACCURATE))


def box_maximiser(u_ref, a, lo, hi) -> torch.Tensor:
    """argmax of a·u over the box closest to u_ref: hi where a > 0, lo where a < 0, clip(u_ref) where a = 0."""
    return torch.where(a > 0, hi, torch.where(a < 0, lo, torch.clamp(u_ref, lo, hi)))


def default_exact_tol(dtype: torch.dtype) -> float:
    """The exact solvers' default relative residual tolerance: 64 machine epsilons of ``dtype``."""
    return 64.0 * torch.finfo(dtype).eps
