"""Opponent-set refinement: a few projected-gradient steps on u_o inside each box of the bound.

The filters check min over the bound's finite candidates (the vertices and centres of the plausible
type boxes U_θ(x), paper eq. 5) of V(F(z, u_e, u_o)). V∘F is not concave in u_o, so its minimum over a
box can lie on an edge or inside, below every vertex: the vertex check then keeps an action whose true
worst case is below δ. Refinement searches each plausible box for a lower value:

    u_o ← the box's worst vertex;  s ← half the box's width
    repeat ``steps`` times:
        u_trial = clip(u_o − s ⊙ sign(∇_{u_o} V(F(z, u_e, u_o))), box)
        if V(F(z, u_e, u_trial)) < V(F(z, u_e, u_o)):  u_o ← u_trial  else:  s ← s / 2

(sign-gradient descent, the steepest descent for the box's ∞-norm geometry, with step halving on
failure). Every point it evaluates lies in the box, so the minimum over the vertices and the refined
points is still a value attained in the bound: the check can only become more conservative, never
less, and it is exact wherever the vertex check already was. It is a local search: it finds lower
values that a descent from the worst vertex reaches, not a global minimum.

Cost per plausible box: 2^m vertex evaluations of V∘F, then ``steps`` + 1 evaluations with a gradient
w.r.t. u_o (torch autograd through the lowered twin of F and through V).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from toolbox.scenarios.base import box_vertices_and_centre

__all__ = ["RefinedWorst", "refine_worst", "check_refine_steps"]


def check_refine_steps(refine_steps) -> int:
    """``refine_steps`` must be a non-negative integer (0: the vertex-only check)."""
    if isinstance(refine_steps, bool) or not isinstance(refine_steps, int) or refine_steps < 0:
        raise ValueError(f"refine_steps must be a non-negative integer, got {refine_steps!r}")
    return refine_steps


@dataclass(frozen=True, eq=False)
class RefinedWorst:
    """The lowest value refinement found per row.

    Attributes:
        value: (R,) min over the plausible boxes of V at the refined point; +inf if no box is plausible;
            NaN if V was NaN at a point evaluated.
        opponent: (R, m_o) the point u_o attaining ``value`` (arbitrary where value is ±inf or NaN).
        box: (R,) index j of the box ``opponent`` lies in.
        fraction: (R, m_o) where ``opponent`` lies in its box: u_o = low_j + fraction ⊙ (high_j − low_j).
        nan: (R,) bool, V was NaN somewhere.
    """

    value: torch.Tensor
    opponent: torch.Tensor
    box: torch.Tensor
    fraction: torch.Tensor
    nan: torch.Tensor


def _values(scenario, value, states, ego_actions, opponent_actions):
    """V(F(z, u_e, u_o^k)) (P, K) for (P, n), (P, m_e), (P, K, m_o)."""
    successors = scenario.successors(states, ego_actions, opponent_actions, check=False)
    P, K, n = successors.shape
    return value(successors.reshape(P * K, n)).reshape(P, K)


def _value_and_gradient(scenario, value, states, ego_actions, u_o):
    """V(F(z, u_e, u_o)) (P,) and ∇_{u_o} of it (P, m_o), per row, detached."""
    with torch.enable_grad():
        u_o = u_o.detach().requires_grad_(True)
        v = _values(scenario, value, states.detach(), ego_actions.detach(), u_o[:, None, :])[:, 0]
        if not v.requires_grad:
            raise ValueError("refine_steps > 0 needs a V differentiable by torch autograd (its output has no graph)")
        (gradient,) = torch.autograd.grad(v.sum(), u_o, allow_unused=True)
    if gradient is None:
        gradient = torch.zeros_like(u_o)
    return v.detach(), gradient.detach()


def refine_worst(scenario, value, bound, states: torch.Tensor, ego_actions: torch.Tensor, *, steps: int
                 ) -> RefinedWorst:
    """min over the bound's boxes of V(F(z, u_e, u_o)) by ``steps`` sign-gradient steps from each box's worst vertex.

    Args:
        scenario: the system (``successors``, differentiable w.r.t. the opponent action).
        value: V, (P, n) -> (P,), differentiable by torch autograd.
        bound: an opponent bound whose ``boxes(states)`` gives its boxes (InferredBound, FullBound).
        states: (R, n) information states.
        ego_actions: (R, m_e) the ego actions checked.
        steps: the number of projected-gradient steps per box (≥ 0; 0 evaluates the vertices only).

    Returns:
        The :class:`RefinedWorst` per row (detached).

    Raises:
        ValueError: if the bound has no boxes, or V has no autograd graph (``steps`` > 0).
    """
    steps = check_refine_steps(steps)
    boxes = bound.boxes(states) if callable(getattr(bound, "boxes", None)) else None
    if boxes is None:
        raise ValueError(f"refine_steps > 0 needs a bound that is a union of boxes (a boxes() method); "
                         f"{getattr(bound, 'describe', lambda: type(bound).__name__)()} has none")
    with torch.no_grad():
        low, high, mask = (b.detach() for b in boxes)
        R, J, m = low.shape
        table = torch.full((R, J), float("inf"), dtype=states.dtype, device=states.device)
        fraction_table = torch.zeros(R, J, m, dtype=states.dtype, device=states.device)
        nan = torch.zeros(R, dtype=torch.bool, device=states.device)
        rows, cols = mask.nonzero(as_tuple=True)
        if rows.numel():
            lo, hi = low[rows, cols], high[rows, cols]  # (P, m)
            z, u_e = states[rows].detach(), ego_actions[rows].detach()
            vertices = box_vertices_and_centre(lo, hi)[:, :-1]  # (P, 2^m, m)
            v_vertices = _values(scenario, value, z, u_e, vertices)
            pair_nan = torch.isnan(v_vertices).any(dim=1)
            start = torch.nan_to_num(v_vertices, nan=-float("inf")).argmin(dim=1)
            arange = torch.arange(rows.numel(), device=states.device)
            u, v_u = vertices[arange, start], v_vertices[arange, start]
            if steps:
                step = 0.5 * (hi - lo)
                _, gradient = _value_and_gradient(scenario, value, z, u_e, u)
                for _ in range(steps):
                    trial = torch.minimum(torch.maximum(u - step * torch.sign(gradient), lo), hi)
                    v_trial, g_trial = _value_and_gradient(scenario, value, z, u_e, trial)
                    pair_nan |= torch.isnan(v_trial)
                    better = v_trial < v_u
                    u = torch.where(better[:, None], trial, u)
                    v_u = torch.where(better, v_trial, v_u)
                    gradient = torch.where(better[:, None], g_trial, gradient)
                    step = torch.where(better[:, None], step, 0.5 * step)
            width = hi - lo
            fraction = torch.where(width > 0, (u - lo) / torch.where(width > 0, width, 1.0), 0.0)
            table[rows, cols] = v_u
            fraction_table[rows, cols] = fraction
            nan[rows[pair_nan]] = True
        worst, box = table.min(dim=1)
        arange = torch.arange(R, device=states.device)
        fraction = fraction_table[arange, box]
        opponent = low[arange, box] + fraction * (high[arange, box] - low[arange, box])
        worst = torch.where(nan, float("nan"), worst)
    return RefinedWorst(value=worst, opponent=opponent, box=box, fraction=fraction, nan=nan)
