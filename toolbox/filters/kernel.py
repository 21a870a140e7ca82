"""The filters' decision kernels: one per filter, written once over a numerics backend.

Each filter's logic, which rows keep the task action, which are projected, which fall back and with
which status, is one function here. It reads the quantities a backend computes
(:class:`~toolbox.filters.numerics.Successors`: the worst case over the opponent bound, the value and
slope at the worst candidate, π^shield) and does its own arithmetic in torch, in the states' dtype:

* :func:`switch_decision`: the switch filter (paper Sec. 3), and the gameplay filter with its game as a veto;
* :func:`qp_decision`: the QP filter's check, linearise, project and re-check rounds.

A call runs on one backend, chosen by :func:`bind_successors`: the batched torch twins (any batch; the
numerics that certificates record) or, for one CPU state, CasADi's float64 evaluation
(:mod:`toolbox.filters.online`). The decision code is the same for both; only the numbers they are fed
differ, by the rounding of each backend's dtype (``tests/test_numerics.py`` bounds the effect on decisions).
"""

from __future__ import annotations

from typing import Callable

import torch

from toolbox.filters.numerics import BatchedSuccessors, Successors
from toolbox.filters.online import LazyOnlineEvaluator
from toolbox.filters.protocol import FilterOutput, FilterStatus
from toolbox.filters.qp_solvers import QPSolution, QPStatus

__all__ = ["clip_to_box", "linearisation_point", "bind_successors", "switch_decision", "qp_decision",
           "FALLBACK_STATUSES"]

FALLBACK_STATUSES = (FilterStatus.FALLBACK, FilterStatus.NAN_VALUE, FilterStatus.QP_INFEASIBLE,
                     FilterStatus.QP_REJECTED, FilterStatus.EMPTY_BOUND, FilterStatus.GAME_FAILED)
"""The statuses on which π^shield acts."""


