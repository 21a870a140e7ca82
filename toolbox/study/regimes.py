"""``toolbox regimes``: the paper's two comparisons in every regime — scenario variant × opponent model.

For each (scenario, opponent model) pair, :func:`toolbox.study.run_study` runs the case study (DirectCP vs
JIST over δ, with the BeliefSF-vs-physical comparison) into ``out/SCENARIO-MODEL/``. The summary puts the
two comparisons side by side:

* BeliefSF against the physical-space baseline at δ = 0 on the same P_0 starts: safe rate, completion,
  intervention rate, mean progress by T, and the volume P_0(V ≥ 0);
* JIST against DirectCP at a reference δ (default 0.1): certified coverage 1−ε, and the rejection rates
  at equal coverage (δ_baseline).

``make demo`` runs it with `DEMO` settings: both shipped variants and both opponent models took 932 s of CPU
(user + system, every process) in one measured run, so on 2 idle cores they are expected to take under 10 minutes.
With more than one worker the regimes' studies run side by side, one per worker process (`_run_studies`); the
results are those of one study after the other, bit for bit.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from toolbox.study.case_study import FULL, StudyResult, StudySettings, run_study

__all__ = ["REGIMES", "DEMO", "RegimesResult", "run_regimes", "parse_regimes"]

REGIMES: tuple[tuple[str, str], ...] = (
    ("vehicle_pedestrian", "typed"), ("vehicle_pedestrian", "free"),
    ("vehicle_pedestrian_narrow", "typed"), ("vehicle_pedestrian_narrow", "free"),
)
"""The shipped regimes: the paper's parameters and the discriminating variant, each with both opponent models."""

DEMO = replace(FULL, n=5000, levels=(0.1, 0.3), baseline_max_steps=1, rejection_samples=10000, comparison_n=2000)
"""`make demo`'s per-regime settings: N = 5000 and β = 1e-5 per certificate, the δ grid {0.1, 0.3} and at most
one bisection step per JIST level, so that four studies fit the time budget. ``toolbox study --scenario NAME
--opponent-model MODEL`` runs one regime at the paper's N = 20 000 over the full grid."""


def parse_regimes(text: str) -> tuple[tuple[str, str], ...]:
    """``"SCENARIO:MODEL,SCENARIO:MODEL"`` (or ``all``) as (scenario, opponent model) pairs; ValueError otherwise.

    The model is what follows the last colon, so a scenario may be spelled ``package.module:attribute``:
    ``"examples.crossing:declaration:free"`` is the pair ``("examples.crossing:declaration", "free")``.
    """
    from toolbox.rollout.opponents import OPPONENT_MODELS

    if text.strip() == "all":
        return REGIMES
    pairs = []
    for item in (t.strip() for t in text.split(",") if t.strip()):
        name, sep, model = item.rpartition(":")
        if not sep or not name:
            raise ValueError(f"regimes must be SCENARIO:MODEL pairs, comma-separated (or 'all'), got {item!r}")
        if model not in OPPONENT_MODELS:
            raise ValueError(f"regime {item!r} must end in :MODEL, MODEL one of {OPPONENT_MODELS} (a scenario named "
                             f"package.module:attribute is written package.module:attribute:MODEL), got {model!r}")
        pairs.append((name, model))
    if not pairs or len(set(pairs)) != len(pairs):
        raise ValueError(f"regimes must name distinct SCENARIO:MODEL pairs, got {text!r}")
    return tuple(pairs)


