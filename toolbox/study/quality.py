"""``toolbox evaluate``: the quality of a scenario's filters, measured with the toolbox's own rollouts.

From N starts in each filter's Ω_0 = {V ≥ 0} (P_0 restricted, seeded), the δ = 0 filter (switch by
default; ``filter_name`` and ``fallback`` choose it, see :func:`toolbox.filters.make_filter`) runs
against the scenario's adversary for its horizon T (100 steps for the running example). Reported: safe rate
and completion; the same with the opponent confined to Û(z) (the Inference Hypothesis enforced); safe rate conditional on inference
holding; failures with and without failed inference; and the volume P_0(V ≥ 0) of BeliefSF vs the
physical-space baseline.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch

from toolbox.checks import check_positive_int
from toolbox.conformal.regions import SafeSetRegion, sample_region
from toolbox.conformal.shards import rollout_in_shards
from toolbox.identity import describe as _describe
from toolbox.pools import spawn_pool, worker_count
from toolbox.rollout.closed_loop import RolloutResult
from toolbox.scenarios.base import InitialStates
from toolbox.streams import generator, stream

__all__ = ["QualityReport", "evaluate_quality"]


@dataclass(frozen=True)
class QualityReport:
    """Measured rates; every number comes from rollouts in this run."""

    n: int
    seed: int
    belief_safe_rate: float
    belief_completion_rate: float
    belief_inference_failure_rate: float
    belief_safe_rate_inference_held: float
    belief_safe_rate_inference_failed: float
    belief_failures_inference_held: int
    belief_failures_inference_failed: int
    belief_confined_safe_rate: float
    belief_confined_completion_rate: float
    physical_safe_rate: float
    physical_completion_rate: float
    belief_volume: float
    physical_volume: float
    task_only_safe_rate: float
    task_only_completion_rate: float
    wall_time_s: float
    filter: str = "switch"
    fallback: str = "exact"
    belief_intervention_rate: float = float("nan")
    physical_intervention_rate: float = float("nan")
    belief_seconds_per_step: float = float("nan")
    physical_seconds_per_step: float = float("nan")
    scenario: str = "vehicle_pedestrian"
    opponent_model: str = "typed"
    opponent: str = ""
    belief_mean_progress: float = float("nan")
    physical_mean_progress: float = float("nan")
    task_only_mean_progress: float = float("nan")
    belief_time_to_complete_s: float = float("nan")
    physical_time_to_complete_s: float = float("nan")
    horizon: int = 100

    def to_dict(self) -> dict:
        return asdict(self)

    def report(self) -> str:
        p = lambda x: f"{100 * x:6.2f} %"  # noqa: E731
        m = lambda x: "n/a" if math.isnan(x) else f"{x:.1f} m"  # noqa: E731  # progress: NaN when not declared
        return "\n".join([
            f"Quality of the filters of {self.scenario} (δ = 0 {self.filter} filters, {self.fallback} "
            f"fallback, {self.opponent_model} opponent model, N = {self.n} starts in each Ω_0, T = {self.horizon}, "
            f"seed {self.seed})",
            f"opponent: {self.opponent}",
            f"BeliefSF  safe rate {p(self.belief_safe_rate)}   completion {p(self.belief_completion_rate)}",
            f"          progress by T {m(self.belief_mean_progress)}; time to complete "
            f"{self.belief_time_to_complete_s:.2f} s (mean over completed trials)",
            f"          interventions on {p(self.belief_intervention_rate)} of steps; "
            f"{1e3 * self.belief_seconds_per_step:.2f} ms of rollout per step of N trials",
            f"          inference failed on {p(self.belief_inference_failure_rate)} of trajectories",
            f"          safe | inference held {p(self.belief_safe_rate_inference_held)}   "
            f"safe | inference failed {p(self.belief_safe_rate_inference_failed)}",
            f"          failures: {self.belief_failures_inference_failed} with failed inference, "
            f"{self.belief_failures_inference_held} with correct inference",
            f"          opponent confined to Û(z): safe {p(self.belief_confined_safe_rate)}   "
            f"completion {p(self.belief_confined_completion_rate)}",
            f"Physical  safe rate {p(self.physical_safe_rate)}   completion {p(self.physical_completion_rate)}   "
            f"interventions on {p(self.physical_intervention_rate)} of steps; "
            f"{1e3 * self.physical_seconds_per_step:.2f} ms per step",
            f"          progress by T {m(self.physical_mean_progress)}; time to complete "
            f"{self.physical_time_to_complete_s:.2f} s",
            f"Volume    P_0(V ≥ 0): BeliefSF {p(self.belief_volume)}   physical baseline {p(self.physical_volume)}",
            f"Task policy alone (no filter), same BeliefSF starts: safe {p(self.task_only_safe_rate)}   "
            f"completion {p(self.task_only_completion_rate)}   progress by T {m(self.task_only_mean_progress)}",
            f"wall time {self.wall_time_s:.0f} s",
        ])


@dataclass(frozen=True)
class _Contenders:
    """The two δ = 0 filters, what each one's starts are drawn from, and the opponent each one plays."""

    belief: Any
    physical: Any
    belief_value: Any
    physical_value: Any
    belief_adversary: Any
    physical_adversary: Any


