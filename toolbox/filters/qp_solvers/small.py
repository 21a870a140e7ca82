"""The exact projection QP instance by instance in plain Python floats: the QP filter's path for a few rows."""

from __future__ import annotations

import math
from typing import Any

import torch

from toolbox.filters.qp_solvers.problem import QPSolution, QPStatus

__all__ = ["SMALL_BATCH_ROWS", "solve_projection_small", "solve_projection_small_unchecked"]

SMALL_BATCH_ROWS = 8
"""At most this many QPs go to the plain-Python closed form instead of the batched torch solver (the QP filter's
one-state calls)."""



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
    return solve_projection_small_unchecked(u_ref, a, c, lo_list, hi_list, residual_tol)


def solve_projection_small_unchecked(u_ref: torch.Tensor, a: torch.Tensor, c: torch.Tensor, lo_list: list[float],
                                     hi_list: list[float], residual_tol: float | None) -> QPSolution:
    """:func:`solve_projection_small` without its argument checks, for QPs whose shapes the caller guarantees (the
    QP filter's own); ``lo_list`` and ``hi_list`` are the box's corners as lists of m floats."""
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
