"""The filters' decision kernels: one per filter, written once over a numerics backend.

Each kernel is the filter's rule read step by step. The switch rule of the paper (Sec. 3, the equation
after "we deploy φ as a value-based, switch-type safety filter"; it is the filter that Algorithm 1 rolls out
and Algorithm 2 deploys) is

    u = π_task(z)     if min over u_o in Û(z) of V(F(z, π_task(z), u_o)) ≥ δ      (Û(z): eq. 5, F: eq. 3)
    u = π^shield(z)   otherwise,

and the QP filter replaces the second branch by a projection of π_task(z) onto the linearised constraint
before it falls back. The quantities the steps read (the worst case over the bound, the value and slope at
the worst candidate, π^shield) come from a numerics backend
(:class:`~toolbox.filters.numerics.NumericsBackend`); the kernels do their own arithmetic on the backend's
arrays, in the states' dtype, with the few operations of its array namespace (``backend.arrays``: torch
tensors for the batched backend, numpy arrays for the one-state backend, where an operation on one row costs
a fraction of a torch one) and ordinary indexing:

* :func:`switch_decision`: the switch filter, and the gameplay filter with its imagined game as a veto;
* :func:`qp_decision`: the QP filter's check, linearise, project and re-check rounds.

A call runs on one backend, chosen by :func:`bind_backend`: the batched torch twins (any batch; the numerics
that certificates record) or, for one CPU state, CasADi's float64 evaluation (:mod:`toolbox.filters.online`).
The decision code is the same for both; only the numbers they are fed differ, by the rounding of each
backend's dtype (``tests/test_numerics.py`` bounds the effect on decisions). The outputs are tensors on both.
"""

from __future__ import annotations

from typing import Callable

import torch

from toolbox.filters.numerics import BatchedTorchBackend, NumericsBackend, TorchArrays, WorstCase
from toolbox.filters.online import OnlineBackendCache
from toolbox.filters.protocol import FilterOutput, FilterStatus
from toolbox.filters.qp_solvers import QPSolution, QPStatus

__all__ = ["control_box", "clip_to_box", "inward_step", "linearisation_point", "linearised_constraint",
           "bind_backend", "switch_decision", "qp_decision"]


def control_box(scenario) -> tuple[torch.Tensor, torch.Tensor] | None:
    """The scenario's ego control box (low, high), or None if it declares none (then nothing is clipped).

    The filters read it once, when they are made: the scenario builds these tensors on every access."""
    low, high = getattr(scenario, "ego_control_low", None), getattr(scenario, "ego_control_high", None)
    return None if low is None or high is None else (low, high)


def clip_to_box(box: tuple[torch.Tensor, torch.Tensor] | None, task_actions: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor]:
    """(clip(u_task) to the ego control box, (B,) bool: the rows that were outside it).

    F clips the control, so the filters check, and keep, clip(u_task). Without a box (``box`` None,
    :func:`control_box`) nothing is clipped.
    """
    if box is None:
        return task_actions, torch.zeros(task_actions.shape[0], dtype=torch.bool, device=task_actions.device)
    low, high = box[0].to(task_actions.dtype), box[1].to(task_actions.dtype)
    clipped = ((task_actions < low) | (task_actions > high)).any(dim=1)
    return (torch.clamp(task_actions, low, high) if bool(clipped.any()) else task_actions), clipped


