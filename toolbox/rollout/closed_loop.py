"""Batched closed-loop rollouts: the filtered ego against an opponent, with safety and inference bookkeeping."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch

from toolbox.filters.protocol import FilterStatus, SafetyFilter
from toolbox.rollout.opponents import confine, opponent_model_of
from toolbox.scenarios.base import InitialStates, InteractionScenario, OpponentBound

__all__ = ["RolloutResult", "rollout"]


@dataclass(frozen=True)
class RolloutResult:
    """Per-trial outcomes of N closed-loop rollouts over T steps.

    Attributes:
        safety_score: (N,) J = min_{t ∈ [0, T]} g(z_t); unsafe iff J < 0 (paper eq. 6).
        completed: (N,) bool, the task was completed at some t ≤ T.
        inference_failed: (N,) bool, u_o,t ∉ Û(z_t) at some t (the Inference Hypothesis broke).
        interventions: (N,) number of steps on which the filter modified the task action.
        solver_failures: (N,) number of steps on which the filter's solver failed (counted, never hidden).
        nan_values: (N,) number of steps on which V was NaN (treated as interventions).
        states: (N, T+1, n) trajectories if recorded, else None.
        empty_bounds: (N,) number of steps on which the filter's opponent set was empty (π^shield
            applied, ``FilterStatus.EMPTY_BOUND``); zeros if not given.
        progress: (N,) the task progress made by T, ``scenario.task_progress(z_T) − task_progress(z_0)``
            (e.g. metres along the road); None if the scenario does not define it.
        completion_step: (N,) the first step t at which the task was complete, −1 if never; None if
            not recorded.
        horizon: T, the number of steps rolled out (0 if not recorded).
    """

    safety_score: torch.Tensor
    completed: torch.Tensor
    inference_failed: torch.Tensor
    interventions: torch.Tensor
    solver_failures: torch.Tensor
    nan_values: torch.Tensor
    states: torch.Tensor | None = None
    empty_bounds: torch.Tensor | None = None
    progress: torch.Tensor | None = None
    completion_step: torch.Tensor | None = None
    horizon: int = 0

    def __post_init__(self) -> None:
        if self.empty_bounds is None:
            object.__setattr__(self, "empty_bounds", torch.zeros_like(self.nan_values))

    def select(self, index: torch.Tensor) -> "RolloutResult":
        """The trials at ``index`` (a bool mask or integer indices), in that order."""
        def pick(value):
            return None if value is None else value[index]

        return RolloutResult(
            safety_score=self.safety_score[index], completed=self.completed[index],
            inference_failed=self.inference_failed[index], interventions=self.interventions[index],
            solver_failures=self.solver_failures[index], nan_values=self.nan_values[index],
            states=pick(self.states), empty_bounds=pick(self.empty_bounds), progress=pick(self.progress),
            completion_step=pick(self.completion_step), horizon=self.horizon)

    # ---- permissiveness ---------------------------------------------------------------------------
    @property
    def intervention_rate(self) -> float:
        """The share of (trial, step) pairs on which the filter modified the task action (nan if T unknown)."""
        if self.horizon <= 0 or len(self) == 0:
            return float("nan")
        return float(self.interventions.double().sum()) / (len(self) * self.horizon)

    @property
    def mean_progress(self) -> float:
        """Mean task progress by T (nan if not recorded)."""
        if self.progress is None or len(self) == 0:
            return float("nan")
        return float(self.progress.double().mean())

    def mean_completion_step(self) -> float:
        """Mean first step of completion over the trials that completed (nan if none did or not recorded)."""
        if self.completion_step is None:
            return float("nan")
        done = self.completion_step >= 0
        return float(self.completion_step[done].double().mean()) if bool(done.any()) else float("nan")

    def __len__(self) -> int:
        return int(self.safety_score.shape[0])

    @property
    def unsafe(self) -> torch.Tensor:
        return self.safety_score < 0

    @property
    def n_failures(self) -> int:
        return int(self.unsafe.sum())

    @property
    def safe_rate(self) -> float:
        return 1.0 - self.n_failures / max(len(self), 1)

    @property
    def completion_rate(self) -> float:
        return float(self.completed.float().mean())

    @property
    def inference_failure_rate(self) -> float:
        return float(self.inference_failed.float().mean())

    @staticmethod
    def concatenate(parts: list["RolloutResult"]) -> "RolloutResult":
        def joined(name: str):
            return None if any(getattr(p, name) is None for p in parts) else torch.cat([getattr(p, name) for p in parts])

        horizons = {p.horizon for p in parts}
        return RolloutResult(
            safety_score=torch.cat([p.safety_score for p in parts]),
            completed=torch.cat([p.completed for p in parts]),
            inference_failed=torch.cat([p.inference_failed for p in parts]),
            interventions=torch.cat([p.interventions for p in parts]),
            solver_failures=torch.cat([p.solver_failures for p in parts]),
            nan_values=torch.cat([p.nan_values for p in parts]),
            states=joined("states"),
            empty_bounds=joined("empty_bounds"),  # never None (filled in by __post_init__)
            progress=joined("progress"),
            completion_step=joined("completion_step"),
            horizon=horizons.pop() if len(horizons) == 1 else 0,
        )


def _progress_made(scenario: InteractionScenario, z: torch.Tensor, progress_0: torch.Tensor | None
                   ) -> torch.Tensor | None:
    """``task_progress(z) − progress_0``, or None if the scenario does not define progress."""
    if progress_0 is None:
        return None
    progress_t = scenario.task_progress(z)
    assert progress_t is not None  # a scenario defines progress at every state or at none
    return progress_t - progress_0


@torch.no_grad()
def rollout(
    scenario: InteractionScenario,
    safety_filter: SafetyFilter | None,
    opponent: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    initial: InitialStates,
    *,
    horizon: int | None = None,
    task_policy: Callable[[torch.Tensor], torch.Tensor] | None = None,
    inference_bound: OpponentBound | None = None,
    record: bool = False,
    progress: Callable[[int], None] | None = None,
    confine_to_inferred_bound: bool = False,
) -> RolloutResult:
    """Roll out z_{t+1} = F(z_t, φ(z_t, π_task(z_t)), proj_{A*}(π_o(z_t, θ*))) for t < T.

    Args:
        scenario: the system.
        safety_filter: φ; ``None`` applies the task policy unfiltered.
        opponent: π_o(z, θ*) -> u_o; its output is projected into A*(x) = U_θ*(x) before it is applied
            (the typed opponent model), or clipped to D if the opponent declares
            ``opponent_model = "free"`` (see :mod:`toolbox.rollout.opponents`).
        initial: initial states z_0 and true types θ*.
        horizon: T (defaults to the scenario's).
        task_policy: π_task (defaults to the scenario's).
        inference_bound: the bound whose Inference Hypothesis is tracked (defaults to the filter's bound
            when it has one, else the scenario's inferred bound Û).
        record: keep the (N, T+1, n) trajectories.
        confine_to_inferred_bound: project the opponent's output onto Û(z) instead of A*(x) — the
            Inference Hypothesis enforced (a diagnostic; the human is then not physically its type).
        progress: called with 1 after every step (e.g. a tqdm ``update``).
    """
    T = scenario.horizon if horizon is None else int(horizon)
    if T <= 0:
        raise ValueError(f"horizon must be positive, got {T}")
    z = scenario.check_states(initial.states, "initial.states")
    theta = scenario.check_true_types(initial.true_types, z.shape[0], "initial.true_types")
    policy = task_policy or (lambda s: scenario.task_policy(s, check=False))
    model = opponent_model_of(opponent)
    bound = inference_bound
    if bound is None:
        bound = scenario.inferred_bound()
        filter_bound = getattr(safety_filter, "bound", None)
        if filter_bound is not None and hasattr(filter_bound, "thresholds"):
            bound = filter_bound
    N = z.shape[0]
    J = scenario.margin(z, check=False)
    completed = scenario.task_completed(z)
    completion_step = torch.where(completed, 0, -1).to(torch.int32)
    progress_0 = scenario.task_progress(z)
    inference_failed = torch.zeros(N, dtype=torch.bool, device=z.device)
    interventions = torch.zeros(N, dtype=torch.int32, device=z.device)
    solver_failures = torch.zeros(N, dtype=torch.int32, device=z.device)
    nan_values = torch.zeros(N, dtype=torch.int32, device=z.device)
    empty_bounds = torch.zeros(N, dtype=torch.int32, device=z.device)
    trajectory = [z]  # kept only if record
    for step in range(T):
        u_task = policy(z)
        if safety_filter is not None:
            out = safety_filter.filter(z, u_task)
            u_e = out.actions
            interventions += out.intervened.to(torch.int32)
            st = out.status
            solver_failures += ((st == FilterStatus.QP_INFEASIBLE) | (st == FilterStatus.QP_REJECTED)).to(torch.int32)
            nan_values += (st == FilterStatus.NAN_VALUE).to(torch.int32)
            empty_bounds += (st == FilterStatus.EMPTY_BOUND).to(torch.int32)
        else:
            u_e = u_task
        raw = opponent(z, theta).to(z.dtype)
        if confine_to_inferred_bound:
            thresholds = getattr(bound, "thresholds", None)
            u_o = scenario.project_to_inferred_bound(z, raw, thresholds)
        else:
            u_o = confine(scenario, model, z, theta, raw)
        inference_failed |= ~bound.contains(z, u_o)
        z = scenario.step(z, u_e, u_o, check=False)
        if not bool(torch.isfinite(z).all()):
            raise FloatingPointError("the closed loop produced a non-finite state; check the policies")
        J = torch.minimum(J, scenario.margin(z, check=False))
        now = scenario.task_completed(z)
        completion_step = torch.where(now & ~completed, step + 1, completion_step).to(torch.int32)
        completed |= now
        if record:
            trajectory.append(z)
        if progress is not None:
            progress(1)
    return RolloutResult(
        safety_score=J, completed=completed, inference_failed=inference_failed, interventions=interventions,
        solver_failures=solver_failures, nan_values=nan_values,
        states=torch.stack(trajectory, dim=1) if record else None, empty_bounds=empty_bounds,
        progress=_progress_made(scenario, z, progress_0),
        completion_step=completion_step, horizon=T,
    )
