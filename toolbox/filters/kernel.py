"""The filters' decision kernels: one per filter, written once over a numerics backend.

Each filter's logic, which rows keep the task action, which are projected, which fall back and with
which status, is one function here. It reads the quantities a backend computes
(:class:`~toolbox.filters.numerics.Successors`: the worst case over the opponent bound, the value and
slope at the worst candidate, π^shield) and does its own arithmetic on the backend's arrays, in the states'
dtype, through the few operations of the backend's array namespace (``successors.arrays``: torch tensors for
the batched backend, numpy arrays for the one-state backend, where a numpy operation on one row costs a
fraction of a torch one):

* :func:`switch_decision`: the switch filter (paper Sec. 3), and the gameplay filter with its game as a veto;
* :func:`qp_decision`: the QP filter's check, linearise, project and re-check rounds.

A call runs on one backend, chosen by :func:`bind_successors`: the batched torch twins (any batch; the
numerics that certificates record) or, for one CPU state, CasADi's float64 evaluation
(:mod:`toolbox.filters.online`). The decision code is the same for both; only the numbers they are fed
differ, by the rounding of each backend's dtype (``tests/test_numerics.py`` bounds the effect on decisions).
The outputs are tensors on both.
"""

from __future__ import annotations

from typing import Callable

import torch

from toolbox.filters.numerics import BatchedSuccessors, Successors, TorchArrays
from toolbox.filters.online import LazyOnlineEvaluator
from toolbox.filters.protocol import FilterOutput, FilterStatus
from toolbox.filters.qp_solvers import QPSolution, QPStatus

__all__ = ["control_box", "clip_to_box", "inward_step", "linearisation_point", "linearised_constraint", "bind_successors", "switch_decision", "qp_decision"]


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


def linearisation_point(u_bar: torch.Tensor, low: torch.Tensor, high: torch.Tensor,
                        step: torch.Tensor | None = None) -> torch.Tensor:
    """clip(ū) to the control box [low, high], moved inward by a tiny step on coordinates at a bound.

    F clips the control, so V(F(z, ū)) = V(F(z, clip(ū))); at a bound the clip's subgradient is the
    average of its one-sided slopes, and only the slope from inside the box matters to the QP.
    ``step`` is :func:`inward_step` of the box, if already computed.
    """
    step = inward_step(low, high, u_bar.dtype) if step is None else step
    return _linearisation_point(TorchArrays, u_bar, low, high, step)


def _linearisation_point(arrays, u_bar, low, high, step):
    u = arrays.clamp(u_bar, low, high)
    inward = arrays.where(u >= high, -step, arrays.where(u <= low, step, 0.0))
    return u + arrays.detach(inward)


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


def linearised_constraint(successors: Successors, rows, u_bar, worst, box: tuple, offset: float, *,
                          differentiable: bool = False):
    """The QP's halfspace a·u ≥ c at ``states[rows]``, linearised at ū (``u_bar``, moved inside the box) at the
    worst candidate ``worst`` found there: a = ∇_u V(F(z, ū, u_o*)), c = ``offset`` − V + a·ū, with ``offset``
    = δ + margin. In the dtype of ``u_bar``, as the backend's arrays; ``box`` is (low, high, inward step)."""
    u = successors.arrays.array(u_bar)
    return _constraint(successors, rows, u, worst, box, offset, u, differentiable=differentiable)


