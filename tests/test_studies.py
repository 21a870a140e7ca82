"""Studies over δ: the Bonferroni family confidence, δ_baseline, and rejection rates against closed forms."""

import dataclasses
import math

import numpy as np
import pytest
import torch

from toolbox import scenarios
from toolbox.conformal import (
    EVALUATION_STREAM,
    LevelSweep,
    baseline_level,
    certify,
    compare_at_equal_coverage,
    rejection_rates,
    directcp_certifier,
    family_confidence,
    locate_baseline_level,
    sample_region,
    sweep_levels,
    verify,
)
from toolbox.filters import SwitchFilter
from toolbox.scenarios.corridor import CorridorParameters

BETA = 1e-3


@pytest.fixture(scope="module")
def corridor():
    return scenarios.get("corridor", parameters=CorridorParameters(horizon_steps=12))


def certificate(method, level, k, n=1000, confidence=BETA):
    return certify(method, level, n, k, confidence, seed=0, horizon=10, acceptance_rate=0.5,
                   n_inference_failures=0, n_failures_with_inference_failure=0, wall_time_s=0.0)


def constructed_sweep(directcp_failures, jist_failures, levels=(0.1, 0.3, 0.5, 0.7)):
    """A sweep whose k per (method, δ) is chosen, so its coverages are known without rollouts."""
    certificates = [certificate("directcp", d, k) for d, k in zip(levels, directcp_failures)]
    certificates += [certificate("jist", d, k) for d, k in zip(levels, jist_failures)]
    return LevelSweep(levels=levels, methods=("directcp", "jist"), certificates=tuple(certificates), confidence=BETA)


# ---- the family confidence ------------------------------------------------------------------------------
def test_family_confidence_is_bonferroni_and_reported_beside_each_beta():
    sweep = constructed_sweep([40, 30, 20, 10], [15, 12, 9, 6])
    assert sweep.n_certificates == 8
    assert sweep.family_confidence == pytest.approx(8 * BETA)
    for row in sweep.table():
        assert row["confidence"] == BETA and row["family_confidence"] == sweep.family_confidence
        assert row["empirical_safe_rate"] == 1 - row["n_failures"] / row["n_samples"]
        assert row["coverage"] == 1 - row["violation"] < row["empirical_safe_rate"]
    assert "family β" in sweep.format_table() and "safe 1−k/N" in sweep.format_table()
    many = LevelSweep(levels=tuple(0.01 * i for i in range(60)), methods=("directcp",),
                      certificates=tuple(certificate("directcp", 0.01 * i, 5, confidence=0.05) for i in range(60)),
                      confidence=0.05)
    assert many.family_confidence == 1.0  # β·m = 3 is capped: nothing is claimed


def test_sweep_round_trips_through_json():
    sweep = constructed_sweep([40, 30, 20, 10], [15, 12, 9, 6])
    again = LevelSweep.from_json(sweep.to_json())
    assert again == sweep and again.family_confidence == sweep.family_confidence


def test_sweep_rejects_misordered_or_mixed_certificates():
    good = constructed_sweep([4, 3], [2, 1], levels=(0.1, 0.2))
    with pytest.raises(ValueError, match="certificates must hold 4"):
        LevelSweep(levels=good.levels, methods=good.methods, certificates=good.certificates[:3], confidence=BETA)
    with pytest.raises(ValueError, match="ordered method-major"):
        LevelSweep(levels=good.levels, methods=good.methods, certificates=good.certificates[::-1], confidence=BETA)
    with pytest.raises(ValueError, match="confidence"):
        LevelSweep(levels=good.levels, methods=good.methods, certificates=good.certificates, confidence=0.5)
    with pytest.raises(ValueError, match="levels must be distinct"):
        LevelSweep(levels=(0.1, 0.1), methods=good.methods, certificates=good.certificates, confidence=BETA)


