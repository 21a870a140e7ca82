"""``toolbox study``: the paper's case study (Sec. 5) with the shipped BeliefSF — DirectCP vs JIST over δ.

For every δ of the grid, the filter runs at level δ; DirectCP draws N initial states from
Ω_δ = {V ≥ δ} and JIST from Ω_δ|h = {V ≥ δ, h_L ≥ 0}, both from the *same* proposal stream (seeded
by ``seed``). Because Ω_δ|h ⊂ Ω_δ and the closed loop is deterministic given z_0 and θ*, a state drawn
by both methods is rolled out once: the union of the two calibration sets is simulated, in fixed
shards, and each certificate reads its own N trials. Each certificate goes through the one certification
path (`toolbox.conformal.certification.certify_trials`, as in ``verify``) and is, field for field
(wall time aside), the one an independent ``verify`` run with that seed computes: a trial's outcome does
not depend on the shard it runs in (``tests/test_studies.py`` checks the equality).

δ_baseline (the DirectCP level ≥ δ_JIST that certifies JIST's coverage) is located per JIST level by
bisection between the bracketing grid levels, with extra DirectCP certificates at the same N, β and
seed, computed by ``verify`` itself (``baseline_search="bisection"``, `study_directcp_certifier`), or
reported as the bracketing grid levels (``baseline_search="grid"``). The family-wise β counts every certificate run, the extra ones included.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from toolbox.conformal.certificate import METHODS, Certificate
from toolbox.conformal.certification import TrialCounts, certify_trials
from toolbox.conformal.checkpoint import CheckpointStore, fingerprint
from toolbox.conformal.regions import SafeSetRegion, TrustedInferenceRegion, sample_region
from toolbox.conformal.rejection import rejection_rates
from toolbox.conformal.shards import check_safety_scores, rollout_in_shards
from toolbox.conformal.studies import LevelSweep, directcp_certifier, locate_baseline_level
from toolbox.identity import describe
from toolbox.pools import spawn_pool
from toolbox.scenarios.base import InitialStates
from toolbox.scenarios.capabilities import PhysicalBaseline, ProvidesNetworks, missing_members, require, supports

__all__ = ["StudySettings", "StudyResult", "run_study", "certify_level", "study_directcp_certifier", "QUICK", "FULL"]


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
        workers: processes for the rollouts (0 or 1 runs in this process; the results do not depend on it).
        trajectory_seed: seed of the one closed-loop belief trajectory that is plotted.
        baseline_search: "bisection" (extra DirectCP certificates between the bracketing grid levels)
            or "grid" (report the two bracketing grid levels and both rejection rates).
        baseline_tolerance: bisection stops once δ_baseline is bracketed this tightly.
        baseline_max_steps: at most this many extra DirectCP certificates per JIST level.
        scenario: the registered scenario (its shipped networks are certified).
        opponent_model: ``"typed"`` (the shipped adversary, in A*(x); JIST's h_L is ``inference_score``) or
            ``"free"`` (the deterministic free adversary of the filter's V, anywhere in D; h_L is
            ``inference_score_free``).
        comparison_n: starts from P_0 for the BeliefSF-vs-physical comparison at δ = 0 (0, the dataclass
            default: skip it; `FULL` uses 2000, `QUICK` 500).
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
    baseline_search: str = "bisection"
    baseline_tolerance: float = 0.025
    baseline_max_steps: int = 4
    fallback: str = "exact"
    scenario: str = "vehicle_pedestrian"
    opponent_model: str = "typed"
    comparison_n: int = 0


FULL = StudySettings(comparison_n=2000)
QUICK = replace(FULL, n=2000, levels=(0.0, 0.1, 0.3), rejection_samples=5000, shard_size=1000, comparison_n=500)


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
    extra_certificates: list[Certificate] = field(default_factory=list)  # run to locate δ_baseline
    comparison: dict | None = None  # BeliefSF vs the physical baseline (`compare_filters`)

    @property
    def n_certificates(self) -> int:
        """Every certificate run: the grid's and the δ_baseline bisections'."""
        return len(self.sweep.certificates) + len(self.extra_certificates)

    @property
    def family_confidence(self) -> float:
        """Bonferroni β × every certificate run (grid and bisection), capped at 1."""
        return min(1.0, self.settings.confidence * self.n_certificates)

    def to_dict(self) -> dict:
        return {"settings": asdict(self.settings), "rows": self.rows, "baseline": self.baseline,
                "rejection": self.rejection, "family_confidence": self.family_confidence,
                "n_certificates": self.n_certificates, "grid_family_confidence": self.sweep.family_confidence,
                "certificates": [c.to_dict() for c in self.sweep.certificates],
                "extra_certificates": [c.to_dict() for c in self.extra_certificates], "wall_time_s": self.wall_time_s,
                "figures": self.figures, "comparison": self.comparison}

    def _horizon(self) -> str:
        """T of the certificates (one value, or every distinct one)."""
        horizons = sorted({c.horizon for c in self.sweep.certificates})
        return ", ".join(str(h) for h in horizons) or "n/a"

    def table(self) -> str:
        lines = []
        if self.comparison is not None:
            lines += [_comparison_table(self.comparison), ""]
        lines += [f"{self.settings.scenario}, {self.settings.opponent_model} opponent model: "
                 f"DirectCP vs JIST, N = {self.settings.n}, β = {self.settings.confidence:g} per certificate "
                 f"(family-wise β = {self.family_confidence:.2g} over {self.n_certificates} certificates: "
                 f"{len(self.sweep.certificates)} on the grid, {len(self.extra_certificates)} to locate δ_baseline), "
                 f"T = {self._horizon()}, filter: {self.settings.filter}",
                 f"{'δ':>5} {'method':>8} {'k':>6} {'1−ε cert.':>10} {'1−k/N emp.':>11} {'inf.fail':>9} "
                 f"{'k∧inf.fail':>10} {'accept':>7} {'reject':>7}"]
        for r in self.rows:
            lines.append(f"{r['level']:5.2f} {r['method']:>8} {r['k']:6d} {100 * r['coverage']:9.2f}% "
                         f"{100 * r['empirical_safe_rate']:10.2f}% {r['inference_failures']:9d} "
                         f"{r['failures_with_inference_failure']:10d} {100 * r['acceptance_rate']:6.1f}% "
                         f"{100 * r['rejection_rate']:6.2f}%")
        lines.append("")
        lines.append("at equal coverage (DirectCP needs δ_baseline ≥ δ to certify JIST's 1−ε at δ):")
        for b in self.baseline:
            lines.append(f"  JIST δ = {b['jist_level']:.2f}: 1−ε = {100 * b['jist_coverage']:.2f}%, rejects "
                         f"{100 * b['jist_rejection_rate']:.2f}%; {_describe_baseline(b)}")
        lines.append(f"JIST's floor P(h_L < 0) = {100 * self.rejection['inference_rejection_rate']:.2f}%")
        return "\n".join(lines)


def _describe_baseline(b: dict) -> str:
    """One line: δ_baseline, how it was located (bisection or the grid bracket), and the bracket's rejection rates."""
    if b["baseline_level"] is None:
        return f"not reached on the grid (DirectCP at δ = {b['lower_level']:.3g}: 1−ε = {100 * b['lower_coverage']:.2f}%)"
    text = (f"δ_baseline = {b['baseline_level']:.4g} [{b['search']}], DirectCP 1−ε = "
            f"{100 * b['directcp_coverage']:.2f}%, rejects {100 * b['directcp_rejection_rate']:.2f}%")
    if b["lower_level"] is None:
        return text + " (δ_baseline = δ)"
    where = f"{b['n_extra_certificates']} extra DirectCP certificates" if b["search"] == "bisection" else "grid"
    return (text + f"; not reached at δ = {b['lower_level']:.4g} (1−ε = {100 * b['lower_coverage']:.2f}%, rejects "
            f"{100 * b['lower_rejection_rate']:.2f}%; {where})")