def _constraint(successors, rows, u_bar, worst, box, offset, like, *, differentiable):
    xp = successors.arrays
    low, high, step = (xp.array(x) for x in box)
    u_lin = _linearisation_point(xp, u_bar, low, high, step)
    v, a, u_used = successors.value_and_gradient(rows, u_lin, worst, differentiable=differentiable)
    c = offset - v + (a * u_used).sum(1)
    if not differentiable:
        a, c = xp.detach(a), xp.detach(c)
    if a.dtype != like.dtype:  # the float64 linearisation
        a, c = xp.cast(a, like), xp.cast(c, like)
    return a, c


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
    xp = successors.arrays
    checked = xp.array(actions)
    worst = successors.worst(None, checked, level=level)
    passed = worst.passes(level)
    failed = xp.array(game(xp.tensor(worst.value), xp.tensor(passed))) if game is not None else None
    keep = passed if failed is None else passed & ~failed
    out = xp.copy(checked)
    override = xp.nonzero(~keep)
    if override.shape[0]:
        xp.put(out, override, xp.cast(successors.fallback(override), out))
    status = xp.codes(keep.shape[0], int(FilterStatus.TASK), keep)
    xp.fill(status, ~passed, int(FilterStatus.FALLBACK))
    xp.fill(status, worst.nan, int(FilterStatus.NAN_VALUE))
    if failed is not None:
        xp.fill(status, failed, int(FilterStatus.GAME_FAILED))
    xp.fill(status, worst.empty, int(FilterStatus.EMPTY_BOUND))
    xp.fill(status, keep & xp.array(clipped), int(FilterStatus.TASK_CLIPPED))
    return FilterOutput(actions=xp.tensor(out), intervened=xp.tensor(~keep), value=xp.tensor(worst.value),
                        status=xp.tensor(status))


_UNSOLVED = torch.tensor([int(FilterStatus.PROJECTED), int(FilterStatus.QP_INFEASIBLE), int(FilterStatus.QP_REJECTED),
                          int(FilterStatus.NAN_VALUE), int(FilterStatus.PROJECTED)], dtype=torch.int8)
"""The filter status of a row whose QP ended with each :class:`~toolbox.filters.qp_solvers.QPStatus` (indexed by
it); OPTIMAL and INACCURATE rows are solved, and their status is decided by the true check at u*."""
assert [int(s) for s in QPStatus] == [0, 1, 2, 3, 4] and QPStatus.INFEASIBLE == 1 and QPStatus.SOLVER_ERROR == 2 \
    and QPStatus.NAN_INPUT == 3 and QPStatus.INACCURATE == 4
_SOLVED = torch.tensor([True, False, False, False, True])
"""Whether the QP returned an action, by :class:`~toolbox.filters.qp_solvers.QPStatus` (OPTIMAL, INACCURATE)."""
_CHECKED = torch.tensor([int(FilterStatus.QP_REJECTED), int(FilterStatus.NAN_VALUE), int(FilterStatus.PROJECTED)],
                        dtype=torch.int8)
"""The status of a solved row by its true check at u*: index 0 fails (retried), 1 NaN, 2 passes."""
_INTERVENED = torch.ones(max(int(s) for s in FilterStatus) + 1, dtype=torch.bool)
_INTERVENED[[int(FilterStatus.TASK), int(FilterStatus.TASK_CLIPPED)]] = False
"""Whether a filter status is an intervention (every status but TASK and TASK_CLIPPED), indexed by the status."""
_OVERRIDDEN = _INTERVENED.clone()
_OVERRIDDEN[int(FilterStatus.PROJECTED)] = False
"""Whether π^shield acts on a filter status (an intervention that is not a projection), indexed by the status."""
_TABLES: dict[str, tuple] = {"torch": (_UNSOLVED, _SOLVED, _CHECKED, _INTERVENED, _OVERRIDDEN)}
_TABLES["numpy"] = tuple(table.numpy() for table in _TABLES["torch"])


def _tables(arrays, like):
    tables = _TABLES[arrays.name]
    return tables if arrays.name == "numpy" else tuple(table.to(like.device) for table in tables)


