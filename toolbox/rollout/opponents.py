"""Opponent policies: callables (states, true_types) -> actions; the rollout projects them into A*(x)."""

from __future__ import annotations

from typing import Callable, Protocol

import torch

from toolbox.scenarios.base import InteractionScenario, box_vertices_and_centre

__all__ = ["OpponentPolicy", "NominalOpponent", "GreedyOpponent", "RandomVertexOpponent"]


class OpponentPolicy(Protocol):
    def __call__(self, states: torch.Tensor, true_types: torch.Tensor) -> torch.Tensor: ...


class NominalOpponent:
    """The true type's nominal goal-reaching action: the centre of A*(x) = U_θ*(x)."""

    def __init__(self, scenario: InteractionScenario) -> None:
        self.scenario = scenario

    def __call__(self, states: torch.Tensor, true_types: torch.Tensor) -> torch.Tensor:
        low, high = self.scenario.true_type_box(states, true_types)
        return 0.5 * (low + high)

    def describe(self) -> str:
        return "nominal opponent: walks at the centre of its true type box (goal-reaching)"


class GreedyOpponent:
    """One-step greedy adversary: the vertex or centre of A*(x) that minimises V(F(z, u_e, u_o)).

    ``ego_policy`` gives the ego action it anticipates (e.g. the filtered task action).
    """

    def __init__(self, scenario: InteractionScenario, value: Callable, ego_policy: Callable) -> None:
        self.scenario = scenario
        self.value = value
        self.ego_policy = ego_policy

    def __call__(self, states: torch.Tensor, true_types: torch.Tensor) -> torch.Tensor:
        low, high = self.scenario.true_type_box(states, true_types)
        cands = box_vertices_and_centre(low, high)
        u_e = self.ego_policy(states)
        v = self.value(self.scenario.successors(states, u_e, cands, check=False))
        best = v.argmin(dim=1)
        return cands[torch.arange(states.shape[0]), best]

    def describe(self) -> str:
        return "greedy opponent: one-step argmin of V over the vertices of A*(x)"


class RandomVertexOpponent:
    """A random vertex of A*(x) each step, from a seeded generator (for data collection)."""

    def __init__(self, scenario: InteractionScenario, generator: torch.Generator) -> None:
        self.scenario = scenario
        self.generator = generator

    def __call__(self, states: torch.Tensor, true_types: torch.Tensor) -> torch.Tensor:
        low, high = self.scenario.true_type_box(states, true_types)
        pick = torch.rand(low.shape, generator=self.generator, dtype=low.dtype, device=low.device) < 0.5
        return torch.where(pick, high, low)

    def describe(self) -> str:
        return "random-vertex opponent"