# ---- δ_baseline -----------------------------------------------------------------------------------------
def test_baseline_level_is_the_smallest_level_where_directcp_reaches_jist_coverage():
    # JIST at δ = 0.1 has k = 15; DirectCP reaches that coverage first at δ = 0.5 (k = 15 too).
    sweep = constructed_sweep([40, 30, 15, 10], [15, 12, 9, 6])
    assert baseline_level(sweep) == 0.5
    # Reference δ = 0.3 (k = 12): DirectCP's k ≤ 12 first at δ = 0.7.
    assert baseline_level(sweep, reference_level=0.3) == 0.7
    # Non-monotone DirectCP: the smallest qualifying δ wins, not the last crossing.
    assert baseline_level(constructed_sweep([40, 14, 30, 10], [15, 12, 9, 6])) == 0.3
    # Never reached on the grid.
    assert baseline_level(constructed_sweep([40, 30, 20, 16], [15, 12, 9, 6])) is None


def test_baseline_level_needs_both_methods_and_a_grid_reference():
    sweep = constructed_sweep([40, 30, 15, 10], [15, 12, 9, 6])
    with pytest.raises(ValueError, match="level must be a grid level"):
        baseline_level(sweep, reference_level=0.2)
    only = LevelSweep(levels=(0.1,), methods=("jist",), certificates=(certificate("jist", 0.1, 3),), confidence=BETA)
    with pytest.raises(ValueError, match="directcp"):
        baseline_level(only)


# ---- sweeps and rejection rates on the corridor ---------------------------------------------------------
def test_sweep_levels_certifies_each_method_and_level_like_verify(corridor):
    make = lambda level: SwitchFilter(corridor, corridor.value, corridor.fallback, level=level)  # noqa: E731
    sweep = sweep_levels(corridor, make, [0.5, 0.1], n_samples=300, confidence=0.01, seed=5, progress=False)
    assert sweep.levels == (0.1, 0.5) and sweep.methods == ("directcp", "jist")
    assert sweep.family_confidence == pytest.approx(4 * 0.01)
    single = verify(corridor, make(0.5), method="jist", n_samples=300, confidence=0.01, seed=5,
                    progress=False).certificate
    assert sweep.certificate("jist", 0.5).same_result_as(single)
    with pytest.raises(ValueError, match="level is set by sweep_levels"):
        sweep_levels(corridor, make, [0.1], n_samples=10, confidence=0.1, seed=0, level=0.3)


def test_rejection_rates_match_the_corridor_closed_forms(corridor):
    n, levels = 20000, (0.1, 0.3, 0.6)
    rates = rejection_rates(corridor, corridor.value, corridor.inference_score, levels, n_samples=n, seed=9)
    b_max, eps = corridor.parameters.rogue_belief_max, corridor.parameters.class_threshold

    def close(measured, exact):
        return abs(measured - exact) <= 4 * math.sqrt(exact * (1 - exact) / n)

    for level, directcp, jist in zip(levels, rates.directcp, rates.jist):
        assert close(directcp, level)  # P(V < δ) = P(|r| > 1 − δ) = δ
        assert close(jist, 1 - (1 - level) * (1 - eps / b_max))  # reject iff V < δ or h_L < 0
        assert jist >= directcp
        assert rates.rate("directcp", level) == directcp and rates.rate("jist", level) == jist
    assert close(rates.inference_rejection_rate, eps / b_max)  # P(b(rogue) < ε) = ε / b_max
    assert close(rates.rate("directcp", 0.45), 0.45)  # off the grid, from the stored values
    assert rates.n_nan == 0 and rates.n_samples == n


def test_rejection_states_are_a_stream_apart_from_calibration(corridor):
    calibration = sample_region(corridor, None, 50, seed=9).initial.states
    evaluation = sample_region(corridor, None, 50, np.random.SeedSequence(9, spawn_key=(EVALUATION_STREAM,)))
    assert not torch.equal(calibration, evaluation.initial.states)


