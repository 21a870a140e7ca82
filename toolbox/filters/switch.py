"""The switch filter of the paper's Sec. 3: keep π_task while the worst successor value stays ≥ δ."""

from __future__ import annotations

import math
from typing import Callable

import torch

from toolbox.filters.early_exit import supports_early_exit, worst_value_with_early_exit
from toolbox.filters.online import LazyOnlineEvaluator, OnlineEvaluator
from toolbox.filters.protocol import FilterOutput, FilterStatus, SafetyFilter, check_filter_inputs, check_level
from toolbox.filters.refinement import check_refine_steps, refine_worst
from toolbox.scenarios.base import InteractionScenario, OpponentBound

__all__ = ["SwitchFilter", "successor_value_table", "worst_successor_value"]


def worst_successor_value(
    scenario: InteractionScenario,
    value: Callable[[torch.Tensor], torch.Tensor],
    bound: OpponentBound,
    states: torch.Tensor,
    ego_actions: torch.Tensor,
    *,
    refine_steps: int = 0,
) -> torch.Tensor:
    """min over u_o in the bound's candidates of V(F(z, u_e, u_o)), (B,) — NaN if any V is NaN, +inf if the
    bound is empty at a state.

    Only valid (state, candidate) pairs are evaluated: they are gathered into one flat batch. With
    ``refine_steps`` > 0, the minimum also runs over the points of opponent-set refinement
    (:func:`toolbox.filters.refinement.refine_worst`) in every plausible box.
    """
    worst, has_nan, _ = _vertex_worst(scenario, value, bound, states, ego_actions)
    if check_refine_steps(refine_steps):
        refined = refine_worst(scenario, value, bound, states, ego_actions, steps=refine_steps)
        worst = torch.minimum(worst, refined.value.to(worst.dtype))
        has_nan |= refined.nan
    return torch.where(has_nan, torch.full_like(worst, float("nan")), worst)