def qp_decision(successors: Successors, task_actions: torch.Tensor, checked: torch.Tensor, clipped: torch.Tensor,
                level: float, *, box: tuple[torch.Tensor, torch.Tensor], margin: float, relinearisations: int,
                solve: Callable[[torch.Tensor, torch.Tensor, torch.Tensor], QPSolution],
                differentiable: bool = False, step: torch.Tensor | None = None) -> FilterOutput:
    """Project u_task onto the linearised constraint V(F(z, u, u_o*)) ≥ δ where it fails the check (the QP filter).

    Per row: check clip(u_task); where it fails, linearise at ū = clip(u_task) (at the worst candidate
    u_o* there), solve the projection QP a·u ≥ c = δ + margin − V + a·ū, and accept u* if the true
    check holds at u*; else re-linearise at ū = u* (u_o* recomputed there), at most ``relinearisations``
    more times. π^shield acts where the outcome is neither kept nor projected.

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
        step: :func:`inward_step` of the box, if the caller keeps it (computed here otherwise).
    """
    xp = successors.arrays
    checked, task = xp.array(checked), xp.array(task_actions)
    B = checked.shape[0]
    unsolved, solved_codes, checked_codes, intervention, overridden = _tables(xp, checked)
    worst = successors.worst(None, checked, level=level)
    status = xp.codes(B, int(FilterStatus.TASK), checked)
    xp.fill(status, xp.array(clipped), int(FilterStatus.TASK_CLIPPED))
    xp.fill(status, worst.nan, int(FilterStatus.NAN_VALUE))
    xp.fill(status, worst.empty, int(FilterStatus.EMPTY_BOUND))
    value = worst.value
    pending = xp.nonzero((worst.value < level) & ~worst.empty)  # NaN rows compare False
    projected = []
    if pending.shape[0]:
        value = xp.copy(value)
        reference = worst if pending.shape[0] == B else worst.select(pending)  # where u_o* comes from
        u_bar = xp.take(checked, pending)
        low, high = box
        step = inward_step(low, high, low.dtype) if step is None else step
        offset = level + margin
        for _ in range(1 + relinearisations):
            a, c = _constraint(successors, pending, u_bar, reference, (low, high, step), offset, checked,
                               differentiable=differentiable)
            solution = solve(xp.tensor(xp.take(task, pending)), xp.tensor(a), xp.tensor(c))
            qp_status, u_solved = xp.array(solution.status), solution.u if differentiable else xp.array(solution.u)
            outcome = unsolved[qp_status]  # (P,) the status of each row, for the solved ones a placeholder
            solved = xp.nonzero(solved_codes[qp_status])
            if solved.shape[0] == 0:  # no action to check: every pending row keeps its QP status
                xp.put(status, pending, outcome)
                break
            rows, u_star = xp.take(pending, solved), xp.take(u_solved, solved)
            at_star = successors.worst(rows, xp.detach(u_star), level=level)  # the true check at u*
            xp.put(value, rows, xp.cast(at_star.value, value))
            accepted = at_star.passes(level)
            # 0: fails the check (QP_REJECTED unless a later round accepts it), 1: NaN, 2: passes
            code = xp.as_index(accepted) * 2 + xp.as_index(at_star.nan)
            xp.put(outcome, solved, checked_codes[code])
            xp.put(status, pending, outcome)
            kept = xp.nonzero(accepted)
            projected.append((xp.take(rows, kept), xp.take(u_star, kept)))
            retry = xp.nonzero(code == 0)
            if retry.shape[0] == 0:
                break
            pending, u_bar = xp.take(rows, retry), xp.take(u_star, retry)
            reference = at_star if retry.shape[0] == rows.shape[0] else at_star.select(retry)

    index = xp.as_index(status)
    override_rows = xp.nonzero(overridden[index])
    actions = checked if differentiable else xp.copy(xp.detach(checked))
    pieces = [(rows, u) for rows, u in projected if rows.shape[0]]
    if override_rows.shape[0]:
        pieces.append((override_rows, xp.cast(successors.fallback(override_rows), checked)))
    for rows, u in pieces:
        if differentiable:
            actions = actions.index_put((rows,), u)
        else:
            xp.put(actions, rows, xp.detach(u))
    return FilterOutput(actions=xp.tensor(actions), intervened=xp.tensor(intervention[index]),
                        value=xp.tensor(xp.detach(value)), status=xp.tensor(status))