def _contenders(sc, filter_name: str, fallback: str, opponent_model: str) -> _Contenders:
    """BeliefSF and the physical baseline at δ = 0 and their opponents (the shipped adversary, or each
    filter's own free adversary)."""
    from toolbox.filters import make_filter
    from toolbox.rollout.opponents import free_adversary
    from toolbox.scenarios.capabilities import FilterNetworks, PhysicalBaseline, ProvidesNetworks, require

    belief = make_filter(sc, filter_name, level=0.0, fallback=fallback)
    physical = make_filter(sc, filter_name, level=0.0, physical=True, fallback=fallback)
    # both make_filter calls have checked the filter networks and the physical baseline
    networks: FilterNetworks = require(sc, FilterNetworks)
    baseline: PhysicalBaseline = require(sc, PhysicalBaseline)
    if opponent_model == "typed":
        adversary_b = adversary_p = require(sc, ProvidesNetworks, purpose="the typed opponent model").adversary
    else:
        adversary_b, adversary_p = free_adversary(sc, belief), free_adversary(sc, physical)
    return _Contenders(belief, physical, networks.value, baseline.physical_value, adversary_b, adversary_p)


@dataclass(frozen=True)
class _Rollouts:
    """The measured rollouts (None: skipped) and the rollout seconds per step of N trials."""

    belief: RolloutResult
    confined: RolloutResult
    physical: RolloutResult | None
    task_only: RolloutResult | None
    belief_step_s: float
    physical_step_s: float


def _roll_out(sc, c: _Contenders, init_b: InitialStates, init_p: InitialStates | None, *, workers: int,
              shard_size: int, task_only: bool, progress: bool, log) -> _Rollouts:
    """BeliefSF (free and confined to Û), the physical baseline and the task policy alone, in fixed shards on
    ``workers`` processes (0: in this process; the outcomes are the same bit for bit)."""
    executor = spawn_pool(workers) if workers > 0 else None

    def run(flt, initial, adversary, *, confine: bool = False) -> tuple[RolloutResult, float]:
        t0 = time.perf_counter()
        result = rollout_in_shards(sc, flt, adversary, initial, horizon=sc.horizon, shard_size=shard_size,
                                   executor=executor, progress=progress, confine_to_inferred_bound=confine)
        return result, (time.perf_counter() - t0) / sc.horizon

    nan = float("nan")
    try:
        rb, step_b = run(c.belief, init_b, c.belief_adversary)
        log(f"BeliefSF: safe {rb.safe_rate:.4f}, completion {rb.completion_rate:.4f}")
        rc, _ = run(c.belief, init_b, c.belief_adversary, confine=True)
        log(f"BeliefSF, confined to Û: safe {rc.safe_rate:.4f}")
        rp, step_p = run(c.physical, init_p, c.physical_adversary) if init_p is not None else (None, nan)
        if rp is not None:
            log(f"physical: safe {rp.safe_rate:.4f}, completion {rp.completion_rate:.4f}")
        rt = run(None, init_b, c.belief_adversary)[0] if task_only else None
    finally:
        if executor is not None:
            executor.shutdown()
    return _Rollouts(rb, rc, rp, rt, step_b, step_p)