def _union(a: InitialStates, b: InitialStates) -> tuple[InitialStates, torch.Tensor, torch.Tensor]:
    """States of a then those of b not in a; the indices of a's and b's states in the union."""
    key = lambda z, t: z.numpy().tobytes() + int(t).to_bytes(4, "little")  # noqa: E731
    where: dict[bytes, int] = {}
    for i in range(len(a)):
        where.setdefault(key(a.states[i], a.true_types[i]), i)
    extra: list[int] = []
    index_b: list[int] = []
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


def run_study(settings: StudySettings, out_dir: str | Path, *, progress: bool = True,
              log=print, checkpoint_dir: str | Path | None = None, workers: int | None = None) -> StudyResult:
    """Run the case study, write ``study.json`` and the figures into ``out_dir``, and return it.

    Every certificate, and every finished rollout shard, is checkpointed under ``checkpoint_dir`` (default
    ``out_dir/checkpoints``; `toolbox.conformal.checkpoint`): a killed study restarted with the same settings
    reads the finished certificates back instead of recomputing them, and gives identical results.

    ``workers`` overrides ``settings.workers`` (which ``study.json`` records) as the number of processes the
    shards run in (0 or 1: this process), e.g. for a study that already runs in a worker of `toolbox regimes`;
    the results do not depend on it.
    """
    from toolbox import scenarios
    from toolbox.study import figures  # noqa: F401  (fail fast on a missing matplotlib, before the rollouts)

    _check_baseline_settings(settings)  # before any rollout
    start = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    sc = scenarios.get(settings.scenario)
    V, h_L, adversary = networks = _networks(sc, settings)
    processes = settings.workers if workers is None else workers
    executor = spawn_pool(processes) if processes > 1 else None
    checkpoints = out / "checkpoints" if checkpoint_dir is None else Path(checkpoint_dir)
    try:
        certificates: dict[tuple[str, float], Certificate] = {}
        for level in settings.levels:
            certificates.update({(method, level): c for method, c in certify_level(
                sc, settings, level, checkpoints=checkpoints, networks=networks, executor=executor,
                progress=progress, log=log).items()})
        levels = tuple(sorted(settings.levels))
        sweep = LevelSweep(levels=levels, methods=METHODS,
                           certificates=tuple(certificates[(m, d)] for m in METHODS for d in levels),
                           confidence=settings.confidence)
        rej = rejection_rates(sc, V, h_L, levels, n_samples=settings.rejection_samples, seed=settings.seed)
        # the bisection's extra DirectCP certificates run on the same worker pool as the grid's
        certify_directcp = study_directcp_certifier(sc, settings, progress=progress, log=log,
                                                    checkpoints=checkpoints, executor=executor)
        baseline, extra = locate_baselines(sweep, rej, settings, certify_directcp)
        comparison = (compare_filters(sc, settings, executor=executor, progress=progress, log=log)
                      if settings.comparison_n > 0 else None)
    finally:
        if executor is not None:
            executor.shutdown()
    result = StudyResult(settings=settings, sweep=sweep, rows=_rows(sweep, rej), baseline=baseline,
                         rejection=rej.to_dict(), wall_time_s=0.0, extra_certificates=extra, comparison=comparison)
    result.figures = _figures(sc, V, h_L, adversary, settings, result, out)
    result.wall_time_s = time.perf_counter() - start
    (out / "study.json").write_text(json.dumps(result.to_dict(), indent=2, default=str) + "\n")
    return result


