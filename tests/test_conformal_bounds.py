"""Certificate bounds: the paper's numbers, exactness, tightness, monotonicity, errors."""

import itertools
import math

import numpy as np
import pytest
from scipy.stats import beta as beta_distribution
from scipy.stats import binom

from toolbox.conformal.bounds import confidence_for, samples_needed, violation_bound

GRID_N = (1, 2, 7, 50, 1000, 20000)
GRID_BETA = (1e-9, 1e-5, 0.05, 0.5, 0.95)


def grid():
    for N in GRID_N:
        for k in sorted({0, 1, N // 10, N // 2, N - 1}):
            if k < N:
                for beta in GRID_BETA:
                    yield N, k, beta


@pytest.mark.parametrize(
    ("n_failures", "coverage_percent"),
    [(438, 97.34), (107, 99.21)],  # DirectCP and JIST in the paper, δ = 0.1
)
def test_paper_numbers(n_failures, coverage_percent):
    epsilon = violation_bound(20000, n_failures, 1e-5)
    assert round(100 * (1 - epsilon), 2) == coverage_percent


def test_jist_is_187_points_tighter_than_directcp():
    gap = violation_bound(20000, 438, 1e-5) - violation_bound(20000, 107, 1e-5)
    assert round(100 * gap, 2) == 1.87


def test_bound_holds_and_is_tight_on_grid():
    for N, k, beta in grid():
        epsilon = violation_bound(N, k, beta)
        assert 0.0 < epsilon < 1.0, (N, k, beta)
        assert binom.cdf(k, N, epsilon) <= beta, (N, k, beta)
        assert binom.cdf(k, N, epsilon * (1 - 1e-6)) > beta, (N, k, beta)


def test_floating_point_correction_only_moves_up():
    # In scipy 1.17, beta.isf lands a few ulps on the wrong side for (20000, 438, 1e-5).
    for N, k, beta in [(20000, 438, 1e-5), (20000, 107, 1e-5), (10**6, 1, 0.05)]:
        raw = float(beta_distribution.isf(beta, k + 1, N - k))
        epsilon = violation_bound(N, k, beta)
        assert raw <= epsilon <= raw * (1 + 1e-9)
        assert binom.cdf(k, N, epsilon) <= beta


def test_returns_builtin_float():
    assert type(violation_bound(100, 3, 0.01)) is float
    assert type(confidence_for(100, 3, 0.1)) is float
    assert type(samples_needed(0.1, 0.01)) is int


def test_increases_with_failures():
    bounds = [violation_bound(1000, k, 1e-5) for k in range(0, 1000, 37)]
    assert all(a < b for a, b in itertools.pairwise(bounds))


def test_decreases_with_samples():
    bounds = [violation_bound(N, 5, 1e-5) for N in (6, 10, 100, 1000, 20000, 10**6)]
    assert all(a > b for a, b in itertools.pairwise(bounds))


def test_decreases_with_confidence_parameter():
    bounds = [violation_bound(500, 12, beta) for beta in (1e-12, 1e-6, 1e-3, 0.1, 0.5, 0.9)]
    assert all(a > b for a, b in itertools.pairwise(bounds))


@pytest.mark.parametrize("N", [1, 2, 10, 20000, 10**7])
@pytest.mark.parametrize("beta", [1e-9, 1e-5, 0.5])
def test_zero_failures_closed_form(N, beta):
    closed_form = -math.expm1(math.log(beta) / N)  # ε = 1 − β^(1/N)
    assert violation_bound(N, 0, beta) == pytest.approx(closed_form, rel=1e-12)


@pytest.mark.parametrize("N", [1, 2, 20000])
def test_all_failures_certifies_nothing(N):
    assert violation_bound(N, N, 1e-5) == 1.0


def test_single_sample():
    assert violation_bound(1, 0, 0.25) == pytest.approx(0.75, rel=1e-14)  # (1 − ε)^1 = β
    assert violation_bound(1, 1, 0.25) == 1.0


def test_accepts_integral_floats_and_numpy_integers():
    expected = violation_bound(20000, 107, 1e-5)
    assert violation_bound(20000.0, np.int64(107), np.float64(1e-5)) == expected


def test_confidence_for_inverts_violation_bound():
    for N, k, beta in grid():
        epsilon = violation_bound(N, k, beta)
        assert confidence_for(N, k, epsilon) <= beta
        assert confidence_for(N, k, epsilon) == pytest.approx(beta, rel=1e-6)


def test_violation_bound_inverts_confidence_for():
    for N, k, epsilon in [(20000, 107, 0.0079), (100, 0, 0.05), (1000, 20, 0.04)]:
        beta = confidence_for(N, k, epsilon)
        assert violation_bound(N, k, beta) == pytest.approx(epsilon, rel=1e-9)


def test_confidence_for_paper_value():
    assert confidence_for(20000, 107, violation_bound(20000, 107, 1e-5)) == pytest.approx(
        1e-5, rel=1e-9
    )


@pytest.mark.parametrize(
    ("epsilon", "beta", "k"),
    [(0.01, 1e-5, 0), (0.1, 0.05, 0), (0.5, 0.5, 0), (0.01, 1e-5, 107), (1e-3, 1e-9, 5),
     (0.3, 0.9, 3), (0.0079, 1e-5, 107)],
)
def test_samples_needed_is_smallest_certifying_n(epsilon, beta, k):
    N = samples_needed(epsilon, beta, k)
    assert N > k
    assert violation_bound(N, k, beta) <= epsilon
    if N - 1 > k:
        assert violation_bound(N - 1, k, beta) > epsilon


def test_samples_needed_zero_failures_closed_form():
    assert samples_needed(0.01, 1e-5) == math.ceil(math.log(1e-5) / math.log(0.99))  # 1146


def test_samples_needed_paper_budget():
    # 107 failures certify 99.21 % at β = 1e-5 with N = 20000, and not with fewer samples.
    epsilon = violation_bound(20000, 107, 1e-5)
    assert samples_needed(epsilon, 1e-5, 107) == 20000


@pytest.mark.parametrize(
    ("call", "argument"),
    [
        (lambda: violation_bound(0, 0, 0.1), "n_samples"),
        (lambda: violation_bound(-5, 0, 0.1), "n_samples"),
        (lambda: violation_bound(10.5, 0, 0.1), "n_samples"),
        (lambda: violation_bound(True, 0, 0.1), "n_samples"),
        (lambda: violation_bound(float("nan"), 0, 0.1), "n_samples"),
        (lambda: violation_bound("10", 0, 0.1), "n_samples"),
        (lambda: violation_bound(10, 11, 0.1), "n_failures"),
        (lambda: violation_bound(10, -1, 0.1), "n_failures"),
        (lambda: violation_bound(10, 1.5, 0.1), "n_failures"),
        (lambda: violation_bound(10, 1, 0.0), "confidence"),
        (lambda: violation_bound(10, 1, 1.0), "confidence"),
        (lambda: violation_bound(10, 1, 1.5), "confidence"),
        (lambda: violation_bound(10, 1, -0.1), "confidence"),
        (lambda: violation_bound(10, 1, float("nan")), "confidence"),
        (lambda: confidence_for(0, 0, 0.1), "n_samples"),
        (lambda: confidence_for(10, 11, 0.1), "n_failures"),
        (lambda: confidence_for(10, -1, 0.1), "n_failures"),
        (lambda: confidence_for(10, 1, 0.0), "violation"),
        (lambda: confidence_for(10, 1, 1.0), "violation"),
        (lambda: confidence_for(10, 1, float("nan")), "violation"),
        (lambda: samples_needed(0.0, 0.1), "violation"),
        (lambda: samples_needed(1.0, 0.1), "violation"),
        (lambda: samples_needed(float("nan"), 0.1), "violation"),
        (lambda: samples_needed(0.1, 0.0), "confidence"),
        (lambda: samples_needed(0.1, 1.0), "confidence"),
        (lambda: samples_needed(0.1, float("nan")), "confidence"),
        (lambda: samples_needed(0.1, 0.1, -1), "n_failures"),
        (lambda: samples_needed(0.1, 0.1, 0.5), "n_failures"),
    ],
)
def test_bad_inputs_name_the_argument(call, argument):
    with pytest.raises(ValueError, match=argument):
        call()


def test_error_message_gives_range_and_value():
    with pytest.raises(ValueError, match=r"confidence must be in \(0, 1\), got 1\.5"):
        violation_bound(10, 1, 1.5)


def test_samples_needed_rejects_impossible_budget():
    with pytest.raises(ValueError, match="2\\*\\*53"):
        samples_needed(1e-300, 1e-5)
