"""The opponent league's rollouts in fixed shards, in this process or on a process pool, the same bit for bit.

`member_outcomes` is the ``evaluate`` of `toolbox.rollout.league.League.run` that ``toolbox attack`` and the
checkpoint selection of ``toolbox select`` (`toolbox.synthesis.selection`) both use: a feedback member rolls
out with `toolbox.conformal.shards.rollout_in_shards`, the model-predictive search runs its own batches of
starts as separate tasks. It lives here, in the layer of the shards and executors, so that synthesis (below
the studies) can run the league without importing `toolbox.study`. `select_members` picks members by name or
group (`MEMBER_GROUPS`).
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import numpy as np
import torch

from toolbox.conformal.shards import rollout_in_shards
from toolbox.rollout.closed_loop import RolloutResult
from toolbox.rollout.league import LeagueMember, ModelPredictiveSearch
from toolbox.scenarios.base import InitialStates

__all__ = ["MEMBER_GROUPS", "member_outcomes", "select_members"]

MEMBER_GROUPS = {
    "constant": lambda name: name.startswith("const_"),
    "lead_pursuit": lambda name: name.startswith("lead_pursuit"),
    "scripted": lambda name: name not in ("adversary", "mpc_search"),
    "all": lambda name: True,
}
"""Names accepted by ``--members`` besides the member names themselves."""


def select_members(members: list[LeagueMember], names: list[str] | tuple[str, ...] | None) -> list[LeagueMember]:
    """The members named in ``names`` (member names or `MEMBER_GROUPS`), in league order; all if None."""
    if names is None:
        return list(members)
    known = {m.name for m in members}
    for n in names:
        if n not in known and n not in MEMBER_GROUPS:
            raise ValueError(f"members: unknown member {n!r}; choose from {sorted(known | set(MEMBER_GROUPS))}")
    chosen = [m for m in members if m.name in names or any(MEMBER_GROUPS[g](m.name) for g in names
                                                            if g in MEMBER_GROUPS)]
    return chosen


def _search_chunk(member: ModelPredictiveSearch, safety_filter, states: np.ndarray, true_types: np.ndarray,
                  horizon: int) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """`ModelPredictiveSearch.search` on one chunk of starts, its outcomes as numpy arrays (what a worker
    process returns: exact, and picklable without torch's shared memory)."""
    sc = member.scenario
    initial = InitialStates(torch.tensor(states, dtype=sc.dtype, device=sc.device),
                            torch.tensor(true_types, dtype=torch.long, device=sc.device), len(states))
    with torch.no_grad():
        result, picks = member.search(safety_filter, initial, horizon)
    arrays = {f.name: getattr(result, f.name).cpu().numpy() for f in dataclasses.fields(RolloutResult)
              if isinstance(getattr(result, f.name), torch.Tensor)}
    return arrays, picks.cpu().numpy()


def _search(member: ModelPredictiveSearch, safety_filter, initial: InitialStates, executor,
            horizon: int) -> tuple[RolloutResult, torch.Tensor]:
    """The search's (rollouts, best plan per start), in the chunks of starts its own batches hold (so on
    ``executor`` or in this process, every batch and so every outcome is the same)."""
    per = max(1, member.max_rows // member.plans)
    chunks = [(initial.states[i:i + per].cpu().numpy(), initial.true_types[i:i + per].cpu().numpy())
              for i in range(0, len(initial), per)]
    if executor is None:
        done = [_search_chunk(member, safety_filter, s, t, horizon) for s, t in chunks]
    else:
        futures = [executor.submit(_search_chunk, member, safety_filter, s, t, horizon) for s, t in chunks]
        done = [f.result() for f in futures]
    parts = [RolloutResult(**{k: torch.from_numpy(v) for k, v in arrays.items()}, horizon=horizon)
             for arrays, _ in done]
    return RolloutResult.concatenate(parts), torch.from_numpy(np.concatenate([p for _, p in done]))


def member_outcomes(sc, safety_filter, initial: InitialStates, *, executor=None, shard_size: int = 500
                    ) -> Callable[[LeagueMember], tuple[RolloutResult, torch.Tensor]]:
    """``evaluate(member)`` for `League.run`: a member's rollouts from ``initial`` and its first actions, in
    fixed shards on ``executor`` (None: in this process); the outcomes are the same bit for bit either way.

    Feedback members roll out with `rollout_in_shards` (shard i is ``initial[i·S:(i+1)·S]``); the
    model-predictive search runs its batches of starts as separate tasks.

    Args:
        sc: the scenario.
        safety_filter: the filter under attack.
        initial: the league's starts.
        executor: a process pool (`toolbox.pools.spawn_pool`) or None.
        shard_size: S, starts per shard of a feedback member.
    """
    def evaluate(member: LeagueMember) -> tuple[RolloutResult, torch.Tensor]:
        if isinstance(member, ModelPredictiveSearch):
            result, best = _search(member, safety_filter, initial, executor, sc.horizon)
            return result, member.first_actions(initial, best)
        result = rollout_in_shards(sc, safety_filter, member, initial, horizon=sc.horizon, shard_size=shard_size,
                                   executor=executor, progress=False)
        with torch.no_grad():
            return result, member(initial.states, initial.true_types)

    return evaluate