def certify_level(sc, settings: StudySettings, level: float, *, checkpoints: Path, networks: tuple | None = None,
                  executor=None, progress: bool = True, log=print) -> dict[str, Certificate]:
    """The study's two certificates at δ = ``level``, ``{"directcp": …, "jist": …}``: one rollout of the union of
    their calibration states, each certificate from its own N trials through `certify_trials` (the one
    certification path, as in `verify`), or restored from ``checkpoints``.

    Args:
        sc: the scenario.
        settings: N, β, seed, shard size, filter, fallback and opponent model of the study.
        level: δ.
        checkpoints: the study's checkpoint directory.
        networks: (V, h_L, opponent) of the opponent model (default: the scenario's, as the study uses them).
        executor: where the shards run (None: in this process).
        progress: show progress bars.
        log: called with one line per certificate.
    """
    from toolbox.filters import make_filter

    V, h_L, adversary = _networks(sc, settings) if networks is None else networks
    t0 = time.perf_counter()
    flt = make_filter(sc, settings.filter, level=level, fallback=settings.fallback)
    store = _checkpoint(checkpoints, settings, sc, flt, adversary, h_L, level)
    restored = {method: store.load_certificate(method) for method in METHODS}
    if all(c is not None for c in restored.values()):
        log(f"δ = {level:g}: DirectCP and JIST certificates restored from {store.directory}")
        return {method: c for method, c in restored.items() if c is not None}
    regions = {"directcp": SafeSetRegion(V, level), "jist": TrustedInferenceRegion(V, level, h_L)}
    samples = {m: sample_region(sc, region, settings.n, settings.seed, progress=progress) for m, region in regions.items()}
    union, idx_d, idx_j = _union(samples["directcp"].initial, samples["jist"].initial)
    rollouts = rollout_in_shards(sc, flt, adversary, union, horizon=sc.horizon, shard_size=settings.shard_size,
                                 executor=executor, progress=progress, checkpoint=store)
    check_safety_scores(rollouts)
    elapsed = time.perf_counter() - t0
    certificates: dict[str, Certificate] = {}
    for method, rows in (("directcp", idx_d), ("jist", idx_j)):
        old = restored[method]
        if old is not None:
            log(f"δ = {level:g}: {method} certificate restored from {store.directory}")
            certificates[method] = old
            continue
        certificates[method] = certify_trials(
            TrialCounts.of_rollouts(rollouts.select(rows)), region=regions[method], confidence=settings.confidence,
            seed=settings.seed, horizon=sc.horizon, acceptance_rate=samples[method].acceptance_rate,
            wall_time_s=elapsed, scenario=sc, safety_filter=flt, opponent=adversary)
        store.save_certificate(certificates[method], method)
    log(f"δ = {level:g}: DirectCP {certificates['directcp']}")
    log(f"δ = {level:g}: JIST     {certificates['jist']}  ({len(union)} rollouts, {elapsed:.0f} s)")
    return certificates