@dataclass
class RegimesResult:
    """Every regime's study and the summary rows (``to_dict`` is what goes to ``regimes.json``)."""

    settings: StudySettings
    reference_level: float
    studies: dict[str, StudyResult]
    rows: list[dict] = field(default_factory=list)
    wall_time_s: float = 0.0

    def to_dict(self) -> dict:
        return {"settings": asdict(self.settings), "reference_level": self.reference_level, "rows": self.rows,
                "studies": {k: f"{k}/study.json" for k in self.studies}, "wall_time_s": self.wall_time_s}

    def table(self) -> str:
        p = lambda x: "   n/a " if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100 * x:6.2f}%"  # noqa: E731
        d = self.reference_level
        lines = [
            "The paper's two comparisons per regime (starts from P_0 at δ = 0 for the first; certificates at "
            f"N = {self.settings.n}, β = {self.settings.confidence:g} for the second)",
            f"{'regime':<34} {'':<9} {'safe':>7} {'compl.':>7} {'interv.':>7} {'progress':>9} {'P_0(V≥0)':>9}",
        ]
        for r in self.rows:
            for kind in ("BeliefSF", "physical"):
                m = r["comparison"].get(kind)
                if m is None:
                    continue
                prog = "n/a" if m["mean_progress"] is None else f"{m['mean_progress']:.1f} m"
                lines.append(f"{r['regime'] if kind == 'BeliefSF' else '':<34} {kind:<9} {p(m['safe_rate']):>7} "
                             f"{p(m['completion_rate']):>7} {p(m['intervention_rate']):>7} {prog:>9} "
                             f"{p(m['volume']):>9}")
        lines += ["", f"{'regime':<34} {'DirectCP 1−ε':>12} {'JIST 1−ε':>9} {'gain':>7} "
                      f"{'JIST rejects':>12} {'DirectCP rejects at equal 1−ε':>30}   (δ = {d:g})"]
        for r in self.rows:
            j = r["jist_vs_directcp"]
            gain = None if j["jist_coverage"] is None or j["directcp_coverage"] is None else \
                j["jist_coverage"] - j["directcp_coverage"]
            gain_text = "   n/a" if gain is None else f"{100 * gain:+6.2f}"
            if j["directcp_rejection_at_equal_coverage"] is not None:
                eq = f"{p(j['directcp_rejection_at_equal_coverage'])} (δ_b = {j['baseline_level']:.3g})"
            elif j["baseline_bracket"] is not None:
                eq = f"not reached up to δ = {j['baseline_bracket']:.3g} (> {p(j['bracket_rejection'])})"
            else:
                eq = "n/a"
            lines.append(f"{r['regime']:<34} {p(j['directcp_coverage']):>12} {p(j['jist_coverage']):>9} "
                         f"{gain_text:>7} {p(j['jist_rejection']):>12} {eq:>30}")
        lines.append(f"wall time {self.wall_time_s:.0f} s")
        return "\n".join(lines)


def _summary(scenario: str, model: str, study: StudyResult, reference_level: float) -> dict:
    rows = {(r["method"], r["level"]): r for r in study.rows}
    d_row, j_row = rows.get(("directcp", reference_level)), rows.get(("jist", reference_level))
    base = next((b for b in study.baseline if b["jist_level"] == reference_level), None)
    comparison = {}
    if study.comparison is not None:
        for kind, e in study.comparison["filters"].items():
            comparison[kind] = dict(e["all"], volume=e["volume"], opponent=e["opponent"])
    j = {"directcp_coverage": d_row["coverage"] if d_row else None,
         "jist_coverage": j_row["coverage"] if j_row else None,
         "directcp_rejection": d_row["rejection_rate"] if d_row else None,
         "jist_rejection": j_row["rejection_rate"] if j_row else None,
         "baseline_level": None, "directcp_rejection_at_equal_coverage": None, "baseline_bracket": None,
         "bracket_rejection": None}
    if base is not None:
        j["baseline_level"] = base["baseline_level"]
        j["directcp_rejection_at_equal_coverage"] = base["directcp_rejection_rate"]
        if base["baseline_level"] is None:
            j["baseline_bracket"], j["bracket_rejection"] = base["lower_level"], base["lower_rejection_rate"]
    return {"regime": f"{scenario} / {model}", "scenario": scenario, "opponent_model": model,
            "comparison": comparison, "jist_vs_directcp": j}


