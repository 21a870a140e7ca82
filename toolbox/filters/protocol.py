"""The filter protocol that verification and deployment share."""

from __future__ import annotations

import abc
import enum
from dataclasses import dataclass

import torch

from toolbox.scenarios.validation import BELIEF_TOLERANCE

__all__ = ["FilterStatus", "FilterOutput", "SafetyFilter", "Policy", "check_filter_inputs", "run_filter"]


class FilterStatus(enum.IntEnum):
    """Per-state outcome of one filter call."""

    TASK = 0            # the task action was kept
    FALLBACK = 1        # the value check failed; π^shield applied
    PROJECTED = 2       # (QP) the task action was projected onto the linearised constraint
    QP_INFEASIBLE = 3   # (QP) the QP was infeasible; π^shield applied
    QP_REJECTED = 4     # (QP) the projected action failed the true constraint; π^shield applied
    NAN_VALUE = 5       # V was NaN; treated as an intervention, π^shield applied
    EMPTY_BOUND = 6     # the opponent set was empty (no plausible type): nothing to check, π^shield applied
    TASK_CLIPPED = 7    # the task action lay outside the ego control box; clip(u_task) passed the check and was kept
    GAME_FAILED = 8     # (gameplay) the one-step check passed but the imagined game failed; π^shield applied


