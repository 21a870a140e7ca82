"""Solvers for the projection QP behind the optimisation-type safety filter.

Each of the B instances of a batch is the quadratic program

    u* = argmin_u ½‖u − u_ref‖²   s.t.   a·u ≥ c,   lo ≤ u ≤ hi,

the Euclidean projection of ``u_ref`` onto box ∩ halfspace (the ½ fixes the scale of the
multiplier λ of the halfspace; the minimiser is that of ‖u − u_ref‖²).

Shapes: ``u_ref`` (B, m), ``a`` (B, m), ``c`` (B,), ``lo`` and ``hi`` (m,) or (B, m); bounds may
be infinite. Three backends solve it:

* :func:`solve_projection_exact` — exact, batched and loop-free in torch (any dtype/device),
  with :func:`project` / :class:`ProjectionQP` its differentiable twin;
* :func:`solve_projection_osqp` — OSQP 1.x, one setup reused across a per-instance loop;
* :func:`solve_projection_cvxpy` — cvxpy with Clarabel, a per-instance reference.

Conventions shared by all backends: an infeasible instance (max over the box of a·u < c) gets
status ``INFEASIBLE``, multiplier NaN, and ``u`` = the box point maximising a·u that is closest to
``u_ref`` (u_i = hi_i where a_i > 0, lo_i where a_i < 0, clip(u_ref_i) where a_i = 0), which is
also the limit of clip(u_ref + λ a, lo, hi) as λ → ∞. An instance with a NaN anywhere, or an
infinite ``u_ref``, ``a`` or ``c``, gets status ``NAN_INPUT`` and NaN ``u``, multiplier and residual.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import torch
from torch.autograd.function import once_differentiable

__all__ = [
    "QPStatus",
    "QPSolution",
    "QPSolverSettings",
    "ProjectionQP",
    "project",
    "solve_projection",
    "solve_projection_exact",
    "solve_projection_osqp",
    "solve_projection_cvxpy",
    "solve_projection_small",
    "SMALL_BATCH_ROWS",
]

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


class _Inputs(NamedTuple):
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


def _validated(u_ref, a, c, lo, hi) -> _Inputs:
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
    return _Inputs(u_ref, a, c, lo.expand(B, m), hi.expand(B, m))


def _nonfinite_rows(x: _Inputs) -> torch.Tensor:
    """(B,) True where an input is NaN, or u_ref, a, c is infinite."""
    probe = (x.u_ref * 0.0 + x.a * 0.0).sum(1) + x.c * 0.0  # NaN iff NaN or ±inf among them
    return torch.isnan(probe) | (torch.isnan(x.lo) | torch.isnan(x.hi)).any(1)


def _residual(u, x: _Inputs) -> torch.Tensor:
    """(B,) max(0, c − a·u, max_i(lo_i − u_i), max_i(u_i − hi_i))."""
    halfspace = x.c - (x.a * u).sum(1)
    box = torch.maximum(x.lo - u, u - x.hi).amax(1)
    return torch.clamp(torch.maximum(halfspace, box), min=0.0)


def _downgrade_inaccurate(status, u, residual, x: _Inputs, tol: float) -> torch.Tensor:
    """OPTIMAL → INACCURATE where residual > tol · (1 + max(|c|, Σ|a_i u_i|, Σ|a_i u_ref_i|, ‖u‖∞))."""
    scale = torch.maximum((x.a * u).abs().sum(1), (x.a * x.u_ref).abs().sum(1))
    scale = 1.0 + torch.maximum(torch.maximum(scale, x.c.abs()), u.abs().amax(1))
    too_large = (status == QPStatus.OPTIMAL) & (residual > tol * scale)
    return status.masked_fill(too_large, int(QPStatus.INACCURATE))


def _box_maximiser(u_ref, a, lo, hi) -> torch.Tensor:
    """argmax of a·u over the box closest to u_ref: hi where a > 0, lo where a < 0, clip(u_ref) where a = 0."""
    return torch.where(a > 0, hi, torch.where(a < 0, lo, torch.clamp(u_ref, lo, hi)))


def _default_exact_tol(dtype: torch.dtype) -> float:
    return 64.0 * torch.finfo(dtype).eps


# ----------------------------------------------------------------------------- exact solver


def _path_point(t, r, a, r_clip, entry, leave, leave_bound):
    """u(λ) = clip(u_ref + λ a, lo, hi) at λ = t (B, K, 1), other arguments (B, 1, m).

    Evaluated through the breakpoints, so u is exactly at its bound past them (also at t = ∞).
    """
    before = torch.where(t <= entry, r_clip, r + t * a)
    return torch.where(t >= leave, leave_bound, before)


def _solve_exact_core(x: _Inputs, residual_tol: float):
    """Exact batched solve; returns (u, multiplier, status, residual). See solve_projection_exact."""
    bad = _nonfinite_rows(x)
    r, a, c, lo, hi = x
    any_bad = bool(bad.any())
    if any_bad:  # sanitised copies keep NaN out of the sort
        rows = bad.unsqueeze(1)
        r, a, lo, hi = (t.masked_fill(rows, 0.0) for t in (r, a, lo, hi))
        c = c.masked_fill(bad, 0.0)
    B, m = r.shape

    zero = a == 0
    safe_a = a.masked_fill(zero, 1.0)
    r_clip = torch.clamp(r, lo, hi)
    # along u_ref + λ a, coordinate i is inside the box for entry_i ≤ λ ≤ leave_i
    t_lo_side, t_hi_side = (lo - r) / safe_a, (hi - r) / safe_a
    entry = torch.minimum(t_lo_side, t_hi_side).masked_fill(zero, math.inf)
    leave = torch.maximum(t_lo_side, t_hi_side).masked_fill(zero, math.inf)
    leave_bound = _box_maximiser(r, a, lo, hi)  # r_clip where a = 0, so a·leave_bound is finite there
    phi_max = (a * leave_bound).sum(1) - c  # φ(∞) = max_box a·u − c
    feasible = phi_max >= 0

    # φ(λ) = a·u(λ) − c is nondecreasing and piecewise linear between the sorted breakpoints
    t = torch.cat([r.new_zeros(B, 1), entry.clamp(min=0.0), leave.clamp(min=0.0), r.new_full((B, 1), math.inf)], 1)
    t = torch.sort(t, dim=1).values
    path = tuple(v.unsqueeze(1) for v in (r, a, r_clip, entry, leave, leave_bound))
    phi = (path[1] * _path_point(t.unsqueeze(2), *path)).sum(2) - c.unsqueeze(1)

    k = (phi >= 0).to(torch.uint8).argmax(dim=1, keepdim=True)  # first t_k with φ ≥ 0; φ(t_{k−1}) < 0
    t_lo = t.gather(1, (k - 1).clamp(min=0))
    t_hi = t.gather(1, k)
    on_segment = k.squeeze(1) > 0  # k = 0: φ(0) ≥ 0, the halfspace is inactive at clip(u_ref)
    free = (entry <= t_lo) & (leave >= t_hi) & ~zero  # coordinates free on (t_lo, t_hi)
    u_lo = _path_point(t_lo.unsqueeze(1), *path).squeeze(1)
    numerator = c - torch.where(free, a * r, a * u_lo).sum(1)  # c − a_C·u_C − a_F·u_ref_F
    norm_sq = (a * a * free).sum(1)  # ‖a_F‖²
    has_free = on_segment & (norm_sq > 0)
    norm_sq = torch.where(has_free, norm_sq, 1.0)
    t_lo, t_hi = t_lo.squeeze(1), t_hi.squeeze(1)
    lam = torch.where(has_free, numerator / norm_sq, t_lo)
    lam = torch.minimum(torch.maximum(lam, t_lo), t_hi)  # the root lies on [t_lo, t_hi]
    lam = lam * on_segment

    u = _path_point(lam.view(B, 1, 1), *path).squeeze(1)
    # one Newton step on φ along a_F undoes the cancellation in u_F = u_ref_F + λ a_F when |u_ref| ≫ |u|
    step = torch.where(has_free, (c - (a * u).sum(1)) / norm_sq, 0.0)
    u = torch.where(free & has_free.unsqueeze(1), u + step.unsqueeze(1) * a, u)
    lam = lam + step
    u = torch.where(feasible.unsqueeze(1), torch.clamp(u, lo, hi), leave_bound)
    lam = lam.masked_fill(~feasible, math.nan)

    status = torch.where(feasible, int(QPStatus.OPTIMAL), int(QPStatus.INFEASIBLE))
    if any_bad:
        u = u.masked_fill(rows, math.nan)
        lam = lam.masked_fill(bad, math.nan)
        status = status.masked_fill(bad, int(QPStatus.NAN_INPUT))
    residual = _residual(u, x)  # NaN rows give NaN
    status = _downgrade_inaccurate(status, u, residual, x, residual_tol)
    return u, lam, status, residual


def solve_projection_exact(u_ref, a, c, lo, hi, *, residual_tol: float | None = None) -> QPSolution:
    """Solves the batched projection QP exactly, without a loop over the batch.

    KKT: u(λ) = clip(u_ref + λ a, lo, hi) with λ ≥ 0 the smallest root of the nondecreasing,
    piecewise-linear φ(λ) = a·u(λ) − c. λ = 0 if φ(0) ≥ 0; otherwise the breakpoints (λ where a
    coordinate enters or leaves the box) are sorted, the first segment on which φ turns
    nonnegative is found, and λ = (c − a_C·u_C − a_F·u_ref_F)/‖a_F‖² on it, with F the coordinates
    free on that segment and C the clamped ones. Infeasible iff φ(∞) = max_box a·u − c < 0.
    The result is detached; use :func:`project` for gradients.

    Args:
        u_ref: (B, m) reference controls; its dtype and device are used throughout.
        a: (B, m) halfspace normals.
        c: (B,) halfspace offsets.
        lo: (m,) or (B, m) lower bounds (may be −inf).
        hi: (m,) or (B, m) upper bounds (may be +inf).
        residual_tol: relative residual above which OPTIMAL becomes INACCURATE;
            None means 64 machine epsilons of the dtype.

    Returns:
        The :class:`QPSolution` (backend "exact").

    Raises:
        ValueError: if a shape is wrong, u_ref is not floating point, or lo > hi somewhere.
    """
    x = _validated(u_ref, a, c, lo, hi)
    tol = _default_exact_tol(x.u_ref.dtype) if residual_tol is None else residual_tol
    with torch.no_grad():
        u, lam, status, residual = _solve_exact_core(x, tol)
    return QPSolution(u=u, status=status, multiplier=lam, residual=residual, backend="exact")


class ProjectionQP(torch.autograd.Function):
    """Differentiable exact projection: forward = exact solver, backward = closed form on the active set.

    Inputs (u_ref, a, c, lo, hi, residual_tol) with lo, hi of shape (B, m); outputs
    (u, multiplier, status, residual), of which only u is differentiable.

    With F the coordinates strictly inside the box and the halfspace active (λ > 0),
    u_F = u_ref_F + λ a_F and λ = (c − a_C·u_C − a_F·u_ref_F)/‖a_F‖², u_C = the active bounds;
    the backward pass differentiates these. With the halfspace inactive, u = clip(u_ref): the
    Jacobian is the identity on F and routes the clamped coordinates to lo / hi. For an infeasible
    instance u is the box maximiser, locally independent of a and c: their gradients are zero.
    NaN-input and solver-error instances get zero gradients. At active-set switches the one-sided
    Jacobian of the active set found by the forward pass is returned.
    """

    @staticmethod
    def forward(ctx, u_ref, a, c, lo, hi, residual_tol):
        u, lam, status, residual = _solve_exact_core(_Inputs(u_ref, a, c, lo, hi), residual_tol)
        ctx.save_for_backward(u_ref, a, lo, hi, u, lam, status)
        ctx.mark_non_differentiable(lam, status, residual)
        return u, lam, status, residual

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_u, grad_lam, grad_status, grad_residual):
        u_ref, a, lo, hi, u, lam, status = ctx.saved_tensors
        solved = (status == QPStatus.OPTIMAL) | (status == QPStatus.INACCURATE)
        usable = (solved | (status == QPStatus.INFEASIBLE)).unsqueeze(1)  # NaN / error rows: zero
        at_lo = usable & (u <= lo)
        at_hi = usable & (u >= hi) & ~at_lo
        free = usable & ~(at_lo | at_hi)
        a_free = torch.where(free, a, 0.0)
        norm_sq = (a_free * a_free).sum(1)  # ‖a_F‖²
        active = solved & (lam > 0) & (norm_sq > 0)
        lam_active = torch.where(active, lam, 0.0).unsqueeze(1)
        g = torch.where(usable, grad_u, 0.0)
        # w = (∂L/∂λ)/‖a_F‖² with ∂L/∂λ = g_F·a_F, since ∂u_F/∂λ = a_F
        w = torch.where(active, (g * a_free).sum(1) / torch.where(active, norm_sq, 1.0), 0.0)
        w_col = w.unsqueeze(1)
        u_safe = torch.where(usable, u, 0.0)
        r_safe = torch.where(usable, u_ref, 0.0)

        grad_u_ref = grad_a = grad_c = grad_lo = grad_hi = None
        if ctx.needs_input_grad[0]:
            grad_u_ref = torch.where(free, g - w_col * a, 0.0)  # (I − a_F a_Fᵀ/‖a_F‖²) g_F
        if ctx.needs_input_grad[1]:
            # ∂λ/∂a_F = −(u_ref_F + 2λ a_F)/‖a_F‖², ∂u_F/∂a_F = λ I, ∂λ/∂a_C = −u_C/‖a_F‖²
            grad_a_free = lam_active * g - w_col * (r_safe + 2.0 * lam_active * a)
            grad_a = torch.where(free, grad_a_free, -w_col * u_safe)
        if ctx.needs_input_grad[2]:
            grad_c = w  # ∂λ/∂c = 1/‖a_F‖²
        grad_bound = g - w_col * a  # u_C = bound directly, and ∂λ/∂u_C = −a_C/‖a_F‖²
        if ctx.needs_input_grad[3]:
            grad_lo = torch.where(at_lo, grad_bound, 0.0)
        if ctx.needs_input_grad[4]:
            grad_hi = torch.where(at_hi, grad_bound, 0.0)
        return grad_u_ref, grad_a, grad_c, grad_lo, grad_hi, None


def project(u_ref, a, c, lo, hi, *, residual_tol: float | None = None) -> QPSolution:
    """Differentiable exact projection (forward :func:`solve_projection_exact`, backward closed form).

    Gradients flow to u_ref, a, c and, if they require grad, to lo and hi through ``u`` only;
    see :class:`ProjectionQP` for the active-set formula and the conventions at infeasible
    instances. Arguments and errors are those of :func:`solve_projection_exact`.
    """
    x = _validated(u_ref, a, c, lo, hi)
    tol = _default_exact_tol(x.u_ref.dtype) if residual_tol is None else residual_tol
    u, lam, status, residual = ProjectionQP.apply(*x, tol)
    return QPSolution(u=u, status=status, multiplier=lam, residual=residual, backend="exact")


# ----------------------------------------------------------------------------- reference solvers


def _numpy_inputs(x: _Inputs):
    return tuple(t.detach().to(device="cpu", dtype=torch.float64).numpy() for t in x)


def _assemble(x: _Inputs, u, lam, status, backend: str, residual_tol: float) -> QPSolution:
    """Wraps per-instance numpy results; residuals are recomputed here for every instance."""
    like = x.u_ref
    u = torch.as_tensor(u, dtype=like.dtype, device=like.device)
    lam = torch.as_tensor(lam, dtype=like.dtype, device=like.device)
    status = torch.as_tensor(status, dtype=torch.int64, device=like.device)
    with torch.no_grad():
        x = _Inputs(*(t.detach() for t in x))
        residual = _residual(u, x)
        residual = torch.where(torch.isnan(u).any(1), math.nan, residual)
        status = _downgrade_inaccurate(status, u, residual, x, residual_tol)
    return QPSolution(u=u, status=status, multiplier=lam, residual=residual, backend=backend)


def _empty_results(x: _Inputs):
    B, m = x.u_ref.shape
    u = np.full((B, m), np.nan)
    lam = np.full(B, np.nan)
    status = np.full(B, int(QPStatus.NAN_INPUT), dtype=np.int64)
    solvable = ~_nonfinite_rows(x).cpu().numpy()
    infeasible_u = _box_maximiser(*(t.detach() for t in (x.u_ref, x.a, x.lo, x.hi)))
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

    x = _validated(u_ref, a, c, lo, hi)
    r_np, a_np, c_np, lo_np, hi_np = _numpy_inputs(x)
    u, lam, status, solvable, infeasible_u = _empty_results(x)
    m = r_np.shape[1]
    P = sparse.identity(m, format="csc")
    indptr = np.arange(0, 2 * m + 1, 2)
    indices = np.stack([np.zeros(m, dtype=np.int64), 1 + np.arange(m)], axis=1).ravel()
    a_values = np.ones(2 * m)  # column j of [aᵀ; I] stores (a_j, 1), zeros kept explicitly
    settings = dict(
        eps_abs=eps_abs,
        eps_rel=eps_rel,
        max_iter=max_iter,
        polishing=polish,
        verbose=bool(verbose),
        warm_starting=False,
        adaptive_rho_interval=25,
    )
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

    x = _validated(u_ref, a, c, lo, hi)
    r_np, a_np, c_np, lo_np, hi_np = _numpy_inputs(x)
    u, lam, status, solvable, infeasible_u = _empty_results(x)
    m = r_np.shape[1]
    clarabel_settings = dict(
        tol_gap_abs=tolerance,
        tol_gap_rel=tolerance,
        tol_feas=tolerance,
        tol_infeas_abs=tolerance,
        tol_infeas_rel=tolerance,
        max_iter=max_iter,
        verbose=bool(verbose),
    )
    problems = {}
    for b in np.flatnonzero(solvable):
        lo_finite, hi_finite = np.isfinite(lo_np[b]), np.isfinite(hi_np[b])
        key = (lo_finite.tobytes(), hi_finite.tobytes())
        if key not in problems:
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
            problems[key] = (cp.Problem(objective, constraints), variable, params, halfspace)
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


SMALL_BATCH_ROWS = 8
"""At most this many QPs go to the plain-Python closed form instead of the batched torch solver (the QP filter's
one-state calls)."""


# ----------------------------------------------------------------------------- the exact projection, instance by instance


def _project_one(r: list[float], a: list[float], c: float, lo: list[float], hi: list[float], tol: float):
    """One projection QP in plain Python floats: (u, λ, status, residual). Same KKT walk as the exact solver.

    u(λ) = clip(r + λ a, lo, hi); λ ≥ 0 is the smallest root of φ(λ) = a·u(λ) − c, found on the
    segment between sorted breakpoints where φ turns nonnegative; one Newton step then removes the
    cancellation in r + λ a.
    """
    m = len(r)
    values = r + a + lo + hi + [c]
    if any(math.isnan(v) for v in values) or any(math.isinf(v) for v in r + a + [c]):
        nan = [math.nan] * m
        return nan, math.nan, int(QPStatus.NAN_INPUT), math.nan
    r_clip = [min(max(r[i], lo[i]), hi[i]) for i in range(m)]
    # the box point maximising a·u that is closest to r (the limit of u(λ) as λ → ∞)
    leave_bound = [hi[i] if a[i] > 0 else lo[i] if a[i] < 0 else r_clip[i] for i in range(m)]
    entry, leave = [math.inf] * m, [math.inf] * m
    for i in range(m):
        if a[i] != 0.0:
            t_lo, t_hi = (lo[i] - r[i]) / a[i], (hi[i] - r[i]) / a[i]
            entry[i], leave[i] = min(t_lo, t_hi), max(t_lo, t_hi)

    def point(t: float) -> list[float]:
        return [leave_bound[i] if t >= leave[i] else r_clip[i] if t <= entry[i] else r[i] + t * a[i]
                for i in range(m)]

    def phi(t: float) -> float:
        return sum(a[i] * u_i for i, u_i in enumerate(point(t))) - c

    feasible = sum(a[i] * leave_bound[i] for i in range(m)) - c >= 0
    if not feasible:
        u, lam, status = leave_bound, math.nan, int(QPStatus.INFEASIBLE)
    elif phi(0.0) >= 0:
        u, lam, status = r_clip, 0.0, int(QPStatus.OPTIMAL)
    else:
        breaks = sorted({0.0, math.inf, *(max(t, 0.0) for t in entry + leave)})
        k = next(k for k, t in enumerate(breaks) if phi(t) >= 0)  # k ≥ 1 since φ(0) < 0 ≤ φ(∞)
        t_lo, t_hi = breaks[k - 1], breaks[k]
        free = [a[i] != 0.0 and entry[i] <= t_lo and leave[i] >= t_hi for i in range(m)]
        u_lo = point(t_lo)
        norm_sq = sum(a[i] * a[i] for i in range(m) if free[i])  # ‖a_F‖²
        if norm_sq > 0:
            numerator = c - sum(a[i] * (r[i] if free[i] else u_lo[i]) for i in range(m))
            lam = min(max(numerator / norm_sq, t_lo), t_hi)
        else:
            lam = t_lo
        u = point(lam)
        if norm_sq > 0:  # Newton step on φ along a_F
            step = (c - sum(a[i] * u[i] for i in range(m))) / norm_sq
            u = [u[i] + step * a[i] if free[i] else u[i] for i in range(m)]
            lam += step
        u = [min(max(u[i], lo[i]), hi[i]) for i in range(m)]
        status = int(QPStatus.OPTIMAL)
    residual = max(0.0, c - sum(a[i] * u[i] for i in range(m)),
                   max(max(lo[i] - u[i], u[i] - hi[i]) for i in range(m)))
    if status == QPStatus.OPTIMAL:  # the exact solver's relative residual test
        scale = max(sum(abs(a[i] * u[i]) for i in range(m)), sum(abs(a[i] * r[i]) for i in range(m)), abs(c),
                    max(abs(u_i) for u_i in u))
        if residual > tol * (1.0 + scale):
            status = int(QPStatus.INACCURATE)
    return list(u), lam, status, residual


def solve_projection_small(u_ref, a, c, lo, hi, *, residual_tol: float | None = None) -> QPSolution:
    """The exact projection QP solved instance by instance in plain Python: fast for a handful of rows.

    Same problem, conventions and statuses as :func:`toolbox.filters.qp_solvers.solve_projection_exact`
    (which costs a few hundred microseconds of torch per-op overhead even at B = 1); this costs tens
    of microseconds per instance, so it is the filter's path for online calls. Not differentiable.

    Args:
        u_ref: (B, m) reference controls; their dtype and device are used for the result.
        a: (B, m) halfspace normals.
        c: (B,) halfspace offsets.
        lo: (m,) lower bounds (may be −inf).
        hi: (m,) upper bounds (may be +inf).
        residual_tol: relative residual above which OPTIMAL becomes INACCURATE;
            None means 64 machine epsilons of u_ref's dtype.

    Returns:
        The :class:`~toolbox.filters.qp_solvers.QPSolution` (backend "exact").

    Raises:
        ValueError: if a shape is wrong or lo > hi somewhere.
    """
    if not isinstance(u_ref, torch.Tensor) or u_ref.ndim != 2 or not u_ref.is_floating_point():
        raise ValueError(f"u_ref must be a floating-point tensor of shape (B, m), got {getattr(u_ref, 'shape', u_ref)}")
    B, m = u_ref.shape
    if tuple(a.shape) != (B, m):
        raise ValueError(f"a must have shape {(B, m)}, got {tuple(a.shape)}")
    if tuple(c.shape) != (B,):
        raise ValueError(f"c must have shape {(B,)}, got {tuple(c.shape)}")
    lo_list = [float(v) for v in torch.as_tensor(lo).reshape(-1).tolist()]
    hi_list = [float(v) for v in torch.as_tensor(hi).reshape(-1).tolist()]
    if len(lo_list) != m or len(hi_list) != m:
        raise ValueError(f"lo and hi must have shape ({m},)")
    if any(l > h for l, h in zip(lo_list, hi_list)):
        raise ValueError("lo must be <= hi in every coordinate (got lo > hi)")
    return _solve_small(u_ref, a, c, lo_list, hi_list, residual_tol)


def _solve_small(u_ref: torch.Tensor, a: torch.Tensor, c: torch.Tensor, lo_list: list[float], hi_list: list[float],
                 residual_tol: float | None) -> QPSolution:
    """:func:`solve_projection_small` on checked arguments (the filter's own QPs)."""
    B, m = u_ref.shape
    tol = 64.0 * torch.finfo(u_ref.dtype).eps if residual_tol is None else float(residual_tol)
    r_rows, a_rows, c_rows = u_ref.detach().tolist(), a.detach().tolist(), c.detach().tolist()
    results = [_project_one(r_rows[b], a_rows[b], c_rows[b], lo_list, hi_list, tol) for b in range(B)]
    like: dict[str, Any] = dict(dtype=u_ref.dtype, device=u_ref.device)
    u = torch.tensor([res[0] for res in results], **like).reshape(B, m)
    return QPSolution(
        u=u,
        status=torch.tensor([res[2] for res in results], dtype=torch.int64, device=u_ref.device),
        multiplier=torch.tensor([res[1] for res in results], **like),
        residual=torch.tensor([res[3] for res in results], **like),
        backend="exact",
    )