def test_compare_at_equal_coverage_puts_directcp_at_the_baseline_level(corridor):
    levels = (0.1, 0.3, 0.5, 0.7)
    sweep = constructed_sweep([40, 30, 15, 10], [15, 12, 9, 6], levels=levels)
    rates = rejection_rates(corridor, corridor.value, corridor.inference_score, levels, n_samples=4000, seed=21)
    comparison = compare_at_equal_coverage(sweep, rates)
    assert comparison.jist_level == 0.1 and comparison.baseline_level == 0.5
    assert comparison.directcp_coverage >= comparison.jist_coverage
    assert comparison.directcp_rejection_rate == rates.rate("directcp", 0.5)
    assert comparison.jist_rejection_rate == rates.rate("jist", 0.1)
    assert comparison.family_confidence == sweep.family_confidence
    unreached = compare_at_equal_coverage(constructed_sweep([40, 30, 20, 16], [15, 12, 9, 6]), rates)
    assert unreached.baseline_level is None and unreached.directcp_rejection_rate is None


# ---- δ_baseline ≥ δ_JIST, by bisection -------------------------------------------------------------------
def linear_directcp(offset=45.0, slope=50.0, confidence=BETA, calls=None):
    """A DirectCP certifier whose k = round(offset − slope·δ): coverage increases with δ, crossing known."""
    def certify_directcp(level):
        if calls is not None:
            calls.append(level)
        return certificate("directcp", level, int(round(offset - slope * level)), confidence=confidence)
    return certify_directcp


def test_baseline_level_is_never_below_the_jist_level():
    # DirectCP at δ = 0.1 (k = 10) already beats JIST at δ = 0.3 (k = 12); the paper's δ_baseline ≥ δ_JIST
    sweep = constructed_sweep([10, 30, 20, 12], [15, 12, 9, 6])
    assert baseline_level(sweep, reference_level=0.3) == 0.7
    located = locate_baseline_level(sweep, reference_level=0.3)
    assert located.level == 0.7 and located.lower_level == 0.5 and located.search == "grid"


def test_bisection_narrows_the_grid_bracket_with_extra_directcp_certificates():
    sweep = constructed_sweep([40, 30, 20, 10], [15, 12, 9, 6])  # k = 45 − 50 δ on the grid
    grid = locate_baseline_level(sweep)  # JIST at 0.1: k = 15, reached by DirectCP at δ = 0.6
    assert (grid.search, grid.level, grid.lower_level, grid.n_extra_certificates) == ("grid", 0.7, 0.5, 0)
    assert grid.coverage == sweep.certificate("directcp", 0.7).coverage
    assert grid.lower_coverage == sweep.certificate("directcp", 0.5).coverage < grid.target_coverage
    calls = []
    located = locate_baseline_level(sweep, certify_directcp=linear_directcp(calls=calls), tolerance=0.025)
    assert located.search == "bisection"
    assert calls == [0.6, 0.55, 0.575]  # k = 15 (reached), 17.5 → 18, 16.25 → 16
    assert located.level == 0.6 and located.lower_level == 0.575 and located.bracket_width <= 0.025
    assert located.coverage >= located.target_coverage > located.lower_coverage
    assert [c.level for c in located.extra_certificates] == calls
    # the family β counts every certificate run: 8 in the sweep + 3 extra
    assert family_confidence(sweep, [located]) == pytest.approx(11 * BETA)
    assert family_confidence(sweep, [located, located]) == pytest.approx(11 * BETA)  # same certificates once
    capped = locate_baseline_level(sweep, certify_directcp=linear_directcp(), tolerance=1e-6, max_steps=2)
    assert capped.n_extra_certificates == 2 and capped.bracket_width == pytest.approx(0.05)
    as_dict = located.to_dict()
    assert as_dict["search"] == "bisection" and as_dict["n_extra_certificates"] == 3
    assert len(as_dict["extra_certificates"]) == 3


def test_bisection_runs_nothing_when_not_needed_or_impossible():
    def refuse(level):
        raise AssertionError(f"no extra certificate is needed, got a call at {level}")

    exact = locate_baseline_level(constructed_sweep([14, 30, 20, 10], [15, 12, 9, 6]), certify_directcp=refuse)
    assert exact.level == 0.1 and exact.lower_level is None and exact.bracket_width == 0.0
    never = locate_baseline_level(constructed_sweep([40, 30, 20, 16], [15, 12, 9, 6]), certify_directcp=refuse)
    assert never.level is None and never.lower_level == 0.7 and never.search == "grid"


