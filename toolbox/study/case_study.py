"""``toolbox study``: the paper's case study (Sec. 5) with the shipped BeliefSF — DirectCP vs JIST over δ.

For every δ of the grid, the filter runs at level δ; DirectCP draws N initial states from
Ω_δ = {V ≥ δ} and JIST from Ω_δ|h = {V ≥ δ, h_L ≥ 0}, both from the *same* proposal stream (seeded
by ``seed``). Because Ω_δ|h ⊂ Ω_δ and the closed loop is deterministic given z_0 and θ*, a state drawn
by both methods is rolled out once: the union of the two calibration sets is simulated, in fixed
shards, and each certificate reads its own N trials. Each certificate is exactly the one an
independent ``verify`` run with that seed would compute, up to float rounding from a different
batch composition.
"""

from __future__ import annotations

import multiprocessing

import json
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from toolbox.conformal.certificate import Certificate, certify
from toolbox.conformal.regions import SafeSetRegion, TrustedInferenceRegion, sample_region
from toolbox.conformal.studies import LevelSweep, baseline_level, rejection_rates
from toolbox.conformal.verify import check_safety_scores, rollout_in_shards
from toolbox.scenarios.base import InitialStates

__all__ = ["StudySettings", "StudyResult", "run_study", "QUICK", "FULL"]


@dataclass(frozen=True)
class StudySettings:
    """What the study computes.

    Attributes:
        n: N, calibration rollouts per certificate.
        confidence: β of each certificate (the family confidence is β × number of certificates).
        levels: the δ grid.
        seed: calibration seed (P_0 proposal stream).
        rejection_samples: fresh P_0 states for the rejection rates (their own seed stream).
        filter: "switch", "qp" or "gameplay".
        fallback: π^shield, "exact" (the max–min over E(z) plus the network) or "network".
        shard_size: rollouts per shard (fixed, so results do not depend on the workers).
        workers: processes for the rollouts (1 runs in this process).
        trajectory_seed: seed of the one closed-loop belief trajectory that is plotted.
    """

    n: int = 20000
    confidence: float = 1e-5
    levels: tuple[float, ...] = (0.0, 0.1, 0.2, 0.4, 0.6)
    seed: int = 0
    rejection_samples: int = 20000
    filter: str = "switch"
    shard_size: int = 2500
    workers: int = 2
    trajectory_seed: int = 7
    fallback: str = "exact"


FULL = StudySettings()
QUICK = replace(FULL, n=2000, levels=(0.0, 0.1, 0.3), rejection_samples=5000, shard_size=1000)


@dataclass
class StudyResult:
    """Everything the study measured; ``to_dict`` is what goes to JSON."""

    settings: StudySettings
    sweep: LevelSweep
    rows: list[dict]
    baseline: list[dict]
    rejection: dict
    wall_time_s: float
    figures: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        return {"settings": asdict(self.settings), "rows": self.rows, "baseline": self.baseline,
                "rejection": self.rejection, "family_confidence": self.sweep.family_confidence,
                "certificates": [c.to_dict() for c in self.sweep.certificates], "wall_time_s": self.wall_time_s,
                "figures": self.figures}

    def table(self) -> str:
        lines = [f"DirectCP vs JIST, N = {self.settings.n}, β = {self.settings.confidence:g} per certificate "
                 f"(family-wise β = {self.sweep.family_confidence:.2g} over {len(self.sweep.certificates)} "
                 f"certificates), T = 100, filter: {self.settings.filter}",
                 f"{'δ':>5} {'method':>8} {'k':>6} {'1−ε cert.':>10} {'1−k/N emp.':>11} {'inf.fail':>9} "
                 f"{'k∧inf.fail':>10} {'accept':>7} {'reject':>7}"]
        for r in self.rows:
            lines.append(f"{r['level']:5.2f} {r['method']:>8} {r['k']:6d} {100 * r['coverage']:9.2f}% "
                         f"{100 * r['empirical_safe_rate']:10.2f}% {r['inference_failures']:9d} "
                         f"{r['failures_with_inference_failure']:10d} {100 * r['acceptance_rate']:6.1f}% "
                         f"{100 * r['rejection_rate']:6.2f}%")
        lines.append("")
        lines.append("at equal coverage (DirectCP needs δ_baseline to certify JIST's 1−ε at δ):")
        for b in self.baseline:
            base = "not reached on the grid" if b["baseline_level"] is None else (
                f"δ_baseline = {b['baseline_level']:.2f}, DirectCP rejects {100 * b['directcp_rejection_rate']:.2f}%")
            lines.append(f"  JIST δ = {b['jist_level']:.2f}: 1−ε = {100 * b['jist_coverage']:.2f}%, rejects "
                         f"{100 * b['jist_rejection_rate']:.2f}%; {base}")
        lines.append(f"JIST's floor P(h_L < 0) = {100 * self.rejection['inference_rejection_rate']:.2f}%")
        return "\n".join(lines)