def _rows(sweep: LevelSweep, rates) -> list[dict]:
    """One row per (method, δ) of the grid: the certificate's counts beside the rejection rate."""
    rows = []
    for c in sweep.certificates:
        rows.append({"method": c.method, "level": c.level, "k": c.n_failures, "coverage": c.coverage,
                     "empirical_safe_rate": c.empirical_safe_rate, "inference_failures": c.n_inference_failures,
                     "failures_with_inference_failure": c.n_failures_with_inference_failure,
                     "acceptance_rate": c.acceptance_rate, "rejection_rate": rates.rate(c.method, c.level),
                     "solver_failures": c.n_solver_failures})
    return rows


def locate_baselines(sweep: LevelSweep, rates, settings: StudySettings, certify_directcp
                     ) -> tuple[list[dict], list[Certificate]]:
    """δ_baseline ≥ δ for every JIST level δ of the sweep: the baseline rows and the extra certificates run.

    Args:
        sweep: the grid certificates of both methods.
        rates: the rejection rates (they answer at any δ).
        settings: ``baseline_search``, ``baseline_tolerance`` and ``baseline_max_steps`` are used.
        certify_directcp: δ' -> the DirectCP certificate at δ' (cached, so a level reached by two
            bisections is run once); unused with ``baseline_search="grid"``.
    """
    _check_baseline_settings(settings)
    certifier = certify_directcp if settings.baseline_search == "bisection" else None
    rows, located_all = [], []
    extra: dict[float, Certificate] = {}
    for d in sweep.levels:
        located = locate_baseline_level(sweep, reference_level=d, certify_directcp=certifier,
                                        tolerance=settings.baseline_tolerance, max_steps=settings.baseline_max_steps)
        located_all.append(located)
        for c in located.extra_certificates:
            extra.setdefault(c.level, c)
        b, lower = located.level, located.lower_level
        rows.append({"jist_level": d, "jist_coverage": located.target_coverage,
                     "jist_rejection_rate": rates.rate("jist", d), "baseline_level": b,
                     "directcp_coverage": located.coverage,
                     "directcp_rejection_rate": None if b is None else rates.rate("directcp", b),
                     "search": located.search, "lower_level": lower, "lower_coverage": located.lower_coverage,
                     "lower_rejection_rate": None if lower is None else rates.rate("directcp", lower),
                     "tolerance": located.tolerance, "n_extra_certificates": located.n_extra_certificates,
                     "extra_levels": [c.level for c in located.extra_certificates]})
    unique = [extra[level] for level in sorted(extra)]  # = the certificates family_confidence(sweep, located_all) counts
    return rows, unique