def test_bisection_refuses_wrong_extra_certificates():
    sweep = constructed_sweep([40, 30, 20, 10], [15, 12, 9, 6])
    with pytest.raises(ValueError, match="sweep's confidence"):
        locate_baseline_level(sweep, certify_directcp=linear_directcp(confidence=0.5))
    with pytest.raises(ValueError, match="DirectCP certificate at δ = 0.6"):
        locate_baseline_level(sweep, certify_directcp=lambda level: certificate("jist", level, 3))
    with pytest.raises(ValueError, match="tolerance"):
        locate_baseline_level(sweep, certify_directcp=linear_directcp(), tolerance=0.0)
    with pytest.raises(ValueError, match="max_steps"):
        locate_baseline_level(sweep, certify_directcp=linear_directcp(), max_steps=-1)


def test_compare_at_equal_coverage_reports_the_search_and_the_bracket(corridor):
    levels = (0.1, 0.3, 0.5, 0.7)
    sweep = constructed_sweep([40, 30, 20, 10], [15, 12, 9, 6], levels=levels)
    rates = rejection_rates(corridor, corridor.value, corridor.inference_score, levels, n_samples=4000, seed=21)
    grid = compare_at_equal_coverage(sweep, rates)
    assert (grid.search, grid.baseline_level, grid.lower_level) == ("grid", 0.7, 0.5)
    assert grid.lower_rejection_rate == rates.rate("directcp", 0.5) < grid.directcp_rejection_rate
    bisected = compare_at_equal_coverage(sweep, rates, certify_directcp=linear_directcp())
    assert bisected.search == "bisection" and bisected.baseline_level == 0.6 and bisected.n_extra_certificates == 3
    assert bisected.directcp_rejection_rate == rates.rate("directcp", 0.6) < grid.directcp_rejection_rate
    assert bisected.family_confidence == pytest.approx(11 * BETA) and grid.family_confidence == pytest.approx(8 * BETA)
    assert bisected.to_dict()["search"] == "bisection"


def test_directcp_certifier_runs_verify_at_the_requested_level_once(corridor):
    make = lambda level: SwitchFilter(corridor, corridor.value, corridor.fallback, level=level)  # noqa: E731
    certify_directcp = directcp_certifier(corridor, make, n_samples=200, confidence=0.01, seed=5, progress=False)
    first = certify_directcp(0.35)
    assert first.method == "directcp" and first.level == 0.35 and first.n_samples == 200
    assert certify_directcp(0.35) is first  # cached: one run per level
    again = verify(corridor, make(0.35), method="directcp", n_samples=200, confidence=0.01, seed=5,
                   progress=False).certificate
    assert first.same_result_as(again)


