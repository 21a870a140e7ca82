"""``toolbox attack``: a shipped filter against the opponent league, on the same N starts in its Ω_0.

Starts are drawn from P_0 restricted to Ω_0 = {V ≥ 0} of the filter's own V (BeliefSF or, with
``physical``, the physical baseline) with `sample_region`. Every random stream comes from a numpy
SeedSequence with its own spawn key (``(ATTACK_STREAM, i)`` under the user's seed): stream 0 draws
the starts, stream 1 the model-predictive search's plans. Reported, per member and for the per-start
best response: safe rate, completion, inference failure rate, unsafe rate given failed / held
inference, and the share of failures with failed inference. The league runs in shards with
`toolbox.conformal.league_shards.member_outcomes` (re-exported here).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from toolbox.checks import check_positive_int
from toolbox.conformal.league_shards import MEMBER_GROUPS, member_outcomes, select_members
from toolbox.conformal.regions import SafeSetRegion, sample_region
from toolbox.pools import spawn_pool, worker_count
from toolbox.rollout.league import League, MemberResult, default_members, search_constants
from toolbox.streams import check_seed
from toolbox.synthesis.scripted_opponents import lead_pursuit_applies

__all__ = ["ATTACK_STREAM", "AttackReport", "MEMBER_GROUPS", "attack_stream", "member_outcomes", "run_attack",
           "select_members"]

ATTACK_STREAM = 0xA77AC
"""The spawn key under which every ``toolbox attack`` stream lives (apart from calibration and evaluate)."""


def attack_stream(seed: int, index: int) -> np.random.SeedSequence:
    """The ``index``-th stream of ``toolbox attack`` under ``seed``: SeedSequence(seed, spawn_key=(ATTACK_STREAM, index))."""
    return np.random.SeedSequence(check_seed(seed), spawn_key=(ATTACK_STREAM, int(index)))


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
                           opponent_model=opponent_model, include_lead_pursuit=lead_pursuit_applies(sc),
                           mpc_constants=search_constants(sc.opponent_control_dim))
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