def _check_baseline_settings(settings: StudySettings) -> None:
    if settings.baseline_search not in ("bisection", "grid"):
        raise ValueError(f"baseline_search must be 'bisection' or 'grid', got {settings.baseline_search!r}")
    if not settings.baseline_tolerance >= 1e-6:
        raise ValueError(f"baseline_tolerance must be ≥ 1e-6, got {settings.baseline_tolerance!r}")
    if isinstance(settings.baseline_max_steps, bool) or not isinstance(settings.baseline_max_steps, int) \
            or settings.baseline_max_steps < 0:
        raise ValueError(f"baseline_max_steps must be a non-negative integer, got {settings.baseline_max_steps!r}")


def study_directcp_certifier(sc, settings: StudySettings, *, progress: bool = True, log=print,
                             checkpoints: Path | None = None, executor=None) -> Callable[[float], Certificate]:
    """δ' -> the DirectCP certificate of the study's filter at δ' (N, β, seed, shard size and opponent of the
    study), cached by δ': `toolbox.conformal.studies.directcp_certifier`, that is `verify`, logged.

    Rollouts run on ``executor`` (the study's pool; None: in this process). With ``checkpoints``, each
    certificate (and its finished shards) is checkpointed by `verify` there, so a killed study does not redo
    a finished bisection step.
    """
    from toolbox.filters import make_filter

    _, _, adversary = _networks(sc, settings)
    directcp_at = directcp_certifier(
        sc, lambda level: make_filter(sc, settings.filter, level=level, fallback=settings.fallback),
        n_samples=settings.n, confidence=settings.confidence, seed=settings.seed, opponent=adversary,
        horizon=sc.horizon, shard_size=settings.shard_size, executor=executor, progress=progress,
        keep_trials=False, checkpoint_dir=checkpoints)
    logged: set[float] = set()

    def certify_directcp(level: float) -> Certificate:
        certificate = directcp_at(level)
        if level not in logged:
            logged.add(level)
            log(f"δ_baseline bisection, δ = {level:g}: DirectCP {certificate}")
        return certificate

    return certify_directcp


def _networks(sc, settings: StudySettings):
    """(V, h_L, opponent) the study certifies with: the shipped V, and the opponent model's h_L and opponent."""
    from toolbox.filters import make_filter
    from toolbox.rollout.opponents import check_opponent_model, free_adversary

    require(sc, ProvidesNetworks, purpose="the case study")
    if check_opponent_model(settings.opponent_model) == "typed":
        return sc.value, sc.inference_score, sc.adversary
    # the free adversary reads only the filter's V (and its ε), not its level: one for every δ
    return sc.value, sc.inference_score_free, free_adversary(sc, make_filter(sc, settings.filter, level=0.0,
                                                                              fallback=settings.fallback))


