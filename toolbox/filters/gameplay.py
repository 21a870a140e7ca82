"""The gameplay filter (after Nguyen, Hsu et al., "Gameplay filters", CoRL 2024): keep the task action only
if an imagined game that starts with it stays safe.

At a state z with task action u, for every opponent candidate u_o^k of the bound at z, the filter imagines

    s_0 = F(z, u, u_o^k),   s_{t+1} = F(s_t, π^shield(s_t), u_o^*(s_t)),   t = 0, …, H − 1,

where the imagined ego plays π^shield (the exact fallback, :class:`~toolbox.filters.fallback.MaxMinFallback`)
and the imagined opponent u_o^*(s_t) is the one-step greedy minimiser of V(F(s_t, π^shield(s_t), ·)) over the
bound's candidates at s_t (inside Û(s_t) for BeliefSF). F updates the beliefs by f_L, so the imagined
opponent sees its own moves reflected in the ego's belief. The game passes if g(s_t) ≥ 0 for t < H and
V(s_H) ≥ δ; the task action is kept iff the game passes for every k.

Gated: the game runs only where the one-step check passes within a band, δ ≤ min_k V(s_0^k) < δ + band.
Below δ the filter falls back at once (as the switch filter); at or above δ + band it keeps the task action
(as the switch filter). With band 0 or H = 0 it is the switch filter. A NaN anywhere in a game, or an
imagined state with no valid opponent candidate, fails the game (fail closed). A state z with no valid
opponent candidate gets π^shield (status ``FALLBACK``): there is nothing to check the task action against.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Callable

import torch

from toolbox.filters.fallback import MaxMinFallback
from toolbox.filters.kernel import clip_to_box, control_box, switch_decision
from toolbox.checks import check_level
from toolbox.filters.numerics import BatchedTorchBackend, successor_value_table
from toolbox.filters.protocol import FilterOutput, SafetyFilter, run_filter
from toolbox.scenarios.base import InteractionScenario
from toolbox.scenarios.bounds import OpponentBound

__all__ = ["GameplaySettings", "GameplayFilter", "greedy_opponent"]


@dataclass(frozen=True)
class GameplaySettings:
    """Settings of :class:`GameplayFilter`.

    Attributes:
        horizon: H, imagined steps after the task action's successor (0: the switch filter).
        gate_band: the game runs where δ ≤ min_k V(F(z, u_task, u_o^k)) < δ + gate_band, in V's units
            (0: the switch filter; ``math.inf``: wherever the one-step check passes).
    """

    horizon: int = 3
    gate_band: float = 0.1

    def __post_init__(self) -> None:
        if isinstance(self.horizon, bool) or not isinstance(self.horizon, int) or self.horizon < 0:
            raise ValueError(f"horizon must be a non-negative integer, got {self.horizon!r}")
        band = self.gate_band
        if isinstance(band, bool) or not isinstance(band, (int, float)) or math.isnan(band) or band < 0:
            raise ValueError(f"gate_band must be a number ≥ 0 (inf allowed), got {band!r}")
        object.__setattr__(self, "gate_band", float(band))


def greedy_opponent(scenario: InteractionScenario, value: Callable[[torch.Tensor], torch.Tensor],
                    bound: OpponentBound, states: torch.Tensor, ego_actions: torch.Tensor) -> torch.Tensor:
    """argmin over the bound's valid candidates u_o^k of V(F(z, u_e, u_o^k)), (B, m_o).

    NaN rows where no candidate is valid or one of the values is NaN.

    Args:
        scenario: the system.
        value: V.
        bound: the opponent's candidates.
        states: (B, n).
        ego_actions: (B, m_e).
    """
    table, candidates, mask, has_nan = successor_value_table(scenario, value, bound, states, ego_actions)
    k = table.argmin(dim=1)
    chosen = candidates[torch.arange(states.shape[0], device=states.device), k].to(states.dtype).clone()
    chosen[has_nan | ~mask.any(dim=1)] = float("nan")
    return chosen


class GameplayFilter(SafetyFilter):
    """Keep π_task(z) iff the imagined H-step game from F(z, π_task(z), ·) stays safe (see the module docstring).

    Args:
        scenario: the system whose F, g and f_L the game uses.
        value: V, a callable (B, n) -> (B,).
        fallback: π^shield, applied where the filter intervenes and played by the imagined ego; normally the
            exact fallback (:class:`~toolbox.filters.fallback.MaxMinFallback`) over the same V and bound,
            which also yields the imagined opponent's greedy reply at no extra cost.
        level: δ.
        bound: the opponent set (the scenario's inferred bound Û(z) by default); the imagined opponent
            plays its candidates.
        settings: horizon H and gate band.

    A single state (n,) gives an output of one row, squeezed (the batched torch path serves it).
    """

    def __init__(self, scenario: InteractionScenario, value, fallback, *, level: float = 0.0,
                 bound: OpponentBound | None = None, settings: GameplaySettings = GameplaySettings()) -> None:
        if not isinstance(settings, GameplaySettings):
            raise ValueError(f"settings must be a GameplaySettings, got {type(settings).__name__}")
        self.scenario = scenario
        self.value = value
        self.fallback = fallback
        self.level = check_level(level)
        self.bound = bound if bound is not None else scenario.inferred_bound()
        self.settings = settings
        self._box = control_box(scenario)

    def with_level(self, level: float) -> "GameplayFilter":
        return GameplayFilter(self.scenario, self.value, self.fallback, level=level, bound=self.bound,
                              settings=self.settings)

    def with_settings(self, **changes) -> "GameplayFilter":
        """A copy with some settings replaced (e.g. ``horizon=5``)."""
        return GameplayFilter(self.scenario, self.value, self.fallback, level=self.level, bound=self.bound,
                              settings=replace(self.settings, **changes))

    def describe(self) -> str:
        name = getattr(self.value, "describe", lambda: type(self.value).__name__)()
        shield = getattr(self.fallback, "describe", lambda: type(self.fallback).__name__)()
        return (f"gameplay filter, δ={self.level:g}, H={self.settings.horizon}, gate band={self.settings.gate_band:g}, "
                f"V: {name}, bound: {self.bound.describe()}, π^shield: {shield}")

    @torch.no_grad()
    def filter(self, states: torch.Tensor, task_actions: torch.Tensor) -> FilterOutput:
        return run_filter(self.scenario, states, task_actions, self._filter)

    def _filter(self, states: torch.Tensor, task_actions: torch.Tensor) -> FilterOutput:
        # out-of-box task actions are clipped (F applies the clip anyway) and counted, as in the switch filter
        checked, clipped = clip_to_box(self._box, task_actions)
        backend = BatchedTorchBackend(self.scenario, self.value, self.bound, self.fallback, states)

        def game(worst: torch.Tensor, passed: torch.Tensor) -> torch.Tensor:
            """The veto: the gated rows whose imagined game fails."""
            gated = passed & (worst < self.level + self.settings.gate_band)
            failed = torch.zeros_like(passed)
            if self.settings.horizon > 0 and bool(gated.any()):
                rows = gated.nonzero(as_tuple=True)[0]
                failed[rows] = ~self.imagined_game(states[rows], checked[rows])
            return failed

        return switch_decision(backend, checked, clipped, self.level, game=game)

    @torch.no_grad()
    def imagined_game(self, states: torch.Tensor, task_actions: torch.Tensor) -> torch.Tensor:
        """(B,) bool: the imagined game from F(z, u_task, u_o^k) passes for every valid candidate k.

        Args:
            states: (B, n).
            task_actions: (B, m_e).
        """
        sc, H = self.scenario, self.settings.horizon
        candidates, mask = self.bound.candidates(states)
        rows, cols = mask.nonzero(as_tuple=True)
        s = sc.successors(states[rows], task_actions[rows], candidates[rows, cols][:, None, :], check=False)[:, 0]
        ok = torch.ones(rows.shape[0], dtype=torch.bool, device=states.device)
        for _ in range(H):
            live = ok.nonzero(as_tuple=True)[0]
            if live.numel() == 0:
                break
            g = sc.margin(s[live], check=False)
            ok[live[~(g >= 0)]] = False  # NaN fails
            live = live[g >= 0]
            if live.numel() == 0:
                break
            u_e, u_o = self._imagined_actions(s[live])
            bad = torch.isnan(u_e).any(dim=1) | torch.isnan(u_o).any(dim=1)
            ok[live[bad]] = False
            live = live[~bad]
            if live.numel():
                s[live] = sc.step(s[live], u_e[~bad], u_o[~bad], check=False)
        live = ok.nonzero(as_tuple=True)[0]
        if live.numel():
            v = self.value(s[live])
            ok[live[~(v >= self.level)]] = False
        failures = torch.zeros(states.shape[0], dtype=torch.long, device=states.device)
        failures.index_add_(0, rows, (~ok).long())
        return failures == 0

    def _imagined_actions(self, states: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The imagined ego's π^shield(s) and the imagined opponent's greedy reply at s."""
        fb = self.fallback
        if isinstance(fb, MaxMinFallback) and fb.bound is self.bound and fb.value is self.value:
            decision = fb.decide(states)  # the attaining opponent candidate is the greedy reply
            return decision.actions.to(states.dtype), decision.opponent_actions
        u_e = fb(states).to(states.dtype)
        return u_e, greedy_opponent(self.scenario, self.value, self.bound, states, u_e)
