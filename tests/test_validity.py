"""Certificates keep their coverage, for real: repeated over seeds on the corridor, whose p is known in closed form.

A certificate (ε, β) claims P(p > ε) ≤ β, where p is the true failure probability from the method's
region. On the corridor p is known exactly (DirectCP: b_max/2 on Ω_δ; JIST: (ε_h + b_max)/2 on
Ω_δ|h; see `toolbox.scenarios.corridor.failure_probability`), so R independent certificates give R
Bernoulli draws of the miss event {ε < p}. Their frequency must be at most β (up to binomial noise),
and, because the bound is exact rather than loose, not much smaller either.
"""

import math

import numpy as np
import pytest
from scipy.stats import binom

from toolbox import scenarios
from toolbox.conformal import violation_bound, verify
from toolbox.filters import SwitchFilter
from toolbox.scenarios.corridor import CorridorParameters

R = 300  # certificates per method (seeds 0 … R−1)
N = 200  # rollouts per certificate
BETA = 0.1
LEVEL = 0.2


@pytest.fixture(scope="module")
def corridor():
    # horizon 12 ≥ 1 + 1/(dt (rogue − ego)) = 11: every rogue trial fails, so p is exact (and rollouts are short)
    return scenarios.get("corridor", parameters=CorridorParameters(horizon_steps=12))


def exact_miss_probability(p: float) -> float:
    """P(ε < p) when k ~ Binomial(N, p): ε(k) increases in k, so the miss event is {k ≤ k*}."""
    k_star = max((k for k in range(N + 1) if violation_bound(N, k, BETA) < p), default=-1)
    return float(binom.cdf(k_star, N, p)) if k_star >= 0 else 0.0


@pytest.mark.parametrize("method", ["directcp", "jist"])
def test_certificates_miss_the_true_failure_probability_at_most_beta_of_the_time(corridor, method):
    safety_filter = SwitchFilter(corridor, corridor.value, corridor.fallback, level=LEVEL)
    p = corridor.failure_probability(LEVEL, region=method)  # 0.2 (DirectCP), 0.25 (JIST)
    certificates = [verify(corridor, safety_filter, method=method, n=N, confidence=BETA, seed=seed, progress=False)
                    for seed in range(R)]
    misses = np.array([c.violation < p for c in certificates])
    miss_rate = misses.mean()
    sigma = math.sqrt(BETA * (1 - BETA) / R)

    # Validity (Prop. 1 / Thm. 1): P(ε < p) ≤ β, up to 3 binomial standard deviations over R repeats.
    assert miss_rate <= BETA + 3 * sigma, (method, miss_rate)
    # Not inflated: with the exact binomial inversion the miss rate is close to β (≈ 0.09 and 0.08 here,
    # the discreteness of k keeps it a little below β). A bound made conservative, e.g. computed at β/10,
    # would push it to ≤ 0.01, where this fails; 0.01 sits > 4σ below both exact rates, so it never fails by chance.
    assert miss_rate > 0.01, (method, miss_rate)
    # Sharper: the observed rate matches the exact miss probability of the binomial model k ~ Bin(N, p).
    q = exact_miss_probability(p)
    assert abs(miss_rate - q) <= 3 * math.sqrt(q * (1 - q) / R), (method, miss_rate, q)

    # The bookkeeping behind k also matches the closed forms, pooled over all R·N trials.
    trials = R * N
    failure_rate = sum(c.n_failures for c in certificates) / trials
    assert abs(failure_rate - p) <= 4 * math.sqrt(p * (1 - p) / trials), (method, failure_rate, p)
    inference = corridor.inference_failure_probability(LEVEL, region=method)  # ε_h²/(2 b_max) or 0
    inference_rate = sum(c.n_inference_failures for c in certificates) / trials
    assert abs(inference_rate - inference) <= 4 * math.sqrt(max(inference * (1 - inference), 1e-12) / trials)
    if method == "jist":
        assert all(c.n_inference_failures == 0 for c in certificates)  # Ω_δ|h: h_L ≥ 0 ⇒ Û = D
    # Every rogue trial fails and every inference failure is a rogue trial, so both are counted as failures.
    assert all(c.n_failures_with_inference_failure == c.n_inference_failures for c in certificates)
