"""``toolbox evaluate``: the quality of the shipped filters, measured with the toolbox's own rollouts.

From N starts in each filter's Ω_0 = {V ≥ 0} (P_0 restricted, seeded), the δ = 0 filter (switch by
default; ``filter_name`` and ``fallback`` choose it, see :func:`toolbox.filters.make_filter`) runs
against the shipped adversary for T = 100 steps. Reported: safe rate and completion; the same with
the opponent confined to Û(z) (the Inference Hypothesis enforced); safe rate conditional on inference
holding; failures with and without failed inference; and the volume P_0(V ≥ 0) of BeliefSF vs the
physical-space baseline.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from toolbox.pools import spawn_pool
from toolbox.conformal.regions import SafeSetRegion, sample_region
from toolbox.streams import generator, stream
from toolbox.conformal.verify import rollout_in_shards
from toolbox.identity import describe as _describe
from toolbox.rollout.closed_loop import RolloutResult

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

    def to_dict(self) -> dict:
        return asdict(self)

    def report(self) -> str:
        p = lambda x: f"{100 * x:6.2f} %"  # noqa: E731
        return "\n".join([
            f"Quality of the shipped filters of {self.scenario} (δ = 0 {self.filter} filters, {self.fallback} "
            f"fallback, {self.opponent_model} opponent model, N = {self.n} starts in each Ω_0, T = 100, "
            f"seed {self.seed})",
            f"opponent: {self.opponent}",
            f"BeliefSF  safe rate {p(self.belief_safe_rate)}   completion {p(self.belief_completion_rate)}",
            f"          progress by T {self.belief_mean_progress:.1f} m; time to complete "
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
            f"          progress by T {self.physical_mean_progress:.1f} m; time to complete "
            f"{self.physical_time_to_complete_s:.2f} s",
            f"Volume    P_0(V ≥ 0): BeliefSF {p(self.belief_volume)}   physical baseline {p(self.physical_volume)}",
            f"Task policy alone (no filter), same BeliefSF starts: safe {p(self.task_only_safe_rate)}   "
            f"completion {p(self.task_only_completion_rate)}   progress by T {self.task_only_mean_progress:.1f} m",
            f"wall time {self.wall_time_s:.0f} s",
        ])


def evaluate_quality(*, n_samples: int | None = None, seed: int = 0, workers: int = 2, shard_size: int = 2500,
                     out: str | Path | None = None, progress: bool = True, log=print, filter_name: str = "switch",
                     fallback: str = "exact", physical: bool = True, task_only: bool = True,
                     scenario: str = "vehicle_pedestrian", opponent_model: str = "typed", **deprecated
                     ) -> QualityReport:
    """Measure the shipped BeliefSF and physical baseline (see the module docstring).

    Args:
        n_samples: N, starts per filter (default 20000; ``n=`` is its deprecated name).
        seed: the seed (the starts use their own stream derived from it).
        workers: rollout processes.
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
    """
    from toolbox.checks import n_samples_keyword
    from toolbox.rollout.opponents import check_opponent_model, free_adversary

    n = n_samples_keyword("evaluate_quality", n_samples, deprecated, default=20000)
    check_opponent_model(opponent_model)
    from toolbox import scenarios
    from toolbox.filters import make_filter
    from toolbox.scenarios.capabilities import FilterNetworks, PhysicalBaseline, ProvidesNetworks, require

    start = time.perf_counter()
    sc = scenarios.get(scenario)
    quality_seed = stream(seed, "quality")  # its children are the proposal blocks; never a calibration stream
    belief = make_filter(sc, filter_name, level=0.0, fallback=fallback)
    physical_filter = make_filter(sc, filter_name, level=0.0, physical=True, fallback=fallback)
    # both make_filter calls have checked the filter networks and the physical baseline
    networks: FilterNetworks = require(sc, FilterNetworks)
    baseline: PhysicalBaseline = require(sc, PhysicalBaseline)
    if opponent_model == "typed":
        adversary_b = adversary_p = require(sc, ProvidesNetworks, purpose="the typed opponent model").adversary
    else:
        adversary_b, adversary_p = free_adversary(sc, belief), free_adversary(sc, physical_filter)
    init_b = sample_region(sc, SafeSetRegion(networks.value, 0.0), n, quality_seed, progress=progress).initial
    init_p = (sample_region(sc, SafeSetRegion(baseline.physical_value, 0.0), n, quality_seed, progress=progress).initial
              if physical else None)
    executor = spawn_pool(workers) if workers > 1 else None
    def _run(flt, initial, *, confine: bool, adversary) -> RolloutResult:
        return rollout_in_shards(sc, flt, adversary, initial, horizon=sc.horizon, shard_size=shard_size,
                                 executor=executor, progress=progress, confine_to_inferred_bound=confine)

    def _timed(flt, initial, *, confine: bool, adversary) -> tuple[RolloutResult, float]:
        t0 = time.perf_counter()
        result = _run(flt, initial, confine=confine, adversary=adversary)
        return result, (time.perf_counter() - t0) / sc.horizon

    nan = float("nan")
    try:
        rb, step_b = _timed(belief, init_b, confine=False, adversary=adversary_b)
        log(f"BeliefSF: safe {rb.safe_rate:.4f}, completion {rb.completion_rate:.4f}")
        rc = _run(belief, init_b, confine=True, adversary=adversary_b)
        log(f"BeliefSF, confined to Û: safe {rc.safe_rate:.4f}")
        rp, step_p = _timed(physical_filter, init_p, confine=False, adversary=adversary_p) if physical else (None, nan)
        if rp is not None:
            log(f"physical: safe {rp.safe_rate:.4f}, completion {rp.completion_rate:.4f}")
        rt = _run(None, init_b, confine=False, adversary=adversary_b) if task_only else None
    finally:
        if executor is not None:
            executor.shutdown()
    fresh = sc.sample_initial_states(n, generator(seed, "quality_volume"))
    with torch.no_grad():
        vol_b = float((networks.value(fresh.states) >= 0).float().mean())
        vol_p = float((baseline.physical_value(fresh.states) >= 0).float().mean())
    held = ~rb.inference_failed
    unsafe = rb.unsafe
    report = QualityReport(
        n=n, seed=seed, belief_safe_rate=rb.safe_rate, belief_completion_rate=rb.completion_rate,
        belief_inference_failure_rate=rb.inference_failure_rate,
        belief_safe_rate_inference_held=float((~unsafe[held]).float().mean()),
        belief_safe_rate_inference_failed=float((~unsafe[~held]).float().mean()) if bool((~held).any()) else float("nan"),
        belief_failures_inference_held=int((unsafe & held).sum()),
        belief_failures_inference_failed=int((unsafe & ~held).sum()),
        belief_confined_safe_rate=rc.safe_rate, belief_confined_completion_rate=rc.completion_rate,
        physical_safe_rate=rp.safe_rate if rp is not None else nan,
        physical_completion_rate=rp.completion_rate if rp is not None else nan,
        belief_volume=vol_b, physical_volume=vol_p,
        task_only_safe_rate=rt.safe_rate if rt is not None else nan,
        task_only_completion_rate=rt.completion_rate if rt is not None else nan,
        wall_time_s=time.perf_counter() - start, filter=filter_name, fallback=fallback,
        belief_intervention_rate=float(rb.interventions.float().mean()) / sc.horizon,
        physical_intervention_rate=float(rp.interventions.float().mean()) / sc.horizon if rp is not None else nan,
        belief_seconds_per_step=step_b, physical_seconds_per_step=step_p,
        scenario=scenario, opponent_model=opponent_model,
        opponent=_describe(adversary_b),
        belief_mean_progress=rb.mean_progress, physical_mean_progress=rp.mean_progress if rp is not None else nan,
        task_only_mean_progress=rt.mean_progress if rt is not None else nan,
        belief_time_to_complete_s=rb.mean_completion_step() * sc.dt_s,
        physical_time_to_complete_s=rp.mean_completion_step() * sc.dt_s if rp is not None else nan)
    if out is not None:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Path(out).write_text(json.dumps(report.to_dict(), indent=2) + "\n")
    return report