def successor_value_table(scenario, value, bound, states, ego_actions
                          ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """V(F(z, u_e, u_o^k)) for the bound's valid candidates, evaluated as one flat batch of the valid pairs.

    Returns:
        (table (B, K) with +inf where candidate k is invalid, candidates (B, K, m_o), mask (B, K),
        has_nan (B,): some valid candidate's V is NaN).
    """
    candidates, mask = bound.candidates(states)
    B, K = mask.shape
    rows, cols = mask.nonzero(as_tuple=True)
    successors = scenario.successors(states[rows], ego_actions[rows], candidates[rows, cols][:, None, :],
                                    check=False)[:, 0]
    v = value(successors)
    table = torch.full((B, K), float("inf"), dtype=v.dtype, device=v.device)
    table[rows, cols] = v
    has_nan = torch.zeros(B, dtype=torch.bool, device=v.device)
    has_nan[rows[torch.isnan(v)]] = True
    return table, candidates, mask, has_nan


def _vertex_worst(scenario, value, bound, states, ego_actions):
    """min over the bound's valid candidates (B,), the NaN rows (B,) and the rows with no valid candidate (B,)."""
    table, _, mask, has_nan = successor_value_table(scenario, value, bound, states, ego_actions)
    return table.amin(dim=1), has_nan, ~mask.any(dim=1)


class SwitchFilter(SafetyFilter):
    """u = π_task(z) if min_{u_o ∈ bound(z)} V(F(z, π_task(z), u_o)) ≥ δ, else π^shield(z).

    Per state the outcome (``FilterOutput.status``) is one of ``TASK`` (kept), ``TASK_CLIPPED`` (the
    task action lay outside the ego control box: clip(u_task), which F applies anyway, was checked and
    is returned), ``FALLBACK`` (the check failed), ``NAN_VALUE`` (V was NaN) or ``EMPTY_BOUND`` (no
    opponent action is plausible at z, so nothing can be checked): π^shield acts on the last three.

    Args:
        scenario: the system whose dynamics F the check uses.
        value: V, a callable (B, n) -> (B,).
        fallback: π^shield, a callable (B, n) -> (B, m_e).
        level: δ.
        bound: the opponent set to check; the scenario's inferred bound Û(z) by default.
        online: filter one-state calls on the CasADi fast path (:mod:`toolbox.filters.online`) when V
            is a ValueNetwork; False keeps the batched torch path for every call.
        refine_steps: opponent-set refinement (:mod:`toolbox.filters.refinement`): this many
            projected-gradient steps on u_o in every plausible box, from its worst vertex, on the rows the
            vertex check keeps; 0 is the vertex-only check. Needs a bound with boxes and V differentiable
            by autograd; one-state calls then take the batched path.
        early_exit: on the batched path, keep π_task without enumerating the candidates where a certified
            lower bound of V over the successor box is ≥ δ (:mod:`toolbox.filters.early_exit`); the
            decisions and actions are those of the full check. On those rows ``value`` is that lower
            bound (≤ the enumerated min), not the min. Used only when V is a feature network whose
            features have an interval twin; otherwise every row is enumerated.

    A single state (n,) gives an output of one row, squeezed. Inputs are checked by
    :func:`~toolbox.filters.protocol.check_filter_inputs` (the same on both paths); a batch of 0 states
    gives an empty output.

    Raises:
        ValueError: on a non-finite level or a negative / non-integer ``refine_steps``.
    """

    def __init__(self, scenario: InteractionScenario, value, fallback, *, level: float = 0.0,
                 bound: OpponentBound | None = None, online: bool = True, refine_steps: int = 0,
                 early_exit: bool = True) -> None:
        self.scenario = scenario
        self.value = value
        self.fallback = fallback
        self.level = check_level(level)
        self.bound = bound if bound is not None else scenario.inferred_bound()
        self.online = bool(online)
        self.refine_steps = check_refine_steps(refine_steps)
        self.early_exit = bool(early_exit)
        self._online_evaluator = LazyOnlineEvaluator()

    def with_level(self, level: float) -> "SwitchFilter":
        return SwitchFilter(self.scenario, self.value, self.fallback, level=level, bound=self.bound,
                            online=self.online, refine_steps=self.refine_steps, early_exit=self.early_exit)

    def describe(self) -> str:
        name = getattr(self.value, "describe", lambda: type(self.value).__name__)()
        refine = f", refine_steps={self.refine_steps}" if self.refine_steps else ""
        shield = getattr(self.fallback, "describe", None)
        shield = f", π^shield: {shield()}" if callable(shield) else ""
        return f"switch filter, δ={self.level:g}{refine}, V: {name}, bound: {self.bound.describe()}{shield}"

    def _box(self, dtype):
        lo, hi = getattr(self.scenario, "ego_control_low", None), getattr(self.scenario, "ego_control_high", None)
        return (None, None) if lo is None or hi is None else (lo.to(dtype), hi.to(dtype))

    def filter(self, states: torch.Tensor, task_actions: torch.Tensor) -> FilterOutput:
        states, task_actions, single = check_filter_inputs(self.scenario, states, task_actions)
        out = self._filter(states, task_actions)
        return out.row(0) if single else out

    def _filter(self, states: torch.Tensor, task_actions: torch.Tensor) -> FilterOutput:
        if states.shape[0] == 0:
            return FilterOutput.empty(states, task_actions)
        lo, hi = self._box(task_actions.dtype)
        clipped = torch.zeros(states.shape[0], dtype=torch.bool, device=states.device)
        if lo is not None:
            clipped = ((task_actions < lo) | (task_actions > hi)).any(dim=1)
            if bool(clipped.any()):
                task_actions = torch.minimum(torch.maximum(task_actions, lo), hi)
        online = self._online_evaluator.get(self.scenario, self.value, self.bound, self.fallback, states,
                                            task_actions, enabled=self.online and not self.refine_steps)
        if online is not None:
            return self._filter_one(online, states, task_actions, clipped)
        # ---- certified early exit (toolbox.filters.early_exit): same decisions, fewer enumerations ----
        certified = torch.zeros(states.shape[0], dtype=torch.bool, device=states.device)
        if self.early_exit and supports_early_exit(self.scenario, self.value):
            check = worst_value_with_early_exit(self.scenario, self.value, self.bound, states, task_actions,
                                                self.level, enumerate_worst=worst_successor_value)
            worst, certified = check.worst, check.certified
        else:
            worst = worst_successor_value(self.scenario, self.value, self.bound, states, task_actions)
        # ---- end of the early exit ----
        empty = torch.isposinf(worst)  # no valid opponent candidate (the enumeration's min over nothing)
        if self.refine_steps:  # refinement can only lower the value: only enumerated rows the vertex check keeps
            # (a certified row's bound already holds over the whole box of Û(z))
            rows = ((worst >= self.level) & ~empty & ~certified).nonzero(as_tuple=True)[0]
            if rows.numel():
                refined = refine_worst(self.scenario, self.value, self.bound, states[rows], task_actions[rows],
                                       steps=self.refine_steps)
                worst[rows] = torch.where(refined.nan, float("nan"),
                                          torch.minimum(worst[rows], refined.value.to(worst.dtype)))
        nan = torch.isnan(worst)
        keep = (worst >= self.level) & ~nan & ~empty  # a NaN value or an empty bound is an intervention
        actions = task_actions.clone()
        override = (~keep).nonzero(as_tuple=True)[0]
        if override.numel():
            actions[override] = self.fallback(states[override]).to(actions.dtype)
        status = torch.full_like(keep, FilterStatus.TASK, dtype=torch.int8)
        status[keep & clipped] = FilterStatus.TASK_CLIPPED
        status[~keep] = FilterStatus.FALLBACK
        status[nan] = FilterStatus.NAN_VALUE
        status[empty] = FilterStatus.EMPTY_BOUND
        return FilterOutput(actions=actions, intervened=~keep, value=worst, status=status)

    def _filter_one(self, online: OnlineEvaluator, states: torch.Tensor, task_actions: torch.Tensor,
                    clipped: torch.Tensor) -> FilterOutput:
        """:meth:`filter` for one row (1, n), V's check from CasADi's evaluation: same decision, same status."""
        successors = online.at(states[0])
        empty = successors.valid.size == 0
        worst, _ = successors.worst_case(task_actions[0])
        keep = worst >= self.level and not empty  # False for NaN: a NaN value counts as an intervention
        if empty:
            status = FilterStatus.EMPTY_BOUND
        elif keep:
            status = FilterStatus.TASK_CLIPPED if bool(clipped[0]) else FilterStatus.TASK
        else:
            status = FilterStatus.NAN_VALUE if math.isnan(worst) else FilterStatus.FALLBACK
        actions = task_actions.clone() if keep else online.fallback(states).to(task_actions.dtype)
        return FilterOutput(actions=actions, intervened=torch.tensor([not keep]),
                            value=torch.tensor([worst], dtype=states.dtype),
                            status=torch.tensor([int(status)], dtype=torch.int8))
