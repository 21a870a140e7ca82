"""The filter protocol that verification and deployment share."""

from __future__ import annotations

import abc
import enum
import math
from dataclasses import dataclass

import torch

__all__ = ["FilterStatus", "FilterOutput", "SafetyFilter", "Policy", "check_level"]


class FilterStatus(enum.IntEnum):
    """Per-state outcome of one filter call."""

    TASK = 0            # the task action was kept
    FALLBACK = 1        # the value check failed; π^shield applied
    PROJECTED = 2       # (QP) the task action was projected onto the linearised constraint
    QP_INFEASIBLE = 3   # (QP) the QP was infeasible; π^shield applied
    QP_REJECTED = 4     # (QP) the projected action failed the true constraint; π^shield applied
    NAN_VALUE = 5       # V was NaN; treated as an intervention, π^shield applied
    GAME_FAILED = 8     # (gameplay) the one-step check passed but the imagined game failed; π^shield applied


@dataclass(frozen=True)
class FilterOutput:
    """What a filter did on a batch.

    Attributes:
        actions: (B, m_e) filtered ego actions.
        intervened: (B,) bool, True where the task action was modified.
        value: (B,) the value the decision used, min over the opponent set of V(F(z, u, u_o)).
        status: (B,) int, a :class:`FilterStatus` per state.
    """

    actions: torch.Tensor
    intervened: torch.Tensor
    value: torch.Tensor
    status: torch.Tensor

    def row(self, index: int) -> "FilterOutput":
        """The output of one row: actions (m_e,), the other fields 0-d."""
        return FilterOutput(actions=self.actions[index], intervened=self.intervened[index], value=self.value[index],
                            status=self.status[index])

    @property
    def n_solver_failures(self) -> int:
        return int(((self.status == FilterStatus.QP_INFEASIBLE) | (self.status == FilterStatus.QP_REJECTED)).sum())


class Policy(abc.ABC):
    """Anything that maps states (B, n) to actions (B, m)."""

    @abc.abstractmethod
    def __call__(self, states: torch.Tensor) -> torch.Tensor: ...


class SafetyFilter(abc.ABC):
    """φ(z, u_task) -> u: keeps, modifies or overrides the task action (paper Sec. 3)."""

    level: float

    @abc.abstractmethod
    def filter(self, states: torch.Tensor, task_actions: torch.Tensor) -> FilterOutput:
        """Filter a batch of task actions at a batch of information states."""

    def __call__(self, states: torch.Tensor, task_actions: torch.Tensor) -> FilterOutput:
        return self.filter(states, task_actions)

    def describe(self) -> str:
        return type(self).__name__

    def with_level(self, level: float) -> "SafetyFilter":
        """A copy of this filter at another δ."""
        raise NotImplementedError(f"{type(self).__name__} does not support with_level")


def check_level(level: float) -> float:
    """δ must be a finite real."""
    if isinstance(level, bool) or not isinstance(level, (int, float)) or not math.isfinite(level):
        raise ValueError(f"level must be a finite number, got {level!r}")
    return float(level)