def compare_filters(sc, settings: StudySettings, *, executor=None, progress: bool = True, log=print) -> dict:
    """The paper's first comparison: BeliefSF against the physical-space baseline at δ = 0.

    The same ``settings.comparison_n`` starts from P_0 (their own seed stream, not the calibration one),
    each filter against the opponent model's opponent (typed: the shipped adversary for both; free: each
    filter's own free adversary). Reported per filter, over all starts and over the starts in its own
    Ω_0 = {V ≥ 0}: safe rate, completion, intervention rate, mean progress by T, time to complete, the
    inference failure rate; and the volume P_0(V ≥ 0). A scenario without the physical baseline capability
    (`toolbox.scenarios.capabilities.PhysicalBaseline`) reports BeliefSF alone, and says so in the log.
    """
    from toolbox.streams import generator
    from toolbox.filters import make_filter
    from toolbox.rollout.opponents import free_adversary

    initial = sc.sample_initial_states(settings.comparison_n, generator(settings.seed, "comparison"))
    out: dict = {"n": settings.comparison_n, "scenario": sc.name, "opponent_model": settings.opponent_model,
                 "filter": settings.filter, "fallback": settings.fallback, "filters": {}}
    kinds: tuple[tuple[str, bool], ...] = (("BeliefSF", False), ("physical", True))
    if not supports(sc, PhysicalBaseline):  # e.g. the corridor or a user's declaration: BeliefSF alone
        log(f"comparison: scenario {sc.name!r} has no physical baseline ({', '.join(missing_members(sc, PhysicalBaseline))}"
            "); BeliefSF alone")
        kinds = kinds[:1]
    for kind, physical in kinds:
        flt = make_filter(sc, settings.filter, level=0.0, physical=physical, fallback=settings.fallback)
        opponent = sc.adversary if settings.opponent_model == "typed" else free_adversary(sc, flt)
        r = rollout_in_shards(sc, flt, opponent, initial, horizon=sc.horizon, shard_size=settings.shard_size,
                              executor=executor, progress=progress)
        check_safety_scores(r)
        with torch.no_grad():
            # every make_filter filter has its V as .value; the SafetyFilter protocol does not declare it
            inside = flt.value(initial.states) >= 0  # type: ignore[attr-defined]
        entry: dict[str, Any] = {"opponent": describe(opponent), "volume": float(inside.float().mean())}
        for where, rows in (("all", torch.ones_like(inside)), ("omega0", inside)):
            entry[where] = _permissiveness(r, rows, sc.dt_s)
        out["filters"][kind] = entry
        log(f"comparison, {kind}: safe {entry['all']['safe_rate']:.4f}, completion "
            f"{entry['all']['completion_rate']:.4f}, interventions {entry['all']['intervention_rate']:.4f}")
    return out


def _permissiveness(r, rows: torch.Tensor, dt_s: float) -> dict:
    """The comparison's figures over the trials ``rows`` (a bool mask) of ``r``."""
    part = r.select(rows)
    if len(part) == 0:
        return {"n": 0}

    def number(x: float):
        return None if math.isnan(x) else x

    return {"n": len(part), "safe_rate": part.safe_rate, "completion_rate": part.completion_rate,
            "intervention_rate": part.intervention_rate, "mean_progress": number(part.mean_progress),
            "time_to_complete_s": number(part.mean_completion_step() * dt_s),
            "inference_failure_rate": part.inference_failure_rate}