_RELATIVE_COST = {("vehicle_pedestrian_narrow", "free"): 4.0, ("vehicle_pedestrian", "free"): 3.4,
                  ("vehicle_pedestrian_narrow", "typed"): 3.0, ("vehicle_pedestrian", "typed"): 1.3}
"""The shipped regimes' relative study times (the wall times of one `make demo`, in 100 s): the pool starts the
longest first, so that the last ones to finish are short. Another regime counts as the longest."""


def _study_in_worker(settings: StudySettings, out: Path) -> tuple[StudyResult, list[str]]:
    """One regime's study in a worker process, its shards in that process; its log lines, to replay."""
    lines: list[str] = []
    result = run_study(settings, out, progress=False, log=lines.append, workers=0)
    return result, lines


def _run_studies(settings: StudySettings, out: Path, regimes: tuple[tuple[str, str], ...], *, progress: bool,
                 log) -> dict[str, StudyResult]:
    """Every regime's study, by key ``SCENARIO-MODEL`` in the order of ``regimes``.

    With ``settings.workers`` > 1 and more than one regime, the studies run side by side, one per worker
    process (each rolls out in its own process, the longest first), and each study's log lines are replayed
    when it finishes; otherwise one after the other here, each on a pool of ``settings.workers``. A trial's
    outcome does not depend on the process it runs in, so the results are the same bit for bit.
    """
    settings_of = {f"{sc}-{model}": replace(settings, scenario=sc, opponent_model=model) for sc, model in regimes}
    if settings.workers <= 1 or len(regimes) <= 1:
        studies: dict[str, StudyResult] = {}
        for key, s in settings_of.items():
            log(f"== regime {s.scenario}, {s.opponent_model} opponent model -> {out / key}")
            studies[key] = run_study(s, out / key, progress=progress, log=log)
        return studies
    from concurrent.futures import as_completed

    from toolbox.pools import spawn_pool

    longest_first = sorted(regimes, key=lambda r: -_RELATIVE_COST.get(r, math.inf))
    done: dict[str, StudyResult] = {}
    with spawn_pool(min(settings.workers, len(regimes))) as pool:
        futures = {}
        for sc, model in longest_first:
            key = f"{sc}-{model}"
            log(f"== regime {sc}, {model} opponent model -> {out / key} (in a worker process)")
            futures[pool.submit(_study_in_worker, settings_of[key], out / key)] = key
        for future in as_completed(futures):
            key = futures[future]
            done[key], lines = future.result()
            log(f"== regime {key} done:")
            for line in lines:
                log(f"   {line}")
    return {key: done[key] for key in settings_of}


def run_regimes(settings: StudySettings, out_dir: str | Path, *, regimes: tuple[tuple[str, str], ...] = REGIMES,
                reference_level: float = 0.1, progress: bool = True, log=print) -> RegimesResult:
    """Run the study in every regime into ``out_dir/SCENARIO-MODEL/`` and write ``regimes.json`` and
    ``regimes.md`` (the summary table) into ``out_dir``.

    Args:
        settings: the per-regime study settings (their ``scenario`` and ``opponent_model`` are replaced).
        out_dir: the output directory.
        regimes: (scenario, opponent model) pairs.
        reference_level: the δ of the JIST-vs-DirectCP row; must be on ``settings.levels``.
        progress: progress bars.
        log: progress lines.
    """
    if reference_level not in settings.levels:
        raise ValueError(f"reference_level must be one of the study's levels {settings.levels}, got {reference_level}")
    start = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    studies = _run_studies(settings, out, regimes, progress=progress, log=log)
    result = RegimesResult(settings=settings, reference_level=reference_level, studies=studies)
    result.rows = [_summary(scenario, model, studies[f"{scenario}-{model}"], reference_level)
                   for scenario, model in regimes]
    result.wall_time_s = time.perf_counter() - start
    (out / "regimes.json").write_text(json.dumps(result.to_dict(), indent=2, default=str) + "\n")
    (out / "regimes.md").write_text("```\n" + result.table() + "\n```\n")
    return result