@dataclass(frozen=True)
class FilterOutput:
    """What a filter did on a batch.

    Attributes:
        actions: (B, m_e) filtered ego actions.
        intervened: (B,) bool, True where the filter overrode or projected the task action (every
            status but ``TASK`` and ``TASK_CLIPPED``: the clip is what F applies to u_task anyway).
        value: (B,) the value the decision used, min over the opponent set of V(F(z, u, u_o)); +inf
            where the set is empty (status ``EMPTY_BOUND``).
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

    @property
    def n_empty_bounds(self) -> int:
        """Rows whose opponent set was empty (π^shield applied)."""
        return int((self.status == FilterStatus.EMPTY_BOUND).sum())

    @property
    def n_clipped(self) -> int:
        """Rows whose task action was clipped to the control box and kept."""
        return int((self.status == FilterStatus.TASK_CLIPPED).sum())

    @staticmethod
    def empty(states: torch.Tensor, task_actions: torch.Tensor) -> "FilterOutput":
        """The output of a batch of 0 states."""
        return FilterOutput(actions=task_actions.detach().clone(),
                            intervened=torch.zeros(0, dtype=torch.bool, device=states.device),
                            value=torch.zeros(0, dtype=states.dtype, device=states.device),
                            status=torch.zeros(0, dtype=torch.int8, device=states.device))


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


def check_filter_inputs(scenario, states, task_actions) -> tuple[torch.Tensor, torch.Tensor, bool]:
    """The checks every filter makes on its inputs, the same for one state and for a batch.

    One state (n,) with one action (m_e,) is viewed as a batch of one row *before* any check, so both
    paths raise the same errors. In order: torch floating-point tensors; 1-D with 1-D or 2-D with 2-D;
    the widths ``scenario.state_dim`` and ``scenario.ego_control_dim``; the scenario's dtype and device
    (if it declares them) for the states and the states' dtype for the actions; as many action rows as
    states; finite values; and, if the scenario has ``check_states`` (an InteractionScenario), beliefs
    on the simplex within :data:`~toolbox.scenarios.validation.BELIEF_TOLERANCE`.

    Args:
        scenario: the filter's system (``state_dim``, ``ego_control_dim``; optionally ``dtype``,
            ``device``, ``check_states``).
        states: (B, n) or (n,).
        task_actions: (B, m_e) or (m_e,).

    Returns:
        (states (B, n), task_actions (B, m_e), whether the call was for one state).

    Raises:
        ValueError: naming ``states`` or ``task_actions`` and the expected shape, dtype or range.
    """
    n, m = scenario.state_dim, scenario.ego_control_dim
    for name, x, width in (("states", states, n), ("task_actions", task_actions, m)):
        if not isinstance(x, torch.Tensor):
            raise ValueError(f"{name} must be a torch.Tensor of shape (batch, {width}) or ({width},), got "
                             f"{type(x).__name__}")
        if not x.is_floating_point():
            raise ValueError(f"{name} must be a floating-point tensor, got {x.dtype}")
        if x.ndim not in (1, 2) or x.shape[-1] != width:
            raise ValueError(f"{name} must have shape (batch, {width}) or ({width},), got {tuple(x.shape)}")
    if states.ndim != task_actions.ndim:
        raise ValueError(f"task_actions must be 1-D with one state (n,) and 2-D with a batch (B, n); got states "
                         f"{tuple(states.shape)} and task_actions {tuple(task_actions.shape)}")
    single = states.ndim == 1
    if single:
        states, task_actions = states[None], task_actions[None]
    dtype, device = getattr(scenario, "dtype", None), getattr(scenario, "device", None)
    if dtype is not None and states.dtype != dtype:
        raise ValueError(f"states must be {dtype} like the scenario, got {states.dtype}")
    if device is not None and states.device != torch.device(device):
        raise ValueError(f"states must be on {device} like the scenario, got {states.device}")
    if task_actions.dtype != states.dtype or task_actions.device != states.device:
        raise ValueError(f"task_actions must be {states.dtype} on {states.device} like states, got "
                         f"{task_actions.dtype} on {task_actions.device}")
    if task_actions.shape[0] != states.shape[0]:
        raise ValueError(f"task_actions must have {states.shape[0]} rows (one per state), got {task_actions.shape[0]}")
    if states.shape[0] <= _SMALL_BATCH and states.device.type == "cpu" and _all_valid_numpy(scenario, states,
                                                                                          task_actions):
        return states, task_actions, single  # the common online case: one numpy pass, no torch op
    for name, x in (("states", states), ("task_actions", task_actions)):
        if not bool(torch.isfinite(x).all()):
            bad = (~torch.isfinite(x)).any(dim=-1).nonzero()[0].tolist()
            raise ValueError(f"{name} contains NaN or inf (first bad row {bad})")
    if callable(getattr(scenario, "check_states", None)) and states.shape[0]:
        scenario.check_states(states.detach(), "states")
    return states, task_actions, single


def run_filter(scenario, states, task_actions, decide) -> FilterOutput:
    """What every filter's ``filter`` does around its decision: check the inputs (:func:`check_filter_inputs`,
    the same for one state and a batch), answer a batch of 0 states with an empty output, run
    ``decide(states (B, n), task_actions (B, m_e)) -> FilterOutput``, and squeeze a one-state call's output."""
    states, task_actions, single = check_filter_inputs(scenario, states, task_actions)
    out = FilterOutput.empty(states, task_actions) if states.shape[0] == 0 else decide(states, task_actions)
    return out.row(0) if single else out


_SMALL_BATCH = 8


def _all_valid_numpy(scenario, states: torch.Tensor, task_actions: torch.Tensor) -> bool:
    """Whether the finiteness and belief checks of :func:`check_filter_inputs` pass, in numpy (fast for a few
    rows); on False the torch checks run and raise their messages."""
    import numpy as np

    z, u = states.detach().numpy(), task_actions.detach().numpy()
    if not (np.isfinite(z).all() and np.isfinite(u).all()):
        return False
    if not callable(getattr(scenario, "check_states", None)):
        return True
    system = getattr(scenario, "system", None)
    if system is None:
        return False  # let the scenario's own check decide
    offset = system.physical_dim
    for family in system.hypotheses.family_slices():
        b = z[:, family.start + offset:family.stop + offset]
        if (b < -BELIEF_TOLERANCE).any() or (np.abs(b.sum(axis=1) - 1.0) > BELIEF_TOLERANCE).any():
            return False
    return True
