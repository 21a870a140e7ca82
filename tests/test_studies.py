"""Studies over δ: the Bonferroni family confidence, δ_baseline, and rejection rates against closed forms."""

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
    sweep = sweep_levels(corridor, make, [0.5, 0.1], n=300, confidence=0.01, seed=5, progress=False)
    assert sweep.levels == (0.1, 0.5) and sweep.methods == ("directcp", "jist")
    assert sweep.family_confidence == pytest.approx(4 * 0.01)
    single = verify(corridor, make(0.5), method="jist", n=300, confidence=0.01, seed=5, progress=False)
    assert sweep.certificate("jist", 0.5).same_result_as(single)
    with pytest.raises(ValueError, match="level is set by sweep_levels"):
        sweep_levels(corridor, make, [0.1], n=10, confidence=0.1, seed=0, level=0.3)


def test_rejection_rates_match_the_corridor_closed_forms(corridor):
    n, levels = 20000, (0.1, 0.3, 0.6)
    rates = rejection_rates(corridor, corridor.value, corridor.inference_score, levels, n=n, seed=9)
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
    rates = rejection_rates(corridor, corridor.value, corridor.inference_score, levels, n=4000, seed=21)
    comparison = compare_at_equal_coverage(sweep, rates)
    assert comparison.jist_level == 0.1 and comparison.baseline_level == 0.5
    assert comparison.directcp_coverage >= comparison.jist_coverage
    assert comparison.directcp_rejection_rate == rates.rate("directcp", 0.5)
    assert comparison.jist_rejection_rate == rates.rate("jist", 0.1)
    assert comparison.family_confidence == sweep.family_confidence
    unreached = compare_at_equal_coverage(constructed_sweep([40, 30, 20, 16], [15, 12, 9, 6]), rates)
    assert unreached.baseline_level is None and unreached.directcp_rejection_rate is None