def _comparison_table(c: dict) -> str:
    p = lambda x: "    n/a" if x is None else f"{100 * x:6.2f}%"  # noqa: E731
    lines = [f"BeliefSF vs the physical-space baseline ({c['scenario']}, {c['opponent_model']} opponent model, "
             f"δ = 0 {c['filter']} filters, {c['n']} starts from P_0; 'Ω_0': the starts in the filter's own Ω_0)",
             f"{'filter':<10} {'starts':<7} {'n':>6} {'safe':>7} {'compl.':>7} {'interv.':>7} {'progress':>9} "
             f"{'t_compl.':>8} {'inf.fail':>8} {'P_0(V≥0)':>9}"]
    for kind, e in c["filters"].items():
        for where in ("all", "omega0"):
            m = e[where]
            if not m.get("n"):
                lines.append(f"{kind:<10} {where:<7} {0:>6}")
                continue
            prog = "n/a" if m["mean_progress"] is None else f"{m['mean_progress']:.1f}"
            tc = "n/a" if m["time_to_complete_s"] is None else f"{m['time_to_complete_s']:.2f} s"
            lines.append(f"{kind:<10} {('P_0' if where == 'all' else 'Ω_0'):<7} {m['n']:>6} {p(m['safe_rate']):>7} "
                         f"{p(m['completion_rate']):>7} {p(m['intervention_rate']):>7} {prog:>9} {tc:>8} "
                         f"{p(m['inference_failure_rate']):>8} {p(e['volume']):>9}")
    return "\n".join(lines)


def _checkpoint(root: Path, settings: StudySettings, sc, flt, adversary, h_L, level: float) -> CheckpointStore:
    """The checkpoint of one δ of the study: keyed by everything its two certificates depend on (not the workers)."""
    identity = {"what": "study", "certificates": "with identity fields", "level": float(level), "n": settings.n, "confidence": settings.confidence,
                "scenario": sc.name, "opponent_model": settings.opponent_model,
                "seed": settings.seed, "shard_size": settings.shard_size, "horizon": sc.horizon,
                "filter": flt.describe(), "fingerprint": fingerprint(sc, flt, adversary, h_L)}
    return CheckpointStore(root, identity, kind=f"study-delta{level:g}")


def _figures(sc, V, h_L, adversary, settings, result: StudyResult, out: Path) -> list[str]:
    """The study's four figures; the slice and the trajectory read only the scenario's presentation
    (`toolbox.scenarios.presentation.resolve_presentation` of its declaration)."""
    from toolbox.filters import make_filter
    from toolbox.rollout import rollout
    from toolbox.scenarios.presentation import resolve_presentation
    from toolbox.study import figures

    presentation = resolve_presentation(sc.declaration)
    paths = [figures.plot_coverage(result.rows, out / "coverage_vs_delta.png")]
    levels = list(result.sweep.levels)
    paths.append(figures.plot_rejection(levels, [result.rejection["directcp"][i] for i in range(len(levels))],
                                        [result.rejection["jist"][i] for i in range(len(levels))],
                                        [b["directcp_rejection_rate"] for b in result.baseline],
                                        out / "rejection_vs_delta.png"))
    ref = next((b for b in result.baseline if b["baseline_level"] is not None), result.baseline[0])
    paths.append(figures.plot_level_set_slices(
        sc, V, h_L, {"δ_JIST": ref["jist_level"], "δ_baseline": ref["baseline_level"]},
        out / "level_set_slices.png", presentation=presentation))
    init = sc.sample_initial_states(64, np.random.default_rng(settings.trajectory_seed))
    flt = make_filter(sc, settings.filter, level=levels[0], fallback=settings.fallback)
    traj = rollout(sc, flt, adversary, init, horizon=presentation.horizon, record=True)
    states = traj.states
    assert states is not None  # record=True
    # show the trajectory whose traced belief stayed closest to uninformed the longest (the deceptive kind)
    traced, uninformed = states[:, :, presentation.belief_index], presentation.belief_reference
    assert uninformed is not None  # resolved
    i = int((traced - uninformed).abs().mean(dim=1).argmin())
    describe = getattr(sc, "describe_type", str)
    paths.append(figures.plot_belief_trajectory(
        states[i].numpy(), sc.dt_s, out / "belief_trajectory.png", presentation=presentation,
        title=f"{presentation.belief_label} vs the adversary (true type: {describe(int(init.true_types[i]))}, "
              f"J = {float(traj.safety_score[i]):.2f})"))
    return [str(p) for p in paths]
