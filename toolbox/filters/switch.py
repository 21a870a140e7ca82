"""The switch filter of the paper's Sec. 3: keep π_task while the worst successor value stays ≥ δ."""

from __future__ import annotations

import math
from typing import Callable

import torch

from toolbox.filters.early_exit import supports_early_exit, worst_value_with_early_exit
from toolbox.filters.online import LazyOnlineEvaluator, OnlineEvaluator
from toolbox.filters.protocol import FilterOutput, FilterStatus, SafetyFilter, check_level
from toolbox.scenarios.base import InteractionScenario, OpponentBound
from toolbox.scenarios.validation import check_batch

__all__ = ["SwitchFilter", "worst_successor_value"]


def worst_successor_value(
    scenario: InteractionScenario,
    value: Callable[[torch.Tensor], torch.Tensor],
    bound: OpponentBound,
    states: torch.Tensor,
    ego_actions: torch.Tensor,
) -> torch.Tensor:
    """min over u_o in the bound's candidates of V(F(z, u_e, u_o)), (B,) — NaN if any V is NaN.

    Only valid (state, candidate) pairs are evaluated: they are gathered into one flat batch.
    """
    candidates, mask = bound.candidates(states)
    B, K = mask.shape
    rows, cols = mask.nonzero(as_tuple=True)
    successors = scenario.successors(states[rows], ego_actions[rows], candidates[rows, cols][:, None, :],
                                    check=False)[:, 0]
    v = value(successors)
    table = torch.full((B, K), float("inf"), dtype=v.dtype, device=v.device)
    table[rows, cols] = v
    worst = table.amin(dim=1)
    has_nan = torch.zeros(B, dtype=torch.bool, device=v.device)
    has_nan[rows[torch.isnan(v)]] = True
    return torch.where(has_nan, torch.full_like(worst, float("nan")), worst)


class SwitchFilter(SafetyFilter):
    """u = π_task(z) if min_{u_o ∈ bound(z)} V(F(z, π_task(z), u_o)) ≥ δ, else π^shield(z).

    Args:
        scenario: the system whose dynamics F the check uses.
        value: V, a callable (B, n) -> (B,).
        fallback: π^shield, a callable (B, n) -> (B, m_e).
        level: δ.
        bound: the opponent set to check; the scenario's inferred bound Û(z) by default.
        online: filter one-state calls on the CasADi fast path (:mod:`toolbox.filters.online`) when V
            is a ValueNetwork; False keeps the batched torch path for every call.
        early_exit: on the batched path, keep π_task without enumerating the candidates where a certified
            lower bound of V over the successor box is ≥ δ (:mod:`toolbox.filters.early_exit`); the
            decisions and actions are those of the full check. On those rows ``value`` is that lower
            bound (≤ the enumerated min), not the min. Used only when V is a feature network whose
            features have an interval twin; otherwise every row is enumerated.

    A single state (n,) gives an output of one row, squeezed.
    """

    def __init__(self, scenario: InteractionScenario, value, fallback, *, level: float = 0.0,
                 bound: OpponentBound | None = None, online: bool = True, early_exit: bool = True) -> None:
        self.scenario = scenario
        self.value = value
        self.fallback = fallback
        self.level = check_level(level)
        self.bound = bound if bound is not None else scenario.inferred_bound()
        self.online = bool(online)
        self.early_exit = bool(early_exit)
        self._online_evaluator = LazyOnlineEvaluator()

    def with_level(self, level: float) -> "SwitchFilter":
        return SwitchFilter(self.scenario, self.value, self.fallback, level=level, bound=self.bound,
                            online=self.online, early_exit=self.early_exit)

    def describe(self) -> str:
        name = getattr(self.value, "describe", lambda: type(self.value).__name__)()
        return f"switch filter, δ={self.level:g}, V: {name}, bound: {self.bound.describe()}"

    def filter(self, states: torch.Tensor, task_actions: torch.Tensor) -> FilterOutput:
        check_batch("states", states, self.scenario.state_dim)
        check_batch("task_actions", task_actions, self.scenario.ego_control_dim)
        if states.ndim == 1 and task_actions.ndim == 1:  # one state
            return self.filter(states[None], task_actions[None]).row(0)
        if task_actions.shape[0] != states.shape[0]:
            raise ValueError(f"task_actions must have {states.shape[0]} rows, got {task_actions.shape[0]}")
        online = self._online_evaluator.get(self.scenario, self.value, self.bound, self.fallback, states,
                                            task_actions, enabled=self.online)
        if online is not None:
            return self._filter_one(online, states, task_actions)
        # ---- certified early exit (toolbox.filters.early_exit): same decisions, fewer enumerations ----
        if self.early_exit and supports_early_exit(self.scenario, self.value):
            worst = worst_value_with_early_exit(self.scenario, self.value, self.bound, states, task_actions,
                                                self.level, enumerate_worst=worst_successor_value).worst
        else:
            worst = worst_successor_value(self.scenario, self.value, self.bound, states, task_actions)
        # ---- end of the early exit ----
        nan = torch.isnan(worst)
        keep = (worst >= self.level) & ~nan  # a NaN value counts as an intervention
        actions = task_actions.clone()
        override = (~keep).nonzero(as_tuple=True)[0]
        if override.numel():
            actions[override] = self.fallback(states[override]).to(actions.dtype)
        status = torch.full_like(keep, FilterStatus.TASK, dtype=torch.int8)
        status[~keep] = FilterStatus.FALLBACK
        status[nan] = FilterStatus.NAN_VALUE
        return FilterOutput(actions=actions, intervened=~keep, value=worst, status=status)

    def _filter_one(self, online: OnlineEvaluator, states: torch.Tensor, task_actions: torch.Tensor) -> FilterOutput:
        """:meth:`filter` for one row (1, n), V's check from CasADi's evaluation: same decision, same status."""
        worst, _ = online.at(states[0]).worst_case(task_actions[0])
        keep = worst >= self.level  # False for NaN: a NaN value counts as an intervention
        status = FilterStatus.TASK if keep else FilterStatus.NAN_VALUE if math.isnan(worst) else FilterStatus.FALLBACK
        actions = task_actions.clone() if keep else online.fallback(states).to(task_actions.dtype)
        return FilterOutput(actions=actions, intervened=torch.tensor([not keep]),
                            value=torch.tensor([worst], dtype=states.dtype),
                            status=torch.tensor([int(status)], dtype=torch.int8))
