"""The switch filter of the paper's Sec. 3: keep π_task while the worst successor value stays ≥ δ."""

from __future__ import annotations

from typing import Callable

import torch

from toolbox.checks import check_level
from toolbox.filters.kernel import bind_backend, clip_to_box, control_box, switch_decision
from toolbox.filters.numerics import enumerate_worst
from toolbox.filters.online import OnlineBackendCache
from toolbox.filters.protocol import FilterOutput, SafetyFilter, run_filter
from toolbox.filters.refinement import check_refine_steps, refine_worst
from toolbox.scenarios.base import InteractionScenario
from toolbox.scenarios.bounds import OpponentBound

__all__ = ["SwitchFilter", "worst_successor_value"]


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
    vertex = enumerate_worst(scenario, value, bound, states, ego_actions)
    worst, has_nan = vertex.value, vertex.nan
    if check_refine_steps(refine_steps):
        refined = refine_worst(scenario, value, bound, states, ego_actions, steps=refine_steps)
        worst = torch.minimum(worst, refined.value.to(worst.dtype))
        has_nan = has_nan | refined.nan
    return torch.where(has_nan, torch.full_like(worst, float("nan")), worst)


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
            features have an interval twin, and on batches of at least
            :data:`~toolbox.filters.early_exit.MIN_ROWS` states (below, enumerating is cheaper); otherwise
            every row is enumerated.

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
        self._box = control_box(scenario)
        self._online_backend = OnlineBackendCache()

    def with_level(self, level: float) -> "SwitchFilter":
        return SwitchFilter(self.scenario, self.value, self.fallback, level=level, bound=self.bound,
                            online=self.online, refine_steps=self.refine_steps, early_exit=self.early_exit)

    def describe(self) -> str:
        name = getattr(self.value, "describe", lambda: type(self.value).__name__)()
        refine = f", refine_steps={self.refine_steps}" if self.refine_steps else ""
        shield = getattr(self.fallback, "describe", None)
        shield = f", π^shield: {shield()}" if callable(shield) else ""
        return f"switch filter, δ={self.level:g}{refine}, V: {name}, bound: {self.bound.describe()}{shield}"

    def filter(self, states: torch.Tensor, task_actions: torch.Tensor) -> FilterOutput:
        return run_filter(self.scenario, states, task_actions, self._filter)

    def _filter(self, states: torch.Tensor, task_actions: torch.Tensor) -> FilterOutput:
        checked, clipped = clip_to_box(self._box, task_actions)
        backend = bind_backend(self.scenario, self.value, self.bound, self.fallback, states, checked,
                               online=self._online_backend if self.online else None,
                               early_exit=self.early_exit, refine_steps=self.refine_steps)
        return switch_decision(backend, checked, clipped, self.level)