def clip_to_box(scenario, task_actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(clip(u_task) to the ego control box, (B,) bool: the rows that were outside it).

    F clips the control, so the filters check, and keep, clip(u_task). A scenario without
    ``ego_control_low`` / ``ego_control_high`` has no box: nothing is clipped.
    """
    low, high = getattr(scenario, "ego_control_low", None), getattr(scenario, "ego_control_high", None)
    if low is None or high is None:
        return task_actions, torch.zeros(task_actions.shape[0], dtype=torch.bool, device=task_actions.device)
    low, high = low.to(task_actions.dtype), high.to(task_actions.dtype)
    clipped = ((task_actions < low) | (task_actions > high)).any(dim=1)
    return (torch.clamp(task_actions, low, high) if bool(clipped.any()) else task_actions), clipped


def linearisation_point(u_bar: torch.Tensor, low: torch.Tensor, high: torch.Tensor) -> torch.Tensor:
    """clip(ū) to the control box [low, high], moved inward by a tiny step on coordinates at a bound.

    F clips the control, so V(F(z, ū)) = V(F(z, clip(ū))); at a bound the clip's subgradient is the
    average of its one-sided slopes, and only the slope from inside the box matters to the QP.
    """
    u = torch.clamp(u_bar, low, high)
    width = torch.where(torch.isfinite(high - low), high - low, 0.0)
    step = max(1e-6, 32.0 * torch.finfo(u_bar.dtype).eps) * width
    inward = torch.where(u >= high, -step, 0.0) + torch.where(u <= low, step, 0.0)
    return u + inward.detach()


def bind_successors(scenario, value, bound, fallback, states: torch.Tensor, task_actions: torch.Tensor, *,
                    online: LazyOnlineEvaluator | None, early_exit: bool = False, refine_steps: int = 0,
                    value64=None, differentiable: bool = False) -> Successors:
    """The backend of one filter call, bound to its states.

    The CasADi backend (:class:`~toolbox.filters.online.OnlineSuccessors`) serves a call when ``online``
    (the filter's slot) is given, the call is one CPU row without autograd history, nothing asks for
    what only the batched backend does (refinement, gradients) and the scenario, V and bound are
    supported (:func:`~toolbox.filters.online.unsupported_reason`). Every other call takes the batched
    backend (:class:`~toolbox.filters.numerics.BatchedSuccessors`), with the early exit, refinement and
    float64 linearisation as asked.
    """
    if online is not None:
        evaluator = online.get(scenario, value, bound, fallback, states, task_actions,
                               enabled=not refine_steps and not differentiable)
        if evaluator is not None:
            return evaluator.bind(states)
    return BatchedSuccessors(scenario, value, bound, fallback, states, early_exit=early_exit,
                             refine_steps=refine_steps, value64=value64, differentiable=differentiable)


def _assign(status: torch.Tensor, rows: torch.Tensor, code: FilterStatus) -> None:
    status[rows] = int(code)


def switch_decision(successors: Successors, actions: torch.Tensor, clipped: torch.Tensor, level: float, *,
                    game: Callable[[torch.Tensor, torch.Tensor], torch.Tensor] | None = None) -> FilterOutput:
    """Keep u where min_k V(F(z, u, u_o^k)) ≥ δ, else π^shield (the switch filter).

    Args:
        successors: the call's backend.
        actions: (B, m_e) the actions checked and kept: clip(u_task) (:func:`clip_to_box`).
        clipped: (B,) bool, the rows whose u_task was outside the box (kept as ``TASK_CLIPPED``).
        level: δ.
        game: the gameplay filter's veto, ``(worst (B,), passed (B,)) -> failed (B,)``: rows that pass the
            check but whose imagined game fails fall back with status ``GAME_FAILED``.

    Returns:
        The :class:`~toolbox.filters.protocol.FilterOutput`; ``value`` is the worst case the decision used.
    """
    worst = successors.worst(None, actions, level=level)
    passed = worst.passes(level)
    failed = game(worst.value, passed) if game is not None else None
    keep = passed if failed is None else passed & ~failed
    out = actions.clone()
    override = (~keep).nonzero(as_tuple=True)[0]
    if override.numel():
        out[override] = successors.fallback(override).to(out.dtype)
    status = torch.full(keep.shape, int(FilterStatus.TASK), dtype=torch.int8, device=keep.device)
    _assign(status, ~passed, FilterStatus.FALLBACK)
    _assign(status, worst.nan, FilterStatus.NAN_VALUE)
    if failed is not None:
        _assign(status, failed, FilterStatus.GAME_FAILED)
    _assign(status, worst.empty, FilterStatus.EMPTY_BOUND)
    _assign(status, keep & clipped, FilterStatus.TASK_CLIPPED)
    return FilterOutput(actions=out, intervened=~keep, value=worst.value, status=status)


def qp_decision(successors: Successors, task_actions: torch.Tensor, checked: torch.Tensor, clipped: torch.Tensor,
                level: float, *, box: tuple[torch.Tensor, torch.Tensor], margin: float, relinearisations: int,
                solve: Callable[[torch.Tensor, torch.Tensor, torch.Tensor], QPSolution],
                differentiable: bool = False) -> FilterOutput:
    """Project u_task onto the linearised constraint V(F(z, u, u_o*)) ≥ δ where it fails the check (the QP filter).

    Per row: check clip(u_task); where it fails, linearise at ū = clip(u_task) (at the worst candidate
    u_o* there), solve the projection QP a·u ≥ c = δ + margin − V + a·ū, and accept u* if the true
    check holds at u*; else re-linearise at ū = u* (u_o* recomputed there), at most ``relinearisations``
    more times. π^shield acts on the statuses in :data:`FALLBACK_STATUSES`.

    Args:
        successors: the call's backend.
        task_actions: (B, m_e) u_task, the QP's reference.
        checked: (B, m_e) clip(u_task) (:func:`clip_to_box`).
        clipped: (B,) bool, rows whose u_task was outside the box.
        level: δ.
        box: the ego control box (low, high), (m_e,) each, in the actions' dtype.
        margin: tightening of the linearised constraint.
        relinearisations: extra rounds for rows whose u* fails the true check.
        solve: the projection QP, ``(u_ref, a, c) -> QPSolution``.
        differentiable: keep the autograd graph through the linearisation and the projection.
    """
    B, dtype, device = checked.shape[0], checked.dtype, checked.device
    worst = successors.worst(None, checked, level=level)
    status = torch.full((B,), int(FilterStatus.TASK), dtype=torch.int8, device=device)
    _assign(status, clipped, FilterStatus.TASK_CLIPPED)
    _assign(status, worst.nan, FilterStatus.NAN_VALUE)
    _assign(status, worst.empty, FilterStatus.EMPTY_BOUND)
    value = worst.value.clone()
    pending = ((worst.value < level) & ~worst.nan & ~worst.empty).nonzero(as_tuple=True)[0]
    reference = worst.select(pending)  # where u_o* comes from
    u_bar = checked[pending]
    low, high = box
    offset = level + margin
    projected: list[tuple[torch.Tensor, torch.Tensor]] = []
    for _ in range(1 + relinearisations):
        if pending.numel() == 0:
            break
        u_lin = linearisation_point(u_bar, low, high)
        v, a, u_used = successors.value_and_gradient(pending, u_lin, reference, differentiable=differentiable)
        c = offset - v + (a * u_used).sum(1)
        if not differentiable:
            a, c = a.detach(), c.detach()
        solution = solve(task_actions[pending], a.to(dtype), c.to(dtype))
        qp_status = solution.status
        _assign(status, pending[qp_status == QPStatus.NAN_INPUT], FilterStatus.NAN_VALUE)
        _assign(status, pending[qp_status == QPStatus.INFEASIBLE], FilterStatus.QP_INFEASIBLE)
        _assign(status, pending[qp_status == QPStatus.SOLVER_ERROR], FilterStatus.QP_REJECTED)
        solved = (qp_status == QPStatus.OPTIMAL) | (qp_status == QPStatus.INACCURATE)
        rows, u_star = pending[solved], solution.u[solved]
        at_star = successors.worst(rows, u_star.detach(), level=level)  # the true check at u*
        value[rows] = at_star.value.to(value.dtype)
        accepted = at_star.passes(level)
        _assign(status, rows[accepted], FilterStatus.PROJECTED)
        _assign(status, rows[at_star.nan], FilterStatus.NAN_VALUE)
        projected.append((rows[accepted], u_star[accepted]))
        retry = ~accepted & ~at_star.nan
        _assign(status, rows[retry], FilterStatus.QP_REJECTED)  # unless a later round accepts it
        pending, u_bar, reference = rows[retry], u_star[retry], at_star.select(retry)

    override = torch.zeros(B, dtype=torch.bool, device=device)
    for code in FALLBACK_STATUSES:
        override |= status == int(code)
    override_rows = override.nonzero(as_tuple=True)[0]
    actions = checked if differentiable else checked.detach().clone()
    pieces = [(rows, u) for rows, u in projected if rows.numel()]
    if override_rows.numel():
        pieces.append((override_rows, successors.fallback(override_rows).to(dtype)))
    for rows, u in pieces:
        if differentiable:
            actions = actions.index_put((rows,), u)
        else:
            actions[rows] = u.detach()
    intervened = (status != int(FilterStatus.TASK)) & (status != int(FilterStatus.TASK_CLIPPED))
    return FilterOutput(actions=actions, intervened=intervened, value=value.detach(), status=status)