def inward_step(low: torch.Tensor, high: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """(m,) the step by which :func:`linearisation_point` moves a coordinate at a bound inward:
    max(1e-6, 32 ε) times the box's width (0 on an unbounded coordinate)."""
    width = torch.where(torch.isfinite(high - low), high - low, 0.0)
    return max(1e-6, 32.0 * torch.finfo(dtype).eps) * width


def linearisation_point(u_bar, low, high, step=None, *, arrays=TorchArrays):
    """clip(ū) to the control box [low, high], moved inward by a tiny step on coordinates at a bound.

    F clips the control, so V(F(z, ū)) = V(F(z, clip(ū))); at a bound the clip's subgradient is the
    average of its one-sided slopes, and only the slope from inside the box matters to the QP.
    ``step`` is :func:`inward_step` of the box, if already computed; all arrays are of ``arrays``
    (tensors by default).
    """
    step = inward_step(low, high, u_bar.dtype) if step is None else step
    u = arrays.clamp(u_bar, low, high)
    inward = arrays.where(u >= high, -step, arrays.where(u <= low, step, 0.0))
    return u + arrays.detach(inward)


def bind_backend(scenario, value, bound, fallback, states: torch.Tensor, task_actions: torch.Tensor, *,
                 online: OnlineBackendCache | None, early_exit: bool = False, refine_steps: int = 0,
                 value64=None, differentiable: bool = False) -> NumericsBackend:
    """The backend of one filter call, bound to its states.

    The CasADi backend (:class:`~toolbox.filters.online.OnlineCasadiBackend`) serves a call when ``online``
    (the filter's slot) is given, the call is one CPU row without autograd history, nothing asks for
    what only the batched backend does (refinement, gradients) and the scenario, V and bound are
    supported (:func:`~toolbox.filters.online.unsupported_reason`). Every other call takes the batched
    backend (:class:`~toolbox.filters.numerics.BatchedTorchBackend`), with the early exit, refinement and
    float64 linearisation as asked.
    """
    if online is not None:
        backend = online.bind(scenario, value, bound, fallback, states, task_actions,
                              enabled=not refine_steps and not differentiable)
        if backend is not None:
            return backend
    return BatchedTorchBackend(scenario, value, bound, fallback, states, early_exit=early_exit,
                               refine_steps=refine_steps, value64=value64, differentiable=differentiable)


def linearised_constraint(backend: NumericsBackend, rows, u_bar, worst: WorstCase, box: tuple, offset: float, *,
                          differentiable: bool = False):
    """The QP's halfspace a·u ≥ c at ``states[rows]``, linearised at ū (``u_bar``, moved inside the box) at the
    worst candidate u_o* that ``worst`` found there: a = ∇_u V(F(z, ū, u_o*)), c = ``offset`` − V + a·ū, with
    ``offset`` = δ + margin. ``u_bar`` and the result are the backend's arrays, in the dtype of ``u_bar``;
    ``box`` is (low, high, inward step) as tensors."""
    xp = backend.arrays
    low, high, step = (xp.array(x) for x in box)
    u_lin = linearisation_point(u_bar, low, high, step, arrays=xp)
    v, a, u_used = backend.value_and_gradient(rows, u_lin, worst, differentiable=differentiable)
    c = offset - v + (a * u_used).sum(1)
    if not differentiable:
        a, c = xp.detach(a), xp.detach(c)
    if a.dtype != u_bar.dtype:  # the float64 linearisation
        a, c = xp.cast(a, u_bar), xp.cast(c, u_bar)
    return a, c


def switch_decision(backend: NumericsBackend, actions: torch.Tensor, clipped: torch.Tensor, level: float, *,
                    game: Callable[[torch.Tensor, torch.Tensor], torch.Tensor] | None = None) -> FilterOutput:
    """Keep u where min_k V(F(z, u, u_o^k)) ≥ δ, else π^shield (the switch filter).

    Args:
        backend: the call's numerics backend.
        actions: (B, m_e) the actions checked and kept: clip(u_task) (:func:`clip_to_box`).
        clipped: (B,) bool, the rows whose u_task was outside the box (kept as ``TASK_CLIPPED``).
        level: δ.
        game: the gameplay filter's veto, ``(worst (B,), passed (B,)) -> failed (B,)``: rows that pass the
            check but whose imagined game fails fall back with status ``GAME_FAILED``.

    Returns:
        The :class:`~toolbox.filters.protocol.FilterOutput`; ``value`` is the worst case the decision used.
    """
    xp = backend.arrays
    u = xp.array(actions)
    # 1. the switch rule's check (Sec. 3): min over the bound's u_o^k (Û(z), eq. 5, or D) of V(F(z, u, u_o^k)) ≥ δ
    worst = backend.worst(None, u, level=level)
    passed = worst.passes(level)  # False where V is NaN or the bound is empty
    # 2. (gameplay) the veto of the imagined game, on rows that pass
    failed = None if game is None else xp.array(game(xp.tensor(worst.value), xp.tensor(passed)))
    keep = passed if failed is None else passed & ~failed
    # 3. the switch rule's action: u where kept, π^shield(z) elsewhere
    filtered = xp.copy(u)
    override = xp.rows_where(~keep)
    if len(override):
        filtered[override] = xp.cast(backend.fallback(override), filtered)
    # 4. each row's status: the first rule that holds
    status = xp.statuses([(keep & xp.array(clipped), FilterStatus.TASK_CLIPPED),
                          (worst.empty, FilterStatus.EMPTY_BOUND),
                          (failed, FilterStatus.GAME_FAILED),
                          (worst.nan, FilterStatus.NAN_VALUE),
                          (~passed, FilterStatus.FALLBACK)], otherwise=FilterStatus.TASK, like=keep)
    return FilterOutput(actions=xp.tensor(filtered), intervened=xp.tensor(~keep), value=xp.tensor(worst.value),
                        status=xp.tensor(status))


def qp_decision(backend: NumericsBackend, task_actions: torch.Tensor, checked: torch.Tensor, clipped: torch.Tensor,
                level: float, *, box: tuple[torch.Tensor, torch.Tensor], margin: float, relinearisations: int,
                solve: Callable[[torch.Tensor, torch.Tensor, torch.Tensor], QPSolution],
                differentiable: bool = False, step: torch.Tensor | None = None) -> FilterOutput:
    """Project u_task onto the linearised constraint V(F(z, u, u_o*)) ≥ δ where it fails the check (the QP filter).

    Per row: check clip(u_task); where it fails, linearise at ū = clip(u_task) (at the worst candidate
    u_o* there), solve the projection QP a·u ≥ c = δ + margin − V + a·ū, and accept u* if the true
    check holds at u*; else re-linearise at ū = u* (u_o* recomputed there), at most ``relinearisations``
    more times. π^shield acts where the outcome is neither kept nor projected.

    Args:
        backend: the call's numerics backend.
        task_actions: (B, m_e) u_task, the QP's reference.
        checked: (B, m_e) clip(u_task) (:func:`clip_to_box`).
        clipped: (B,) bool, rows whose u_task was outside the box.
        level: δ.
        box: the ego control box (low, high), (m_e,) each, in the actions' dtype.
        margin: tightening of the linearised constraint.
        relinearisations: extra rounds for rows whose u* fails the true check.
        solve: the projection QP, ``(u_ref, a, c) -> QPSolution``.
        differentiable: keep the autograd graph through the linearisation and the projection.
        step: :func:`inward_step` of the box, if the caller keeps it (computed here otherwise).
    """
    xp = backend.arrays
    u_check, u_task = xp.array(checked), xp.array(task_actions)
    # 1. the switch rule's check (Sec. 3) at u = clip(u_task): min over the bound's u_o^k of V(F(z, u, u_o^k)) ≥ δ
    worst = backend.worst(None, u_check, level=level)
    status = xp.statuses([(worst.empty, FilterStatus.EMPTY_BOUND), (worst.nan, FilterStatus.NAN_VALUE),
                          (xp.array(clipped), FilterStatus.TASK_CLIPPED)], otherwise=FilterStatus.TASK, like=worst.value)
    # 2. the rows that fail it are projected (NaN rows compare False: they fall back)
    fails = (worst.value < level) & ~worst.empty
    rows = xp.rows_where(fails)
    value, projected = worst.value, []  # per row the worst case at the last action checked; (rows, u*) accepted
    if len(rows):  # 3.–5. in rounds
        low, high = box
        box_and_step = (low, high, inward_step(low, high, low.dtype) if step is None else step)
        value = xp.copy(worst.value)
        projected = _linearise_project_recheck(backend, rows, worst.select(fails), u_check, u_task, status, value, level,
                                               box=box_and_step, offset=level + margin, rounds=1 + relinearisations,
                                               solve=solve, differentiable=differentiable)
    # 6. apply: clip(u_task) where kept, u* where projected, π^shield wherever else the filter intervened
    # (statuses compare with the members' .value: against an IntEnum member numpy takes ~4× longer, per operation)
    intervened = (status != FilterStatus.TASK.value) & (status != FilterStatus.TASK_CLIPPED.value)
    overridden = xp.rows_where(intervened & (status != FilterStatus.PROJECTED.value))
    if len(overridden):
        projected.append((overridden, xp.cast(backend.fallback(overridden), u_check)))
    filtered = _replace_rows(xp, u_check, projected, differentiable=differentiable)
    return FilterOutput(actions=xp.tensor(filtered), intervened=xp.tensor(intervened),
                        value=xp.tensor(xp.detach(value)), status=xp.tensor(status))


def _linearise_project_recheck(backend: NumericsBackend, rows, at_rows: WorstCase, u_check, u_task, status, value,
                               level: float, *, box: tuple, offset: float, rounds: int, solve, differentiable: bool):
    """Steps 3–5 of :func:`qp_decision` on the rows that fail the check (``at_rows``: the check's worst case there),
    for at most ``rounds`` rounds. Updates, in place, ``status`` (each row ends PROJECTED, QP_INFEASIBLE,
    QP_REJECTED or NAN_VALUE) and ``value`` (the worst case at the last action checked).

    Returns:
        [(rows, u*)] whose u* passed the true check.
    """
    xp = backend.arrays
    projected = []
    u_bar, at_u_bar = u_check[rows], at_rows  # the linearisation point and its worst candidate
    for _ in range(rounds):
        # 3. linearise V(F(z, u, u_o*)) ≥ δ + margin at ū: the halfspace a·u ≥ c
        a, c = linearised_constraint(backend, rows, u_bar, at_u_bar, box, offset, differentiable=differentiable)
        # 4. project: u* = argmin ‖u − u_task‖² over the box ∩ {a·u ≥ c}
        solution = solve(xp.tensor(u_task[rows]), xp.tensor(a), xp.tensor(c))
        qp = xp.array(solution.status)
        solved = (qp == QPStatus.OPTIMAL.value) | (qp == QPStatus.INACCURATE.value)  # the QP returned an action
        status[rows] = xp.statuses([(qp == QPStatus.INFEASIBLE.value, FilterStatus.QP_INFEASIBLE),
                                    (qp == QPStatus.NAN_INPUT.value, FilterStatus.NAN_VALUE),
                                    (~solved, FilterStatus.QP_REJECTED)], otherwise=FilterStatus.PROJECTED, like=qp)
        rows, u_star = rows[solved], (solution.u if differentiable else xp.array(solution.u))[solved]
        if not len(rows):
            break
        # 5. the true check at u*: accept it, or re-linearise there (u_o* recomputed at u*)
        at_u_star = backend.worst(rows, xp.detach(u_star), level=level)
        value[rows] = xp.cast(at_u_star.value, value)
        accepted = at_u_star.passes(level)
        status[rows] = xp.statuses([(accepted, FilterStatus.PROJECTED), (at_u_star.nan, FilterStatus.NAN_VALUE)],
                                   otherwise=FilterStatus.QP_REJECTED, like=accepted)
        projected.append((rows[accepted], u_star[accepted]))
        retry = ~accepted & ~at_u_star.nan
        rows, u_bar, at_u_bar = rows[retry], u_star[retry], at_u_star.select(retry)
        if not len(rows):
            break
    return projected


def _replace_rows(xp, actions, replacements, *, differentiable: bool):
    """``actions`` with the rows of each (rows, values) replaced: a copy without autograd history, or, with
    ``differentiable``, out of place so that the graph reaches both the kept rows and the replacements."""
    out = actions if differentiable else xp.copy(xp.detach(actions))
    for rows, values in replacements:
        if not len(rows):
            continue
        if differentiable:
            out = out.index_put((rows,), values)
        else:
            out[rows] = xp.detach(values)
    return out