def _report(sc, c: _Contenders, r: _Rollouts, *, n: int, seed: int, filter_name: str, fallback: str,
            scenario: str, opponent_model: str, wall_time_s: float) -> QualityReport:
    """The report of the measured rollouts, with the volumes P_0(V ≥ 0) from fresh P_0 states."""
    fresh = sc.sample_initial_states(n, generator(seed, "quality_volume"))
    with torch.no_grad():
        vol_b = float((c.belief_value(fresh.states) >= 0).float().mean())
        vol_p = float((c.physical_value(fresh.states) >= 0).float().mean())
    nan = float("nan")
    rb, rp, rt = r.belief, r.physical, r.task_only
    held, unsafe = ~rb.inference_failed, rb.unsafe
    return QualityReport(
        n=n, seed=seed, belief_safe_rate=rb.safe_rate, belief_completion_rate=rb.completion_rate,
        belief_inference_failure_rate=rb.inference_failure_rate,
        belief_safe_rate_inference_held=float((~unsafe[held]).float().mean()),
        belief_safe_rate_inference_failed=float((~unsafe[~held]).float().mean()) if bool((~held).any()) else nan,
        belief_failures_inference_held=int((unsafe & held).sum()),
        belief_failures_inference_failed=int((unsafe & ~held).sum()),
        belief_confined_safe_rate=r.confined.safe_rate, belief_confined_completion_rate=r.confined.completion_rate,
        physical_safe_rate=rp.safe_rate if rp is not None else nan,
        physical_completion_rate=rp.completion_rate if rp is not None else nan,
        belief_volume=vol_b, physical_volume=vol_p,
        task_only_safe_rate=rt.safe_rate if rt is not None else nan,
        task_only_completion_rate=rt.completion_rate if rt is not None else nan,
        wall_time_s=wall_time_s, filter=filter_name, fallback=fallback,
        belief_intervention_rate=float(rb.interventions.float().mean()) / sc.horizon,
        physical_intervention_rate=float(rp.interventions.float().mean()) / sc.horizon if rp is not None else nan,
        belief_seconds_per_step=r.belief_step_s, physical_seconds_per_step=r.physical_step_s,
        scenario=scenario, opponent_model=opponent_model, opponent=_describe(c.belief_adversary),
        belief_mean_progress=rb.mean_progress, physical_mean_progress=rp.mean_progress if rp is not None else nan,
        task_only_mean_progress=rt.mean_progress if rt is not None else nan,
        belief_time_to_complete_s=rb.mean_completion_step() * sc.dt_s,
        physical_time_to_complete_s=rp.mean_completion_step() * sc.dt_s if rp is not None else nan,
        horizon=int(sc.horizon))


def evaluate_quality(*, n_samples: int = 20000, seed: int = 0, workers: int | None = None, shard_size: int = 2500,
                     out: str | Path | None = None, progress: bool = True, log=print, filter_name: str = "switch",
                     fallback: str = "exact", physical: bool = True, task_only: bool = True,
                     scenario: str = "vehicle_pedestrian", opponent_model: str = "typed") -> QualityReport:
    """Measure the shipped BeliefSF and physical baseline (see the module docstring).

    Args:
        n_samples: N, starts per filter.
        seed: the seed (the starts use their own stream derived from it).
        workers: rollout processes; 0 rolls out in this process, None (the default) starts one per available
            core (`toolbox.pools.available_cores`). The report is the same bit for bit (wall times aside).
        shard_size: rollouts per shard.
        out: also write the report as JSON here.
        progress: show progress bars.
        log: where progress lines go.
        filter_name: "switch", "qp" or "gameplay", for BeliefSF and the physical baseline.
        fallback: π^shield, "exact" or "network".
        physical: also roll out the physical baseline (else its fields are NaN).
        task_only: also roll out the unfiltered task policy (else its fields are NaN).
        scenario: a registered scenario with shipped networks.
        opponent_model: ``"typed"``: every filter plays the shipped adversary, confined to A*(x);
            ``"free"``: each filter plays `toolbox.rollout.opponents.free_adversary` of its own V,
            anywhere in D (the unfiltered task policy plays BeliefSF's).

    Returns:
        The measured `QualityReport`.

    Raises:
        ValueError: on a bad ``n_samples``, ``workers`` or ``shard_size``, or an unknown name.
    """
    from toolbox import scenarios
    from toolbox.rollout.opponents import check_opponent_model

    n = check_positive_int(n_samples, "n_samples")
    workers = worker_count(workers)
    check_positive_int(shard_size, "shard_size")
    check_opponent_model(opponent_model)
    start = time.perf_counter()
    sc = scenarios.get(scenario)
    quality_seed = stream(seed, "quality")  # its children are the proposal blocks; never a calibration stream
    contenders = _contenders(sc, filter_name, fallback, opponent_model)
    init_b = sample_region(sc, SafeSetRegion(contenders.belief_value, 0.0), n, quality_seed, progress=progress).initial
    init_p = (sample_region(sc, SafeSetRegion(contenders.physical_value, 0.0), n, quality_seed,
                            progress=progress).initial if physical else None)
    rollouts = _roll_out(sc, contenders, init_b, init_p, workers=workers, shard_size=shard_size,
                         task_only=task_only, progress=progress, log=log)
    report = _report(sc, contenders, rollouts, n=n, seed=seed, filter_name=filter_name, fallback=fallback,
                     scenario=scenario, opponent_model=opponent_model, wall_time_s=time.perf_counter() - start)
    if out is not None:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Path(out).write_text(json.dumps(report.to_dict(), indent=2) + "\n")
    return report
