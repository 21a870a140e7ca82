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

The steps are one kernel, :func:`toolbox.filters.kernel.qp_decision`. A batch runs it on the torch twins;
one state per call runs it on the CasADi backend of :mod:`toolbox.filters.online` (CasADi's evaluation of
F and the features, ∇_u V∘F from CasADi's Jacobian and autograd through V's MLP).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from toolbox.checks import check_level
from toolbox.filters.kernel import bind_backend, clip_to_box, inward_step, linearised_constraint, qp_decision
from toolbox.filters.numerics import BatchedTorchBackend, float64_copy
from toolbox.filters.online import OnlineBackendCache
from toolbox.filters.protocol import FilterOutput, SafetyFilter, check_filter_inputs, run_filter
from toolbox.filters.qp_solvers import (SMALL_BATCH_ROWS, QPSolution, QPSolverSettings, project, solve_projection,
                                        solve_projection_small_unchecked)
from toolbox.filters.refinement import check_refine_steps
from toolbox.scenarios.base import InteractionScenario
from toolbox.scenarios.bounds import OpponentBound

__all__ = ["QPFilter", "ProjectionProblem"]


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
        self._value64: tuple | None = None
        self._box_cache: dict[torch.dtype, tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = {}
        self._online_backend = OnlineBackendCache()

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
        if differentiable and self.solver.backend != "exact":
            raise ValueError(f"differentiable filtering needs the 'exact' solver backend, got {self.solver.backend!r}")
        return run_filter(self.scenario, states, task_actions,
                          lambda z, u: self._dispatch(z, u, differentiable=differentiable))

    def _dispatch(self, states, task_actions, *, differentiable: bool) -> FilterOutput:
        if differentiable and self.float64_linearisation and states.dtype != torch.float64:
            raise ValueError("differentiable filtering with float64_linearisation needs float64 states")
        checked, clipped = clip_to_box(self._box(task_actions.dtype), task_actions)
        if differentiable:
            return self._decide(states, task_actions, checked, clipped, differentiable=True)
        with torch.no_grad():
            return self._decide(states, task_actions, checked, clipped, differentiable=False)

    def _decide(self, states, task_actions, checked, clipped, *, differentiable: bool) -> FilterOutput:
        """The QP kernel (:func:`toolbox.filters.kernel.qp_decision`) on this call's backend."""
        backend = bind_backend(self.scenario, self.value, self.bound, self.fallback, states, checked,
                               online=self._online_backend if self.online else None,
                               refine_steps=self.refine_steps, differentiable=differentiable,
                               value64=self._float64_value())
        low, high, step = self._boxes(checked.dtype)
        return qp_decision(backend, task_actions, checked, clipped, self.level, box=(low, high),
                           margin=self._margin(states.dtype), relinearisations=self.relinearisations,
                           solve=lambda u_ref, a, c: self._solve(u_ref, a, c, differentiable=differentiable),
                           differentiable=differentiable, step=step)

    def _float64_value(self):
        """V in float64 for ``float64_linearisation`` (a copy made once per V), else None."""
        if not self.float64_linearisation:
            return None
        self._value64 = float64_copy(self.value, self._value64)
        return self._value64[1]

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
            checked = torch.clamp(task_actions, lo, hi)  # the check is about clip(u_task), as in filter()
            backend = BatchedTorchBackend(self.scenario, self.value, self.bound, self.fallback, states,
                                          refine_steps=self.refine_steps, value64=self._float64_value())
            worst = backend.worst(None, checked, level=self.level)
            rows = ((worst.value < self.level) & ~worst.nan & ~worst.empty).nonzero(as_tuple=True)[0]
            selected = worst.select(rows)
            a, c = linearised_constraint(backend, rows, checked[rows], selected, self._boxes(states.dtype),
                                         self.level + self._margin(states.dtype))
            u_o = backend.opponent(rows, selected)
        return ProjectionProblem(rows=rows, u_ref=task_actions[rows], a=a, c=c, lo=lo, hi=hi, worst_opponent=u_o)

    # ---- internals ------------------------------------------------------------------------------
    def _box(self, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
        low, high, _ = self._boxes(dtype)
        return low, high

    def _boxes(self, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The control box in ``dtype`` and its linearisation step (:func:`~toolbox.filters.kernel.inward_step`),
        made once per dtype."""
        cached = self._box_cache.get(dtype)
        if cached is None:
            low, high = self._lo.to(dtype), self._hi.to(dtype)
            cached = self._box_cache[dtype] = (low, high, inward_step(low, high, dtype))
        return cached

    def _margin(self, dtype: torch.dtype) -> float:
        if self.margin is not None:
            return self.margin
        return 64.0 * torch.finfo(dtype).eps * (1.0 + abs(self.level))

    def _solve(self, u_ref, a, c, *, differentiable: bool) -> QPSolution:
        lo, hi = self._box(u_ref.dtype)
        if differentiable:
            return project(u_ref, a, c, lo, hi, residual_tol=self.solver.residual_tol)
        if self.solver.backend == "exact" and u_ref.shape[0] <= SMALL_BATCH_ROWS:  # shapes are the filter's own
            return solve_projection_small_unchecked(u_ref, a, c, lo.tolist(), hi.tolist(), self.solver.residual_tol)
        solution = solve_projection(u_ref, a, c, lo, hi, self.solver)
        if self.solver.backend != "exact":  # iterative solutions may overshoot the box by their tolerance
            solution = QPSolution(u=torch.minimum(torch.maximum(solution.u, lo), hi), status=solution.status,
                                  multiplier=solution.multiplier, residual=solution.residual,
                                  backend=solution.backend)
        return solution