def test_the_study_table_and_json_show_how_delta_baseline_was_located(corridor):
    from toolbox.study.case_study import StudyResult, StudySettings, locate_baselines

    levels = (0.1, 0.3, 0.5, 0.7)
    sweep = constructed_sweep([40, 30, 20, 10], [15, 12, 9, 6], levels=levels)
    rates = rejection_rates(corridor, corridor.value, corridor.inference_score, levels, n_samples=2000, seed=3)
    settings = StudySettings(n=1000, confidence=BETA, levels=levels)
    calls = []
    rows, extra = locate_baselines(sweep, rates, settings, linear_directcp(calls=calls))
    assert [r["search"] for r in rows] == ["bisection", "bisection", "grid", "grid"]  # 0.5, 0.7: never reached
    assert rows[0]["baseline_level"] == 0.6 and rows[0]["lower_level"] == 0.575
    assert rows[1]["baseline_level"] == 0.65 and rows[1]["extra_levels"] == [0.6, 0.65, 0.625]
    assert rows[2]["baseline_level"] is None and rows[2]["lower_level"] == 0.7
    assert [c.level for c in extra] == [0.55, 0.575, 0.6, 0.625, 0.65]  # 0.6 is shared by both bisections
    result = StudyResult(settings=settings, sweep=sweep, rows=[], baseline=rows, rejection=rates.to_dict(),
                         wall_time_s=0.0, extra_certificates=extra)
    assert result.n_certificates == 13 and result.family_confidence == pytest.approx(13 * BETA)
    table = result.table()
    assert "over 13 certificates: 8 on the grid, 5 to locate δ_baseline" in table
    assert "δ_baseline = 0.6 [bisection]" in table and "not reached at δ = 0.575" in table
    data = result.to_dict()
    assert data["family_confidence"] == result.family_confidence and len(data["extra_certificates"]) == 5
    assert data["baseline"][0]["search"] == "bisection"
    grid_rows, grid_extra = locate_baselines(sweep, rates, StudySettings(n=1000, confidence=BETA, levels=levels,
                                                                         baseline_search="grid"), None)
    assert grid_rows[0]["search"] == "grid" and grid_rows[0]["baseline_level"] == 0.7 and not grid_extra
    assert grid_rows[0]["lower_rejection_rate"] == rates.rate("directcp", 0.5)
    with pytest.raises(ValueError, match="baseline_search"):
        locate_baselines(sweep, rates, StudySettings(baseline_search="fit"), None)


@pytest.mark.parametrize("opponent_model", ["typed", pytest.param("free", marks=pytest.mark.slow)])
def test_study_certificates_are_the_ones_verify_computes_field_for_field(tmp_path, opponent_model):
    """The certificates of `toolbox study` (a grid level's two, from the rollouts of the union of their states, and
    a δ_baseline bisection step's) equal, field for field (wall time aside), the ones an independent `verify`
    computes for the same settings and seed, and identify what they certify (the hashes of V, h_L and the opponent,
    the thresholds, the numerics). `run_study` stores exactly what these two functions return."""
    from toolbox.filters import make_filter
    from toolbox.study.case_study import StudySettings, certify_level, study_directcp_certifier

    sc = scenarios.get("vehicle_pedestrian")
    settings = StudySettings(n=6, confidence=BETA, seed=2, shard_size=4, workers=0, fallback="network",
                             opponent_model=opponent_model)
    logged = []
    grid = certify_level(sc, settings, 0.2, checkpoints=tmp_path, progress=False, log=logged.append)
    certify_directcp = study_directcp_certifier(sc, settings, progress=False, log=logged.append)
    bisection = certify_directcp(0.25)
    assert certify_directcp(0.25) is bisection and len(logged) == 3  # two grid lines, one bisection line (cached)
    for study in (grid["directcp"], grid["jist"], bisection):
        safety_filter = make_filter(sc, settings.filter, level=study.level, fallback=settings.fallback)
        alone = verify(sc, safety_filter, method=study.method, n_samples=settings.n, confidence=BETA, seed=2,
                       shard_size=5, opponent_model=opponent_model, progress=False).certificate
        assert dataclasses.replace(study, wall_time_s=0.0) == dataclasses.replace(alone, wall_time_s=0.0), \
            study.result_differences(alone)
        expected = {"value_hash", "opponent_hash", "bound_thresholds", "backend", "dtype"}
        if study.method == "jist":
            expected |= {"inference_score_hash", "inference_threshold"}
        assert set(study.identifies()) == expected, study.identifies()


def test_cli_study_passes_the_baseline_search(monkeypatch, tmp_path):
    import toolbox.study as study
    from toolbox.cli import main

    seen = []

    class Stop(Exception):
        pass

    def fake_run_study(settings, out, progress, checkpoint_dir=None):
        seen.append(settings)
        raise Stop

    monkeypatch.setattr(study, "run_study", fake_run_study)
    for argv, expected in (([], "bisection"), (["--baseline-search", "grid"], "grid")):
        with pytest.raises(Stop):
            main(["study", "--quick", "--out", str(tmp_path), *argv])
        assert seen[-1].baseline_search == expected
