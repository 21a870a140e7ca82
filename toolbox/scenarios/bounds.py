"""The opponent sets a filter guards against: Û(z), the full box D, and the protocol they share.

An :class:`OpponentBound` gives, per state, finite candidate opponent actions (the vertices and centres of
boxes) with a mask of the valid ones; the filters take the worst case over them. The scenario makes its
own (:meth:`~toolbox.scenarios.base.InteractionScenario.inferred_bound`,
:meth:`~toolbox.scenarios.base.InteractionScenario.full_bound`).
"""

from __future__ import annotations

import abc
from typing import TYPE_CHECKING

import numpy as np
import torch

from toolbox.symbolic.boxes import box_vertices_and_centre

if TYPE_CHECKING:
    from toolbox.scenarios.base import InteractionScenario

__all__ = ["OpponentBound", "InferredBound", "FullBound", "candidate_box", "compact_candidates"]


class OpponentBound(abc.ABC):
    """A set of opponent actions that a filter guards against, given as finite candidates per state."""

    @abc.abstractmethod
    def candidates(self, states: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, K, m_o) candidate actions and a (B, K) bool mask of the valid ones."""

    @abc.abstractmethod
    def contains(self, states: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """(B,) bool: whether each action lies in the bound at its state."""

    def bounding_box(self, states: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(B, m_o) low and high corners of a box holding every valid candidate, and (B,) bool "has a
        valid candidate" (where False, the corners are 0). By default the box of the candidates."""
        candidates, mask = self.candidates(states)
        return candidate_box(candidates, mask)

    def describe(self) -> str:
        return type(self).__name__

    def boxes(self, states: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None:
        """The boxes whose union the bound is: (B, J, m_o) low and high corners and a (B, J) bool mask of
        the ones in the set, or None if the bound is not a union of boxes (opponent-set refinement,
        :mod:`toolbox.filters.refinement`, needs them)."""
        return None


def candidate_box(candidates: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Bounding box of the valid candidates (B, K, m) under mask (B, K): low, high (B, m) and (B,) any valid."""
    big = torch.finfo(candidates.dtype).max
    valid = mask[..., None]
    any_valid = mask.any(dim=1)
    low = torch.where(valid, candidates, torch.full_like(candidates, big)).amin(dim=1)
    high = torch.where(valid, candidates, torch.full_like(candidates, -big)).amax(dim=1)
    keep = any_valid[:, None]
    return torch.where(keep, low, 0.0), torch.where(keep, high, 0.0), any_valid


def compact_candidates(candidates: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Drop invalid and duplicate candidates; keep the first K_max columns (K_max = most valid in a row).

    The set of valid candidates per row is unchanged, so min over it is unchanged.
    """
    B, K, m = candidates.shape
    big = torch.finfo(candidates.dtype).max
    keyed = torch.where(mask[..., None], candidates, torch.full_like(candidates, big))
    order = torch.arange(K, device=candidates.device).expand(B, K)
    for j in reversed(range(m)):  # lexicographic sort by stable sorts, last key first
        col = torch.gather(keyed[..., j], 1, order)
        idx = torch.sort(col, dim=1, stable=True).indices
        order = torch.gather(order, 1, idx)
    sorted_c = torch.gather(keyed, 1, order[..., None].expand(B, K, m))
    sorted_m = torch.gather(mask, 1, order)
    duplicate = torch.zeros_like(sorted_m)
    duplicate[:, 1:] = (sorted_c[:, 1:] == sorted_c[:, :-1]).all(dim=-1)
    keep = sorted_m & ~duplicate
    k_max = max(int(keep.sum(dim=1).max()), 1) if B else 1  # a batch of 0 rows keeps one (masked) column
    front = torch.sort((~keep).to(torch.int8), dim=1, stable=True).indices[:, :k_max]
    return (
        torch.gather(sorted_c, 1, front[..., None].expand(B, k_max, m)),
        torch.gather(keep, 1, front),
    )


class InferredBound(OpponentBound):
    """Û(z) = ∪ of U_θ(x) over types θ with b(θ_f) ≥ ε_f in every family (paper eq. 5)."""

    def __init__(self, scenario: InteractionScenario, thresholds: tuple[float, ...]) -> None:
        self.scenario = scenario
        self.thresholds = scenario.resolve_thresholds(thresholds)  # validated; a mapping by family name too

    def candidates(self, states):
        return self.scenario.opponent_candidates(states, self.thresholds)

    def contains(self, states, actions):
        return self.scenario.in_inferred_bound(states, actions, self.thresholds, check=False)

    def boxes(self, states):
        """The type boxes U_θ(x) (B, n_types, m_o) and the plausibility mask b(θ_f) ≥ ε_f (B, n_types)."""
        low, high = self.scenario.type_boxes(states)
        return low, high, self.scenario.plausible_types(states, self.thresholds)

    def bounding_box(self, states):
        """The box of the union of the plausible type boxes: the box of the candidates, without them."""
        return self.scenario.inferred_bounding_box(states, self.thresholds)

    def describe(self) -> str:
        return f"inferred bound, thresholds={self.thresholds}"


class FullBound(OpponentBound):
    """The whole opponent control box D at every state."""

    def __init__(self, scenario: InteractionScenario) -> None:
        self.scenario = scenario
        low, high = (torch.as_tensor(np.asarray(b, dtype=np.float64)) for b in
                     (scenario.system.opponent.control_low, scenario.system.opponent.control_high))
        self._points = box_vertices_and_centre(low, high).to(dtype=scenario.dtype, device=scenario.device)

    def candidates(self, states):
        B = states.shape[0]
        pts = self._points.to(states.dtype)
        return pts.expand(B, *pts.shape), torch.ones(B, pts.shape[0], dtype=torch.bool, device=states.device)

    def bounding_box(self, states):
        B = states.shape[0]
        pts = self._points.to(states.dtype)
        low, high = pts.amin(dim=0).expand(B, -1), pts.amax(dim=0).expand(B, -1)
        return low, high, torch.ones(B, dtype=torch.bool, device=states.device)

    def contains(self, states, actions):
        low = self.scenario.opponent_control_low.to(actions.dtype)
        high = self.scenario.opponent_control_high.to(actions.dtype)
        return ((actions >= low) & (actions <= high)).all(dim=-1)

    def boxes(self, states):
        """D itself, one box per state."""
        B = states.shape[0]
        low = self.scenario.opponent_control_low.to(states.dtype).expand(B, 1, -1)
        high = self.scenario.opponent_control_high.to(states.dtype).expand(B, 1, -1)
        return low, high, torch.ones(B, 1, dtype=torch.bool, device=states.device)

    def describe(self) -> str:
        return "full opponent box D"
