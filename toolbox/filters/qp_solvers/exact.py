"""The exact projection QP, batched and loop-free in torch (any dtype and device), and its differentiable twin."""

from __future__ import annotations

import math

import torch
from torch.autograd.function import once_differentiable

from toolbox.filters.qp_solvers.problem import (ProjectionInputs, QPSolution, QPStatus, box_maximiser,
                                                constraint_residual, default_exact_tol, downgrade_inaccurate,
                                                nonfinite_rows, validated_inputs)

__all__ = ["solve_projection_exact", "ProjectionQP", "project"]


def _path_point(t, r, a, r_clip, entry, leave, leave_bound):
    """u(λ) = clip(u_ref + λ a, lo, hi) at λ = t (B, K, 1), other arguments (B, 1, m).

    Evaluated through the breakpoints, so u is exactly at its bound past them (also at t = ∞).
    """
    before = torch.where(t <= entry, r_clip, r + t * a)
    return torch.where(t >= leave, leave_bound, before)


def _solve_exact_core(x: ProjectionInputs, residual_tol: float):
    """Exact batched solve; returns (u, multiplier, status, residual). See solve_projection_exact."""
    bad = nonfinite_rows(x)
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
    leave_bound = box_maximiser(r, a, lo, hi)  # r_clip where a = 0, so a·leave_bound is finite there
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
    residual = constraint_residual(u, x)  # NaN rows give NaN
    status = downgrade_inaccurate(status, u, residual, x, residual_tol)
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
    x = validated_inputs(u_ref, a, c, lo, hi)
    tol = default_exact_tol(x.u_ref.dtype) if residual_tol is None else residual_tol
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
        u, lam, status, residual = _solve_exact_core(ProjectionInputs(u_ref, a, c, lo, hi), residual_tol)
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
    x = validated_inputs(u_ref, a, c, lo, hi)
    tol = default_exact_tol(x.u_ref.dtype) if residual_tol is None else residual_tol
    u, lam, status, residual = ProjectionQP.apply(*x, tol)
    return QPSolution(u=u, status=status, multiplier=lam, residual=residual, backend="exact")