def _union(a: InitialStates, b: InitialStates) -> tuple[InitialStates, torch.Tensor, torch.Tensor]:
    """States of a then those of b not in a; the indices of a's and b's states in the union."""
    key = lambda z, t: z.numpy().tobytes() + int(t).to_bytes(4, "little")  # noqa: E731
    where: dict[bytes, int] = {}
    for i in range(len(a)):
        where.setdefault(key(a.states[i], a.true_types[i]), i)
    extra, index_b = [], []
    for i in range(len(b)):
        k = key(b.states[i], b.true_types[i])
        if k not in where:
            where[k] = len(a) + len(extra)
            extra.append(i)
        index_b.append(where[k])
    extra_t = torch.as_tensor(extra, dtype=torch.long)
    union = InitialStates(states=torch.cat([a.states, b.states[extra_t]]),
                          true_types=torch.cat([a.true_types, b.true_types[extra_t]]), n_drawn=a.n_drawn)
    return union, torch.arange(len(a)), torch.as_tensor(index_b, dtype=torch.long)


def _worker_init() -> None:
    torch.set_num_threads(1)


def run_study(settings: StudySettings, out_dir: str | Path, *, progress: bool = True,
              log=print) -> StudyResult:
    """Run the case study, write ``study.json`` and the figures into ``out_dir``, and return it."""
    from toolbox import scenarios
    from toolbox.filters import make_filter
    from toolbox.study import figures

    start = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    sc = scenarios.get("vehicle_pedestrian")
    V, h_L, adversary = sc.value, sc.inference_score, sc.adversary
    executor = ProcessPoolExecutor(settings.workers, mp_context=multiprocessing.get_context("spawn"),
                                   initializer=_worker_init) if settings.workers > 1 else None
    certificates: dict[tuple[str, float], Certificate] = {}
    try:
        for level in settings.levels:
            t0 = time.perf_counter()
            flt = make_filter(sc, settings.filter, level=level, fallback=settings.fallback)
            sd = sample_region(sc, SafeSetRegion(V, level), settings.n, settings.seed, progress=progress)
            sj = sample_region(sc, TrustedInferenceRegion(V, level, h_L), settings.n, settings.seed,
                               progress=progress)
            union, idx_d, idx_j = _union(sd.initial, sj.initial)
            rollouts = rollout_in_shards(sc, flt, adversary, union, horizon=sc.horizon,
                                         shard_size=settings.shard_size, executor=executor, progress=progress)
            check_safety_scores(rollouts)
            elapsed = time.perf_counter() - t0
            for method, sample, idx in (("directcp", sd, idx_d), ("jist", sj, idx_j)):
                unsafe, inf_failed = rollouts.unsafe[idx], rollouts.inference_failed[idx]
                certificates[(method, level)] = certify(
                    method, level, settings.n, int(unsafe.sum()), settings.confidence, seed=settings.seed,
                    horizon=sc.horizon, acceptance_rate=sample.acceptance_rate,
                    n_inference_failures=int(inf_failed.sum()),
                    n_failures_with_inference_failure=int((unsafe & inf_failed).sum()),
                    n_solver_failures=int((rollouts.solver_failures[idx] > 0).sum()), wall_time_s=elapsed,
                    scenario=sc.name, filter=flt.describe(), opponent="shipped adversary π_o(z, θ*)")
            log(f"δ = {level:g}: DirectCP {certificates[('directcp', level)]}")
            log(f"δ = {level:g}: JIST     {certificates[('jist', level)]}  ({len(union)} rollouts, {elapsed:.0f} s)")
    finally:
        if executor is not None:
            executor.shutdown()
    methods = ("directcp", "jist")
    levels = tuple(sorted(settings.levels))
    sweep = LevelSweep(levels=levels, methods=methods,
                       certificates=tuple(certificates[(m, d)] for m in methods for d in levels),
                       confidence=settings.confidence)
    rej = rejection_rates(sc, V, h_L, levels, n=settings.rejection_samples, seed=settings.seed)
    rows = []
    for m in methods:
        for d in levels:
            c = certificates[(m, d)]
            rows.append({"method": m, "level": d, "k": c.n_failures, "coverage": c.coverage,
                         "empirical_safe_rate": c.empirical_safe_rate, "inference_failures": c.n_inference_failures,
                         "failures_with_inference_failure": c.n_failures_with_inference_failure,
                         "acceptance_rate": c.acceptance_rate, "rejection_rate": rej.rate(m, d),
                         "solver_failures": c.n_solver_failures})
    baseline = []
    for d in levels:
        b = baseline_level(sweep, reference_level=d)
        baseline.append({"jist_level": d, "jist_coverage": certificates[("jist", d)].coverage,
                         "jist_rejection_rate": rej.rate("jist", d), "baseline_level": b,
                         "directcp_coverage": None if b is None else certificates[("directcp", b)].coverage,
                         "directcp_rejection_rate": None if b is None else rej.rate("directcp", b)})
    result = StudyResult(settings=settings, sweep=sweep, rows=rows, baseline=baseline, rejection=rej.to_dict(),
                         wall_time_s=0.0)
    result.figures = _figures(sc, V, h_L, adversary, settings, result, out)
    result.wall_time_s = time.perf_counter() - start
    (out / "study.json").write_text(json.dumps(result.to_dict(), indent=2, default=str) + "\n")
    return result


