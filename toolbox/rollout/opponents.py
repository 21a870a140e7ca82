"""Opponent policies: callables (states, true_types) -> actions, and the two opponent models.

An *opponent model* says where the human's actions are confined (the rollout applies it):

* ``"typed"`` (the paper's): θ* ~ b_0 and every action is projected into A*(x) = U_θ*(x), the true type's
  box. Whether inference fails depends on the draw of θ*, not only on z_0.
* ``"free"``: a deterministic adversary acting anywhere in the physical set D (actions are clipped to D).
  θ* plays no role; inference fails when it leaves Û(z), so failure is a function of z_0.

An opponent declares its model with an ``opponent_model`` attribute (``"typed"`` when absent);
`FreeOpponent` wraps any policy as a free one.
"""

from __future__ import annotations

from typing import Callable, Protocol

import torch

from toolbox.scenarios.base import InteractionScenario, box_vertices_and_centre, compact_candidates

__all__ = ["OpponentPolicy", "NominalOpponent", "GreedyOpponent", "RandomVertexOpponent", "FreeOpponent",
           "OPPONENT_MODELS", "opponent_model_of", "check_opponent_model", "confine", "opponent_box",
           "free_adversary", "TaskActionPolicy", "FREE_STRIKE_MARGIN"]

OPPONENT_MODELS = ("typed", "free")


def check_opponent_model(opponent_model: str, name: str = "opponent_model") -> str:
    """``opponent_model`` if it is one of `OPPONENT_MODELS`, else a ValueError naming ``name``."""
    if opponent_model not in OPPONENT_MODELS:
        raise ValueError(f"{name} must be one of {OPPONENT_MODELS}, got {opponent_model!r}")
    return opponent_model


def opponent_model_of(opponent) -> str:
    """The opponent model an opponent declares (its ``opponent_model`` attribute; ``"typed"`` if absent)."""
    return check_opponent_model(getattr(opponent, "opponent_model", "typed"), "opponent.opponent_model")


def opponent_box(scenario: InteractionScenario, opponent_model: str, states: torch.Tensor,
                 true_types: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, m_o) low and high of where the opponent may act: A*(x) (typed) or D (free)."""
    if check_opponent_model(opponent_model) == "typed":
        return scenario.true_type_box(states, true_types)
    shape = (states.shape[0], scenario.opponent_control_dim)
    low = scenario.opponent_control_low.to(states.device, states.dtype).expand(shape)
    high = scenario.opponent_control_high.to(states.device, states.dtype).expand(shape)
    return low, high


def confine(scenario: InteractionScenario, opponent_model: str, states: torch.Tensor, true_types: torch.Tensor,
            actions: torch.Tensor) -> torch.Tensor:
    """The opponent's actions as applied: projected into A*(x) (typed) or clipped to D (free)."""
    if check_opponent_model(opponent_model) == "typed":
        return scenario.project_to_true_type(states, true_types, actions)
    low, high = opponent_box(scenario, "free", states, true_types)
    return torch.minimum(torch.maximum(actions, low), high)


