"""The optimisation-type safety filter: project the task action onto a linearised value constraint.

At a state z with task action u_task, the worst opponent action at ū = u_task is

    u_o* = argmin over the bound's candidates u_o^k of V(F(z, ū, u_o^k)),

and the filter solves the projection QP (``toolbox.filters.qp_solvers``)

    u* = argmin ‖u − u_task‖²   s.t.   V(F(z, ū, u_o*)) + ∇_u V(F(z, ū, u_o*))·(u − ū) ≥ δ + margin,
                                      u in the ego control box,

with ∇_u V∘F from torch autograd through the lowered twin of F, taken at ū = u_task clipped to the
box (F clips the control; on a bound, ū is moved inward by a tiny step so that the slope is the one
from inside the box, not the average of the clip's one-sided slopes). u* is accepted only if the true
constraint min_k V(F(z, u*, u_o^k)) ≥ δ holds; otherwise, or if the QP is infeasible, π^shield acts.

One state per call takes the same steps on ``toolbox.filters.online`` (CasADi's evaluation of F and
the features, ∇_u V∘F from CasADi's Jacobian and autograd through V's MLP) instead of the twins.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from toolbox.filters.online import LazyOnlineEvaluator, OnlineEvaluator
from toolbox.filters.protocol import FilterOutput, FilterStatus, SafetyFilter, check_filter_inputs, check_level
from toolbox.filters.qp_solvers import QPSolution, QPSolverSettings, QPStatus, project, solve_projection
from toolbox.filters.refinement import check_refine_steps, refine_worst
from toolbox.scenarios.base import InteractionScenario, OpponentBound

__all__ = ["QPFilter", "ProjectionProblem", "solve_projection_small", "SMALL_BATCH_ROWS"]

SMALL_BATCH_ROWS = 8
"""At most this many QPs go to the plain-Python closed form instead of the batched torch solver (online use)."""

_FALLBACK_STATUSES = (FilterStatus.NAN_VALUE, FilterStatus.QP_INFEASIBLE, FilterStatus.QP_REJECTED,
                      FilterStatus.EMPTY_BOUND)
_UNSOLVED_STATUS = {QPStatus.NAN_INPUT: FilterStatus.NAN_VALUE, QPStatus.INFEASIBLE: FilterStatus.QP_INFEASIBLE,
                    QPStatus.SOLVER_ERROR: FilterStatus.QP_REJECTED}


@dataclass(frozen=True, eq=False)
class _Worst:
    """The true-constraint check on a batch: min value (B,), argmin candidate (B,), NaN / empty rows (B,),
    and where refinement found the minimum (refined rows (B,): box index (B,), fraction in the box (B, m_o))."""

    value: torch.Tensor
    argmin: torch.Tensor
    nan: torch.Tensor
    empty: torch.Tensor
    refined: torch.Tensor
    box: torch.Tensor
    fraction: torch.Tensor


@dataclass(frozen=True, eq=False)
class ProjectionProblem:
    """The first projection QP of a batch: only the rows whose task action fails the check.

    Attributes:
        rows: (P,) indices, into the batch, of the rows that need projection.
        u_ref: (P, m_e) task actions.
        a: (P, m_e) ∇_u V(F(z, ū, u_o*)) at ū = clip(u_task) to the control box (moved inward by a
            tiny step on coordinates at a bound, where F's clip has a two-sided subgradient).
        c: (P,) δ + margin − V(F(z, ū, u_o*)) + a·ū, so that the constraint reads a·u ≥ c.
        lo: (m_e,) lower corner of the ego control box.
        hi: (m_e,) upper corner of the ego control box.
        worst_opponent: (P, m_o) u_o*, the candidate minimising V(F(z, ū, u_o)).
    """

    rows: torch.Tensor
    u_ref: torch.Tensor
    a: torch.Tensor
    c: torch.Tensor
    lo: torch.Tensor
    hi: torch.Tensor
    worst_opponent: torch.Tensor


# ----------------------------------------------------------------------------- small-batch fast path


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


# ----------------------------------------------------------------------------- the filter


class QPFilter(SafetyFilter):
    """φ(z, u_task) = the projection of u_task onto the linearised constraint V(F(z, u, u_o*)) ≥ δ.

    Per state the outcome (``FilterOutput.status``) is one of:

    * ``TASK``: min_k V(F(z, u_task, u_o^k)) ≥ δ, the task action is kept (not an intervention);
    * ``PROJECTED``: u* of the QP (re-linearised at most ``relinearisations`` times) satisfies the true
      constraint min_k V(F(z, u*, u_o^k)) ≥ δ and is applied;
    * ``QP_INFEASIBLE``: no action in the control box satisfies the linearised constraint; π^shield acts;
    * ``QP_REJECTED``: u* fails the true constraint after the last linearisation, or the solver failed
      to return an action; π^shield acts;
    * ``NAN_VALUE``: V (or its gradient) is NaN; π^shield acts;
    * ``EMPTY_BOUND``: no opponent action is plausible at z (the bound is empty), so nothing can be
      checked; π^shield acts;
    * ``TASK_CLIPPED``: as ``TASK``, for a task action outside the ego control box: clip(u_task), which
      F applies anyway, was checked and is returned.

    Everything but ``TASK`` and ``TASK_CLIPPED`` counts as an intervention; ``QP_INFEASIBLE`` and ``QP_REJECTED`` are
    solver failures (``FilterOutput.n_solver_failures``). Only rows that need projection reach the
    solver. ``FilterOutput.value`` is min_k V(F(z, u, u_o^k)) at the last action checked: the task
    action, or the last u*.

    Re-linearisation: a row whose u* fails the true constraint is linearised again at ū = u*, with
    the worst candidate u_o* recomputed there, and u_task projected again; rows that pass stop.

    A single state (n,) gives an output of one row, squeezed. Inputs are checked by
    :func:`~toolbox.filters.protocol.check_filter_inputs` (the same on both paths); a batch of 0 states
    gives an empty output.

    Args:
        scenario: the system whose dynamics F the filter uses (``successors`` must be differentiable).
        value: V, a callable (B, n) -> (B,) differentiable by torch autograd.
        fallback: π^shield, a callable (B, n) -> (B, m_e).
        level: δ.
        bound: the opponent set; the scenario's inferred bound Û(z) by default.
        solver: backend and tolerances of the projection QP. With the "exact" backend, calls with at
            most :data:`SMALL_BATCH_ROWS` rows to project use :func:`solve_projection_small`.
        relinearisations: extra linearise-and-project rounds for rows whose u* fails the true check
            (the default, 2, is chosen by measurement: docs/reliability.md).
        margin: tightening of the linearised constraint (a·u ≥ c + margin), so that u* on the
            boundary of a constraint linear in u passes the true check despite rounding; None means
            64 machine epsilons of the states' dtype times (1 + |δ|).
        online: filter one-state calls on the CasADi fast path (:mod:`toolbox.filters.online`) when V
            is a ValueNetwork; False keeps the batched torch path for every call.
        refine_steps: opponent-set refinement (:mod:`toolbox.filters.refinement`) in every true-constraint
            check (at u_task and at each u*): this many projected-gradient steps on u_o in every
            plausible box, from its worst vertex, on the rows the vertex check passes; the linearisation
            then uses the refined worst point as u_o*. 0 is the vertex-only check. Needs a bound with
            boxes; one-state calls then take the batched path.
        float64_linearisation: compute the linearisation (F, V and ∇_u V at ū) in float64, with a
            float64 copy of V if V is a torch module, whatever the states' dtype; a and c are then
            rounded to the states' dtype. The checks stay in the states' dtype. One-state calls on the
            fast path already compute F, φ and their Jacobian in float64 (CasADi). Not with
            :meth:`differentiable` on float32 states (gradients would not reach V's parameters).

    Raises:
        ValueError: on a non-finite level, a negative or non-integer ``relinearisations`` or
            ``refine_steps``, a solver that is not a ``QPSolverSettings``, or a negative / non-finite margin.
    """

    def __init__(self, scenario: InteractionScenario, value, fallback, *, level: float = 0.0,
                 bound: OpponentBound | None = None, solver: QPSolverSettings = QPSolverSettings(backend="exact"),
                 relinearisations: int = 2, margin: float | None = None, online: bool = True,
                 refine_steps: int = 0, float64_linearisation: bool = False) -> None:
        if not isinstance(solver, QPSolverSettings):
            raise ValueError(f"solver must be a QPSolverSettings, got {type(solver).__name__}")
        if isinstance(relinearisations, bool) or not isinstance(relinearisations, int) or relinearisations < 0:
            raise ValueError(f"relinearisations must be a non-negative integer, got {relinearisations!r}")
        if margin is not None and (isinstance(margin, bool) or not isinstance(margin, (int, float))
                                   or not math.isfinite(margin) or margin < 0):
            raise ValueError(f"margin must be None or a finite number >= 0, got {margin!r}")
        self.scenario = scenario
        self.value = value
        self.fallback = fallback
        self.level = check_level(level)
        self.bound = bound if bound is not None else scenario.inferred_bound()
        self.solver = solver
        self.relinearisations = relinearisations
        self.margin = None if margin is None else float(margin)
        self._lo = scenario.ego_control_low
        self._hi = scenario.ego_control_high
        self.online = bool(online)
        self.refine_steps = check_refine_steps(refine_steps)
        self.float64_linearisation = bool(float64_linearisation)
        self._value64 = None
        self._online_evaluator = LazyOnlineEvaluator()

    # ---- the protocol ---------------------------------------------------------------------------
    def with_level(self, level: float) -> "QPFilter":
        return QPFilter(self.scenario, self.value, self.fallback, level=level, bound=self.bound, solver=self.solver,
                        relinearisations=self.relinearisations, margin=self.margin, online=self.online,
                        refine_steps=self.refine_steps, float64_linearisation=self.float64_linearisation)

    def describe(self) -> str:
        name = getattr(self.value, "describe", lambda: type(self.value).__name__)()
        relin = f", relinearisations={self.relinearisations}" if self.relinearisations else ""
        relin += f", refine_steps={self.refine_steps}" if self.refine_steps else ""
        relin += ", float64 linearisation" if self.float64_linearisation else ""
        shield = getattr(self.fallback, "describe", None)
        shield = f", π^shield: {shield()}" if callable(shield) else ""
        return (f"QP filter ({self.solver.backend}), δ={self.level:g}{relin}, V: {name}, "
                f"bound: {self.bound.describe()}{shield}")

    def filter(self, states: torch.Tensor, task_actions: torch.Tensor, *, differentiable: bool = False
               ) -> FilterOutput:
        """Filter a batch of task actions.

        A one-row call that is not differentiable runs on the CasADi fast path
        (:mod:`toolbox.filters.online`) when V is a ValueNetwork and ``online`` is set.

        Args:
            states: (B, n) information states, or one state (n,).
            task_actions: (B, m_e) task actions, or one action (m_e,) with one state.
            differentiable: keep the autograd graph (see :meth:`differentiable`); needs the "exact" backend.

        Returns:
            The :class:`~toolbox.filters.protocol.FilterOutput` (one row, squeezed, for a state (n,));
            ``value`` is always detached.

        Raises:
            ValueError: on a NaN / infinite state or task action, wrong shapes, or ``differentiable``
                with an iterative backend.
        """
        states, task_actions, single = check_filter_inputs(self.scenario, states, task_actions)
        out = self._dispatch(states, task_actions, differentiable=differentiable)
        return out.row(0) if single else out

    def _dispatch(self, states, task_actions, *, differentiable: bool) -> FilterOutput:
        if differentiable and self.solver.backend != "exact":
            raise ValueError(f"differentiable filtering needs the 'exact' solver backend, got {self.solver.backend!r}")
        if differentiable and self.float64_linearisation and states.dtype != torch.float64:
            raise ValueError("differentiable filtering with float64_linearisation needs float64 states")
        if states.shape[0] == 0:
            return FilterOutput.empty(states, task_actions)
        lo, hi = self._box(task_actions.dtype)
        clipped = ((task_actions < lo) | (task_actions > hi)).any(dim=1)
        if differentiable:
            return self._filter(states, task_actions, clipped, differentiable=True)
        online = self._online_evaluator.get(self.scenario, self.value, self.bound, self.fallback, states,
                                            task_actions, enabled=self.online and not self.refine_steps)
        with torch.no_grad():
            if online is not None:
                return self._filter_one(online, states, task_actions, clipped)
            return self._filter(states, task_actions, clipped, differentiable=False)

    def differentiable(self, states: torch.Tensor, task_actions: torch.Tensor) -> torch.Tensor:
        """(B, m_e) filtered actions that keep the autograd graph to u_task, z and the parameters of V.

        Gradients flow through the projection (:func:`~toolbox.filters.qp_solvers.project`, the
        closed-form active-set Jacobian) and through the linearisation a = ∇_u V(F(z, ū, u_o*)) and
        c = δ + margin − V + a·ū, built with ``create_graph=True`` (so second derivatives of V∘F enter).
        Kept task actions pass through with the identity Jacobian.

        Not differentiable: the discrete choices — which rows are kept, projected or overridden, the
        worst candidate u_o*, and the QP's active set; gradients are those of the branch taken (at an
        active-set switch, the one-sided Jacobian of the active set the forward pass found). Rows
        overridden by π^shield carry π^shield's gradient w.r.t. z (and its parameters), none w.r.t. u_task.

        Args:
            states: (B, n) information states.
            task_actions: (B, m_e) task actions.

        Raises:
            ValueError: as :meth:`filter`.
        """
        return self.filter(states, task_actions, differentiable=True).actions

    def projection_problem(self, states: torch.Tensor, task_actions: torch.Tensor) -> ProjectionProblem:
        """The first QP the filter would solve on this batch (detached), e.g. to benchmark solvers on it.

        Raises:
            ValueError: as :meth:`filter`.
        """
        states, task_actions, _ = check_filter_inputs(self.scenario, states, task_actions)
        lo, hi = self._box(states.dtype)
        with torch.no_grad():
            candidates, mask = self.bound.candidates(states)
            checked = torch.clamp(task_actions, lo, hi)  # the check is about clip(u_task), as in filter()
            worst = self._worst(states, checked, candidates, mask)
            rows = ((worst.value < self.level) & ~worst.nan & ~worst.empty).nonzero(as_tuple=True)[0]
            u_o = self._opponent(worst, rows, states, candidates)
            a, c = self._linearise(states[rows], checked[rows], u_o, differentiable=False)
        return ProjectionProblem(rows=rows, u_ref=task_actions[rows], a=a, c=c, lo=lo, hi=hi, worst_opponent=u_o)

    # ---- internals ------------------------------------------------------------------------------
    def _box(self, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
        return self._lo.to(dtype), self._hi.to(dtype)

    def _margin(self, dtype: torch.dtype) -> float:
        if self.margin is not None:
            return self.margin
        return 64.0 * torch.finfo(dtype).eps * (1.0 + abs(self.level))

    def _worst(self, states, actions, candidates, mask) -> "_Worst":
        """min_k V(F(z, u, u_o^k)) over the valid candidates, refined (``refine_steps``) where it passes δ."""
        B, K = mask.shape
        rows, cols = mask.nonzero(as_tuple=True)
        successors = self.scenario.successors(states[rows], actions[rows], candidates[rows, cols][:, None, :],
                                                 check=False)[:, 0]
        v = self.value(successors)
        table = torch.full((B, K), math.inf, dtype=v.dtype, device=v.device)
        table[rows, cols] = v
        nan = torch.zeros(B, dtype=torch.bool, device=v.device)
        nan[rows[torch.isnan(v)]] = True
        worst, argmin = torch.nan_to_num(table, nan=-math.inf, posinf=math.inf).min(dim=1)
        empty = ~mask.any(dim=1)
        refined = torch.zeros(B, dtype=torch.bool, device=v.device)
        box = torch.zeros(B, dtype=torch.long, device=v.device)
        fraction = torch.zeros(B, candidates.shape[-1], dtype=candidates.dtype, device=v.device)
        if self.refine_steps:  # refinement can only lower the value: only rows that pass the vertex check
            check = ((worst >= self.level) & ~nan & ~empty).nonzero(as_tuple=True)[0]
            if check.numel():
                r = refine_worst(self.scenario, self.value, self.bound, states[check], actions[check],
                                 steps=self.refine_steps)
                lower = r.value.to(worst.dtype) < worst[check]
                worst[check] = torch.where(lower, r.value.to(worst.dtype), worst[check])
                nan[check[r.nan]] = True
                refined[check[lower]] = True
                box[check], fraction[check] = r.box, r.fraction.to(fraction.dtype)
        return _Worst(value=torch.where(nan, math.nan, worst), argmin=argmin, nan=nan, empty=empty,
                      refined=refined, box=box, fraction=fraction)

    def _opponent(self, worst: "_Worst", index: torch.Tensor, states: torch.Tensor, candidates: torch.Tensor
                  ) -> torch.Tensor:
        """u_o* (P, m_o) of rows ``index``: their worst candidate, or their refined point, as a function of
        ``candidates`` and (refined rows) of the bound's boxes at ``states``, so that gradients reach z."""
        u_o = candidates[index, worst.argmin[index]]
        refined = worst.refined[index]
        if bool(refined.any()):
            low, high, _ = self.bound.boxes(states[index])  # type: ignore[misc]
            arange = torch.arange(index.numel(), device=index.device)
            lo, hi = low[arange, worst.box[index]], high[arange, worst.box[index]]
            u_o = torch.where(refined[:, None], lo + worst.fraction[index] * (hi - lo), u_o)
        return u_o

    def _linearisation_point(self, u_bar: torch.Tensor) -> torch.Tensor:
        """clip(ū) to the control box, moved inward by a tiny step on coordinates at a bound.

        F clips the control, so V(F(z, ū)) = V(F(z, clip(ū))); at a bound the clip's subgradient is
        the average of its one-sided slopes, and only the slope from inside the box matters to the QP.
        """
        lo, hi = self._box(u_bar.dtype)
        u = torch.clamp(u_bar, lo, hi)
        width = torch.where(torch.isfinite(hi - lo), hi - lo, 0.0)
        step = max(1e-6, 32.0 * torch.finfo(u_bar.dtype).eps) * width
        inward = torch.where(u >= hi, -step, 0.0) + torch.where(u <= lo, step, 0.0)
        return u + inward.detach()

    def _linearise(self, states, u_bar, u_o, *, differentiable: bool):
        """a = ∇_u V(F(z, ū, u_o*)) (P, m_e) and c = δ + margin − V + a·ū (P,); per-row gradients of the sum.

        ū is taken inside the box (:meth:`_linearisation_point`).
        """
        dtype = states.dtype
        value = self.value
        with torch.enable_grad():
            u_bar = self._linearisation_point(u_bar)
            if self.float64_linearisation and dtype != torch.float64:
                states, u_bar, u_o = states.double(), u_bar.double(), u_o.double()
                value = self._value_float64()
            if not differentiable:
                states, u_o, u_bar = states.detach(), u_o.detach(), u_bar.detach().requires_grad_(True)
            elif not u_bar.requires_grad:
                u_bar = u_bar.detach().requires_grad_(True)
            successors = self.scenario.successors(states, u_bar, u_o[:, None, :], check=False)[:, 0]
            v = value(successors)
            if not v.requires_grad:
                raise ValueError("value must be differentiable by torch autograd (its output has no graph)")
            (a,) = torch.autograd.grad(v.sum(), u_bar, create_graph=differentiable, allow_unused=True)
        if a is None:  # V does not depend on the ego action
            a = torch.zeros_like(u_bar)
        c = self.level + self._margin(dtype) - v + (a * u_bar).sum(1)
        if not differentiable:
            a, c = a.detach(), c.detach()
        return a.to(dtype), c.to(dtype)

    def _value_float64(self):
        """V in float64: a float64 copy of V if it is a torch module (made once), else V itself."""
        if not isinstance(self.value, torch.nn.Module):
            return self.value
        if self._value64 is None or self._value64[0] is not self.value:
            self._value64 = (self.value, copy.deepcopy(self.value).double())
        return self._value64[1]

    def _solve(self, u_ref, a, c, *, differentiable: bool) -> QPSolution:
        lo, hi = self._box(u_ref.dtype)
        if differentiable:
            return project(u_ref, a, c, lo, hi, residual_tol=self.solver.residual_tol)
        if self.solver.backend == "exact" and u_ref.shape[0] <= SMALL_BATCH_ROWS:
            return solve_projection_small(u_ref, a, c, lo, hi, residual_tol=self.solver.residual_tol)
        solution = solve_projection(u_ref, a, c, lo, hi, self.solver)
        if self.solver.backend != "exact":  # iterative solutions may overshoot the box by their tolerance
            solution = QPSolution(u=torch.minimum(torch.maximum(solution.u, lo), hi), status=solution.status,
                                  multiplier=solution.multiplier, residual=solution.residual,
                                  backend=solution.backend)
        return solution

    def _filter(self, states, task_actions, clipped, *, differentiable: bool) -> FilterOutput:
        B = states.shape[0]
        device = states.device
        # the candidates keep their graph to z (they depend on the physical state) when differentiable
        candidates, mask = self.bound.candidates(states if differentiable else states.detach())
        lo, hi = self._box(task_actions.dtype)
        checked = torch.clamp(task_actions, lo, hi) if bool(clipped.any()) else task_actions  # what F applies
        with torch.no_grad():
            worst = self._worst(states.detach(), checked.detach(), candidates.detach(), mask)
        status = torch.full((B,), int(FilterStatus.TASK), dtype=torch.int8, device=device)
        status[clipped] = FilterStatus.TASK_CLIPPED
        status[worst.nan] = FilterStatus.NAN_VALUE
        status[worst.empty] = FilterStatus.EMPTY_BOUND
        value = worst.value.clone()
        project_rows = ((worst.value < self.level) & ~worst.nan & ~worst.empty).nonzero(as_tuple=True)[0]

        projected_rows, projected_actions = [], []
        pending = project_rows  # global indices still being linearised
        u_bar = checked[pending]
        u_o = self._opponent(worst, pending, states, candidates)
        for round_ in range(1 + self.relinearisations):
            if pending.numel() == 0:
                break
            a, c = self._linearise(states[pending], u_bar, u_o, differentiable=differentiable)
            solution = self._solve(task_actions[pending], a, c, differentiable=differentiable)
            qp_status = solution.status
            status[pending[qp_status == QPStatus.NAN_INPUT]] = FilterStatus.NAN_VALUE
            status[pending[qp_status == QPStatus.INFEASIBLE]] = FilterStatus.QP_INFEASIBLE
            status[pending[qp_status == QPStatus.SOLVER_ERROR]] = FilterStatus.QP_REJECTED
            solved = (qp_status == QPStatus.OPTIMAL) | (qp_status == QPStatus.INACCURATE)
            rows, u_star = pending[solved], solution.u[solved]
            with torch.no_grad():  # the true constraint at u*
                at_star = self._worst(states[rows].detach(), u_star.detach(), candidates[rows].detach(), mask[rows])
            value[rows] = at_star.value
            accepted = (at_star.value >= self.level) & ~at_star.nan
            status[rows[accepted]] = FilterStatus.PROJECTED
            status[rows[at_star.nan]] = FilterStatus.NAN_VALUE
            projected_rows.append(rows[accepted])
            projected_actions.append(u_star[accepted])
            retry = ~accepted & ~at_star.nan
            status[rows[retry]] = FilterStatus.QP_REJECTED  # unless a later round accepts it
            pending, u_bar = rows[retry], u_star[retry]
            u_o = self._opponent(at_star, retry.nonzero(as_tuple=True)[0], states[rows], candidates[rows])

        override = torch.zeros(B, dtype=torch.bool, device=device)
        for s in _FALLBACK_STATUSES:
            override |= status == s
        override_rows = override.nonzero(as_tuple=True)[0]
        actions = checked if differentiable else checked.detach().clone()
        pieces = [(r, u) for r, u in zip(projected_rows, projected_actions) if r.numel()]
        if override_rows.numel():
            pieces.append((override_rows, self.fallback(states[override_rows]).to(task_actions.dtype)))
        for rows, u in pieces:
            if differentiable:
                actions = actions.index_put((rows,), u)
            else:
                actions[rows] = u.detach()
        intervened = (status != FilterStatus.TASK) & (status != FilterStatus.TASK_CLIPPED)
        return FilterOutput(actions=actions, intervened=intervened, value=value.detach(), status=status)

    def _filter_one(self, online: OnlineEvaluator, states, task_actions, clipped) -> FilterOutput:
        """:meth:`_filter` for one row (1, n) on the online evaluator: same steps, same statuses.

        The arithmetic around the evaluator is numpy in the states' dtype, as the batched path's is torch.
        """
        successors = online.at(states[0])
        u_task = task_actions.detach().numpy()[0]
        lo, hi = (bound.numpy() for bound in self._box(task_actions.dtype))
        u_checked = np.clip(u_task, lo, hi)  # what F applies
        worst, k = successors.worst_case(u_checked)
        value, status, action = worst, FilterStatus.TASK_CLIPPED if bool(clipped[0]) else FilterStatus.TASK, None
        if successors.valid.size == 0:
            status = FilterStatus.EMPTY_BOUND
        elif math.isnan(worst):
            status = FilterStatus.NAN_VALUE
        elif worst < self.level:
            shift = u_task.dtype.type(self.level + self._margin(states.dtype))
            u_bar = u_checked
            for _ in range(1 + self.relinearisations):
                u_lin = _linearisation_point_numpy(u_bar, lo, hi)
                v, gradient = successors.value_and_gradient(u_lin, k)
                a = gradient.astype(u_task.dtype)
                c = (shift - u_task.dtype.type(v)) + (a * u_lin).sum()  # a·u ≥ c, as in _linearise
                qp_status, u_star = self._solve_one(u_task, a, c, lo, hi)
                if qp_status in _UNSOLVED_STATUS:
                    status = _UNSOLVED_STATUS[qp_status]  # type: ignore[index]
                    break
                u_bar = u_star
                value, k = successors.worst_case(u_star)  # the true constraint at u*
                if math.isnan(value):
                    status = FilterStatus.NAN_VALUE
                    break
                if value >= self.level:
                    status, action = FilterStatus.PROJECTED, torch.from_numpy(u_star)[None]
                    break
                status = FilterStatus.QP_REJECTED  # unless a later round accepts it
        if status in _FALLBACK_STATUSES:
            action = online.fallback(states)
        if action is None:  # kept: clip(u_task), what F applies
            action = torch.from_numpy(u_checked)[None]
        actions = action.detach().to(task_actions.dtype)
        intervened = status not in (FilterStatus.TASK, FilterStatus.TASK_CLIPPED)
        return FilterOutput(actions=actions, intervened=torch.tensor([intervened]),
                            value=torch.tensor([value], dtype=states.dtype),
                            status=torch.tensor([int(status)], dtype=torch.int8))

    def _solve_one(self, u_ref: np.ndarray, a: np.ndarray, c, lo: np.ndarray, hi: np.ndarray
                   ) -> tuple[int, np.ndarray]:
        """One projection QP as :meth:`_solve` solves a row: (QPStatus, u* (m_e,) in u_ref's dtype)."""
        if self.solver.backend == "exact":  # solve_projection_small's core, without the tensor round trip
            tol = (64.0 * np.finfo(u_ref.dtype).eps if self.solver.residual_tol is None
                   else float(self.solver.residual_tol))
            u, _, status, _ = _project_one(u_ref.tolist(), a.tolist(), float(c), lo.tolist(), hi.tolist(), tol)
            return status, np.asarray(u, dtype=u_ref.dtype)
        solution = self._solve(torch.from_numpy(u_ref[None]), torch.from_numpy(a[None]),
                               torch.from_numpy(np.asarray([c], dtype=u_ref.dtype)), differentiable=False)
        return int(solution.status[0]), solution.u[0].numpy()


def _linearisation_point_numpy(u_bar: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """:meth:`QPFilter._linearisation_point` for one numpy row, in its dtype (the same float operations)."""
    u = np.clip(u_bar, lo, hi)
    width = np.where(np.isfinite(hi - lo), hi - lo, 0.0).astype(u.dtype)
    step = max(1e-6, 32.0 * np.finfo(u.dtype).eps) * width
    return u + (np.where(u >= hi, -step, 0.0) + np.where(u <= lo, step, 0.0)).astype(u.dtype)


QP = QPFilter
