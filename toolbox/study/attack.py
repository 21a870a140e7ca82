"""``toolbox attack``: a shipped filter against the opponent league, on the same N starts in its Ω_0.

Starts are drawn from P_0 restricted to Ω_0 = {V ≥ 0} of the filter's own V (BeliefSF or, with
``physical``, the physical baseline) with `sample_region`. Every random stream comes from a numpy
SeedSequence with its own spawn key (``(ATTACK_STREAM, i)`` under the user's seed): stream 0 draws
the starts, stream 1 the model-predictive search's plans. Reported, per member and for the per-start
best response: safe rate, completion, inference failure rate, unsafe rate given failed / held
inference, and the share of failures with failed inference.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from toolbox.checks import check_positive_int
from toolbox.conformal.regions import SafeSetRegion, sample_region
from toolbox.conformal.shards import rollout_in_shards
from toolbox.pools import spawn_pool, worker_count
from toolbox.rollout.closed_loop import RolloutResult
from toolbox.rollout.league import League, LeagueMember, MemberResult, ModelPredictiveSearch, default_members
from toolbox.scenarios.base import InitialStates
from toolbox.streams import check_seed

__all__ = ["ATTACK_STREAM", "AttackReport", "MEMBER_GROUPS", "attack_stream", "member_outcomes", "run_attack",
           "select_members"]

ATTACK_STREAM = 0xA77AC
"""The spawn key under which every ``toolbox attack`` stream lives (apart from calibration and evaluate)."""

MEMBER_GROUPS = {
    "constant": lambda name: name.startswith("const_"),
    "lead_pursuit": lambda name: name.startswith("lead_pursuit"),
    "scripted": lambda name: name not in ("adversary", "mpc_search"),
    "all": lambda name: True,
}
"""Names accepted by ``--members`` besides the member names themselves."""


def attack_stream(seed: int, index: int) -> np.random.SeedSequence:
    """The ``index``-th stream of ``toolbox attack`` under ``seed``: SeedSequence(seed, spawn_key=(ATTACK_STREAM, index))."""
    return np.random.SeedSequence(check_seed(seed), spawn_key=(ATTACK_STREAM, int(index)))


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


@dataclass(frozen=True)
class AttackReport:
    """The measured league table of one filter; every number comes from rollouts in this run."""

    filter: str
    physical: bool
    n: int
    seed: int
    horizon: int
    mpc_plans: int
    mpc_pieces: int
    members: tuple[MemberResult, ...]
    best_response: MemberResult
    wins: tuple[tuple[str, int], ...]
    failure_wins: tuple[tuple[str, int], ...]
    wall_time_s: float
    scenario: str = "vehicle_pedestrian"
    opponent_model: str = "typed"

    def to_dict(self) -> dict:
        return {"scenario": self.scenario, "opponent_model": self.opponent_model,
                "filter": self.filter, "physical": self.physical, "n": self.n, "seed": self.seed,
                "horizon": self.horizon, "mpc_plans": self.mpc_plans, "mpc_pieces": self.mpc_pieces,
                "members": [m.to_dict() for m in self.members], "best_response": self.best_response.to_dict(),
                "wins": dict(self.wins), "failure_wins": dict(self.failure_wins), "wall_time_s": self.wall_time_s}

    @staticmethod
    def from_dict(data: dict) -> "AttackReport":
        return AttackReport(
            filter=data["filter"], physical=bool(data["physical"]), n=int(data["n"]), seed=int(data["seed"]),
            horizon=int(data["horizon"]), mpc_plans=int(data["mpc_plans"]), mpc_pieces=int(data["mpc_pieces"]),
            members=tuple(MemberResult.from_dict(m) for m in data["members"]),
            best_response=MemberResult.from_dict(data["best_response"]), wins=tuple(data["wins"].items()),
            failure_wins=tuple(data["failure_wins"].items()), wall_time_s=float(data["wall_time_s"]),
            scenario=str(data.get("scenario", "vehicle_pedestrian")),
            opponent_model=str(data.get("opponent_model", "typed")))

    def table(self) -> str:
        from toolbox.rollout.league import LeagueResult

        empty = torch.zeros(0)
        return LeagueResult(self.members, self.best_response, self.wins, self.failure_wins, empty, empty,
                            empty).table()

    def report(self) -> str:
        kind = "physical baseline" if self.physical else "BeliefSF"
        return "\n".join([
            f"{self.scenario}: {kind} {self.filter} filter (δ = 0) vs the opponent league ({self.opponent_model} "
            f"opponent model: every member confined to {'D' if self.opponent_model == 'free' else 'A*(x)'}): "
            f"N = {self.n} starts in Ω_0, T = {self.horizon}, seed {self.seed}" + (f", search M = {self.mpc_plans}, P = {self.mpc_pieces}"
                                                       if any(m.name == "mpc_search" for m in self.members) else ""),
            self.table(),
            "safe: J ≥ 0; interv.: share of steps with an intervention; inf.fail: u_o ∉ Û(z) at some step; unsafe|fail, unsafe|held: unsafe share given failed / "
            "held inference; fail w/ inf.: share of unsafe runs with failed inference; BR wins / fails: starts (all / "
            "unsafe) on which the member was the per-start best response (ties to the earlier member)",
            f"wall time {self.wall_time_s:.0f} s",
        ])

    def member(self, name: str) -> MemberResult:
        for m in self.members + (self.best_response,):
            if m.name == name:
                return m
        raise KeyError(name)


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


def run_attack(*, filter_name: str = "switch", physical: bool = False, n_samples: int = 2000, seed: int = 0,
               members: list[str] | tuple[str, ...] | None = None, mpc_plans: int = 32, mpc_pieces: int = 4,
               adversary=None, out: str | Path | None = None, progress: bool = True, log=print,
               fallback: str = "exact", scenario: str = "vehicle_pedestrian", opponent_model: str = "typed",
               workers: int | None = None, shard_size: int = 500) -> AttackReport:
    """Run the league against the shipped ``filter_name`` filter (see the module docstring).

    Args:
        filter_name: any name `toolbox.filters.make_filter` accepts ("switch", "qp", …).
        physical: the physical-space baseline networks instead of BeliefSF.
        n_samples: N, the number of starts.
        seed: the user's seed (streams are spawned from it, see `attack_stream`).
        members: member names or groups (`MEMBER_GROUPS`); None runs the whole league.
        mpc_plans: M, plans of the model-predictive search.
        mpc_pieces: P, pieces per plan.
        adversary: the learned member's network (None: the scenario's shipped adversary).
        out: write the report as JSON here.
        progress: show the rejection sampler's progress bar.
        log: one line per finished member (None: silent).
        fallback: the filter's π^shield, "exact" (default) or "network" (see `toolbox.filters.make_filter`).
        scenario: a registered scenario with shipped networks.
        opponent_model: ``"typed"`` (members confined to A*(x)) or ``"free"`` (to D).
        workers: rollout processes; 0 rolls out in this process, None (the default) starts one per available
            core (`toolbox.pools.available_cores`). The report is the same bit for bit (wall time aside).
        shard_size: starts per shard of a feedback member (`member_outcomes`).

    Returns:
        The measured `AttackReport`.

    Raises:
        ValueError: on a bad ``n_samples``, ``workers`` or ``shard_size``, an unknown name, or ``members``
            that select no member.
    """
    from toolbox import scenarios
    from toolbox.filters import make_filter
    from toolbox.rollout.opponents import check_opponent_model
    from toolbox.scenarios.capabilities import FilterNetworks, PhysicalBaseline, ProvidesNetworks, require

    n = check_positive_int(n_samples, "n_samples")
    workers = worker_count(workers)
    check_positive_int(shard_size, "shard_size")
    check_opponent_model(opponent_model)
    start = time.perf_counter()
    sc = scenarios.get(scenario)
    flt = make_filter(sc, filter_name, level=0.0, physical=physical, fallback=fallback)
    value = getattr(flt, "value", None)
    if value is None:  # make_filter has checked the capability
        value = (require(sc, PhysicalBaseline).physical_value if physical
                 else require(sc, FilterNetworks).value)
    if adversary is None:
        adversary = require(sc, ProvidesNetworks, purpose="run_attack's default adversary",
                            hint="pass adversary=").adversary
    pool = default_members(sc, flt, adversary=adversary,
                           mpc_plans=mpc_plans, mpc_pieces=mpc_pieces, seed=attack_stream(seed, 1),
                           opponent_model=opponent_model)
    chosen = select_members(pool, list(members) if members is not None else None)
    if not chosen:
        raise ValueError(f"members: {members!r} selects no league member")
    initial = sample_region(sc, SafeSetRegion(value, 0.0), n, attack_stream(seed, 0), progress=progress).initial
    executor = spawn_pool(workers) if workers > 0 else None
    try:
        evaluate = member_outcomes(sc, flt, initial, executor=executor, shard_size=shard_size)
        result = League(sc, flt, chosen).run(initial, log=log, evaluate=evaluate)
    finally:
        if executor is not None:
            executor.shutdown()
    report = AttackReport(filter=filter_name, physical=bool(physical), n=n, seed=int(seed), horizon=sc.horizon,
                          mpc_plans=int(mpc_plans), mpc_pieces=int(mpc_pieces), members=result.members,
                          best_response=result.best_response, wins=result.wins, failure_wins=result.failure_wins,
                          wall_time_s=round(time.perf_counter() - start, 1), scenario=scenario,
                          opponent_model=opponent_model)
    if out is not None:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Path(out).write_text(json.dumps(report.to_dict(), indent=2) + "\n")
    return report