class FreeOpponent:
    """``policy`` as a free opponent: its actions are clipped to D, not projected into A*(x).

    Args:
        scenario: the system.
        policy: (states, true_types) -> actions; for the free model it should not read ``true_types``
            (then inference failure is a function of z_0).
        description: what ``describe()`` returns before the model's note (defaults to the policy's own).
    """

    opponent_model = "free"

    def __init__(self, scenario: InteractionScenario, policy: Callable, description: str | None = None) -> None:
        if not callable(policy):
            raise ValueError(f"policy must be callable (states, true_types) -> actions, got {policy!r}")
        self.scenario = scenario
        self.policy = policy
        self._description = description

    def __call__(self, states: torch.Tensor, true_types: torch.Tensor) -> torch.Tensor:
        raw = self.policy(states, true_types).to(states.dtype)
        return confine(self.scenario, "free", states, true_types, raw)

    def describe(self) -> str:
        inner = self._description
        if inner is None:
            describe = getattr(self.policy, "describe", None)
            inner = describe() if callable(describe) else type(self.policy).__name__
        return f"{inner} [free: anywhere in D]"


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
    """One-step greedy adversary: the candidate action that minimises V(F(z, u_e, u_o)).

    Typed: the candidates are the vertices and centre of A*(x). Free: the centres of the plausible type
    boxes (inside Û(z)), the vertices of Û's bounding box and a 3×3 grid over D; an action outside Û(z) is chosen
    only if it lowers V by more than ``strike_margin`` below the best action inside (it hides inside the
    inferred bound until a strike pays: deceive, then strike). Under the free model it does not read θ*,
    so it is a deterministic function of z.

    Args:
        scenario: the system.
        value: V, (B, n) -> (B,).
        ego_policy: the ego action it anticipates (e.g. the filtered task action).
        opponent_model: ``"typed"`` or ``"free"`` (see the module).
        thresholds: ε of Û for the free candidates (default: the scenario's).
        strike_margin: free only: the V gain an action outside Û must bring over the best action inside
            (0: a plain greedy over D ∪ Û, which leaves Û almost always).
    """

    def __init__(self, scenario: InteractionScenario, value: Callable, ego_policy: Callable, *,
                 opponent_model: str = "typed", thresholds=None, strike_margin: float = 0.0) -> None:
        self.scenario = scenario
        self.value = value
        self.ego_policy = ego_policy
        self.opponent_model = check_opponent_model(opponent_model)
        self.thresholds = thresholds
        if not (isinstance(strike_margin, (int, float)) and 0.0 <= strike_margin < float("inf")):
            raise ValueError(f"strike_margin must be a finite number >= 0, got {strike_margin!r}")
        self.strike_margin = float(strike_margin)

    def candidates(self, states: torch.Tensor, true_types: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, K, m_o) the actions it chooses among and (B, K) the penalty added to V at each."""
        if self.opponent_model == "typed":
            low, high = self.scenario.true_type_box(states, true_types)
            cands = box_vertices_and_centre(low, high)
            return cands, torch.zeros(cands.shape[:2], dtype=states.dtype, device=states.device)
        low, high = opponent_box(self.scenario, "free", states, true_types)
        m = low.shape[-1]
        levels = torch.tensor([0.0, 0.5, 1.0], dtype=states.dtype, device=states.device)
        grid = torch.cartesian_prod(*([levels] * m)).reshape(-1, m)  # (3^m, m)
        d_grid = low[:, None] + grid[None] * (high - low)[:, None]
        # inside Û: the centres of the plausible type boxes (duplicates dropped); an empty Û leaves the rest
        t_low, t_high = self.scenario.type_boxes(states)
        centres, mask = compact_candidates(0.5 * (t_low + t_high), self.scenario.plausible_types(states, self.thresholds))
        centres = torch.where(mask[..., None], centres, d_grid[:, grid.shape[0] // 2][:, None])
        big = torch.finfo(states.dtype).max / 4
        centre_penalty = torch.where(mask, 0.0, big).to(states.dtype)
        # the vertices of Û's bounding box and the grid of D: penalised where they leave Û
        b_low, b_high, _ = self.scenario.inferred_bounding_box(states, self.thresholds)
        corners = box_vertices_and_centre(b_low, b_high)[:, :-1]
        probes = torch.cat([corners, d_grid], dim=1)
        B, G = probes.shape[:2]
        inside = self.scenario.in_inferred_bound(states.repeat_interleave(G, 0), probes.reshape(B * G, m),
                                                 self.thresholds, check=False).reshape(B, G)
        probe_penalty = torch.where(inside, 0.0, self.strike_margin).to(states.dtype)
        return torch.cat([centres, probes], dim=1), torch.cat([centre_penalty, probe_penalty], dim=1)

    def __call__(self, states: torch.Tensor, true_types: torch.Tensor) -> torch.Tensor:
        cands, penalty = self.candidates(states, true_types)
        u_e = self.ego_policy(states)
        v = self.value(self.scenario.successors(states, u_e, cands, check=False)) + penalty
        best = v.argmin(dim=1)
        return cands[torch.arange(states.shape[0]), best]

    def describe(self) -> str:
        if self.opponent_model == "free":
            return (f"greedy opponent: one-step argmin of V over Û(z)'s type-box centres, its bounding box and a grid "
                    f"of D, leaving Û "
                    f"only for a V gain > {self.strike_margin:g} [free]")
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


class TaskActionPolicy:
    """z -> π_task(z): the ego action an opponent anticipates when it does not run the filter (picklable)."""

    def __init__(self, scenario: InteractionScenario) -> None:
        self.scenario = scenario

    def __call__(self, states: torch.Tensor) -> torch.Tensor:
        return self.scenario.task_policy(states, check=False)


FREE_STRIKE_MARGIN = 0.1
"""The free adversary's default ``strike_margin`` (chosen on its own seeds, see docs/results.md)."""


def free_adversary(scenario: InteractionScenario, safety_filter, *, strike_margin: float = FREE_STRIKE_MARGIN
                   ) -> GreedyOpponent:
    """The free model's default opponent: a deterministic deceive-then-strike greedy adversary in D.

    At each step it takes the action that minimises the filter's own V(F(z, π_task(z), u_o)) among the
    centres of the plausible type boxes (inside Û(z)), the vertices of Û's bounding box and a 3×3 grid of
    D, where an action
    outside Û(z) must beat the best inside action by ``strike_margin`` (`GreedyOpponent`). It
    anticipates the task action (not the filtered one), costs one V evaluation per candidate and step,
    and never reads θ*: inference failure is a function of z_0.

    Args:
        scenario: the system.
        safety_filter: the filter under test; its ``value`` is minimised and its bound's ε define Û.
        strike_margin: see `GreedyOpponent`.
    """
    value = getattr(safety_filter, "value", None)
    if value is None:
        raise ValueError("safety_filter must have a value function (attribute `value`) for the free adversary")
    bound = getattr(safety_filter, "bound", None)
    thresholds = getattr(bound, "thresholds", None)
    return GreedyOpponent(scenario, value, TaskActionPolicy(scenario), opponent_model="free", thresholds=thresholds,
                          strike_margin=strike_margin)