def _figures(sc, V, h_L, adversary, settings, result: StudyResult, out: Path) -> list[str]:
    from toolbox.filters import make_filter
    from toolbox.rollout import rollout
    from toolbox.study import figures

    paths = [figures.plot_coverage(result.rows, out / "coverage_vs_delta.png")]
    levels = list(result.sweep.levels)
    paths.append(figures.plot_rejection(levels, [result.rejection["directcp"][i] for i in range(len(levels))],
                                        [result.rejection["jist"][i] for i in range(len(levels))],
                                        [b["directcp_rejection_rate"] for b in result.baseline],
                                        out / "rejection_vs_delta.png"))
    ref = next((b for b in result.baseline if b["baseline_level"] is not None), result.baseline[0])
    reference_state = torch.tensor([0.0, 4.0, 15.0, 0.0, 0.0, 85.0, 10.0, 0.5, 0.5] + [1.0 / 9] * 9,
                                   dtype=sc.dtype)
    paths.append(figures.plot_level_set_slices(
        sc, V, h_L, {"δ_JIST": ref["jist_level"], "δ_baseline": ref["baseline_level"]},
        out / "level_set_slices.png", reference_state=reference_state))
    init = sc.sample_initial_states(64, np.random.default_rng(settings.trajectory_seed))
    flt = make_filter(sc, settings.filter, level=levels[0], fallback=settings.fallback)
    traj = rollout(sc, flt, adversary, init, record=True)
    # show the trajectory whose class belief stayed closest to uniform the longest (the deceptive kind)
    b_ped = traj.states[:, :, 7]
    i = int((b_ped - 0.5).abs().mean(dim=1).argmin())
    paths.append(figures.plot_belief_trajectory(
        traj.states[i].numpy(), sc.dt_s, sc.parameters.class_threshold, out / "belief_trajectory.png",
        title=f"b(ped) vs the adversary (true type: {sc.describe_type(int(init.true_types[i]))}, "
              f"J = {float(traj.safety_score[i]):.2f})"))
    return [str(p) for p in paths]
