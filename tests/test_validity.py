"""Certificates keep their coverage, for real: 10^4 seeded repeats per method on the corridor, whose p is exact.

A certificate (ε, β) claims P(p > ε) ≤ β, where p is the true failure probability from the method's
region. On the corridor p is known exactly (DirectCP: b_max/2 on Ω_δ; JIST: (ε_h + b_max)/2 on
Ω_δ|h; see `toolbox.scenarios.corridor.failure_probability`), and so is the exact miss probability
q = P(ε(k) < p) of the binomial model k ~ Bin(N, p) (computed in rational arithmetic below). R
seeded certificates give R Bernoulli(q) draws of the miss event, so their frequency must lie in
q ± 3σ, σ = √(q(1 − q)/R).

R = 10^4 certificates per method would take hours through `verify`. The corridor has an exact
shortcut: every rogue trial fails and no calm trial does (see the module docstring of
`toolbox.scenarios.corridor`), so k = the number of rogue true types among the N calibration
states. The shortcut draws those states exactly as `sample_region` does (proposal block 0 of
`proposal_generator(seed, 0)`, P_0's rejection on g, the region test on float32 states), vectorised
over seeds, and a rollout cross-check shows on a few seeds that it equals the k of `verify`.
"""

import math
from fractions import Fraction

import numpy as np
import pytest
import torch

from toolbox import scenarios
from toolbox.conformal import PROPOSAL_BLOCK_SIZE, proposal_generator, violation_bound, verify
from toolbox.filters import SwitchFilter
from toolbox.scenarios.corridor import ROGUE, CorridorParameters

R = 10_000  # certificates per method (seeds 0 … R−1)
N = 200  # rollouts per certificate
BETA = 0.1
LEVEL = 0.2
CROSS_CHECK_SEEDS = range(8)


@pytest.fixture(scope="module")
def corridor():
    # horizon 12 ≥ 1 + 1/(dt (rogue − ego)) = 11: every rogue trial fails, so p is exact (and rollouts are short)
    return scenarios.get("corridor", parameters=CorridorParameters(horizon_steps=12))


def exact_failure_probability(corridor, method: str) -> Fraction:
    """p as a fraction: b_max / 2 (DirectCP) or (ε_h + b_max) / 2 (JIST), from the scenario's parameters."""
    p = corridor.parameters
    b_max, eps = Fraction(str(p.rogue_belief_max)), Fraction(str(p.class_threshold))
    exact = b_max / 2 if method == "directcp" else (eps + b_max) / 2
    assert float(exact) == pytest.approx(corridor.failure_probability(LEVEL, region=method), abs=1e-15)
    return exact


def exact_miss_probability(p: Fraction) -> float:
    """q = P(ε(k) < p) for k ~ Bin(N, p), in rational arithmetic, independent of `violation_bound`.

    ε(k) is the smallest ε with F_k(ε) = P(Bin(N, ε) ≤ k) ≤ β, and F_k decreases strictly in ε, so
    the certificate misses (ε(k) < p) iff F_k(p) < β. Both sides are exact fractions here.
    """
    pmf = [math.comb(N, k) * p**k * (1 - p) ** (N - k) for k in range(N + 1)]
    beta = Fraction(str(BETA))
    cdf, total = Fraction(0), Fraction(0)
    for k in range(N + 1):
        cdf += pmf[k]
        if cdf < beta:
            total += pmf[k]
    return float(total)


def shortcut_failures(corridor, seeds) -> dict[str, np.ndarray]:
    """k of the certificate with each seed, per method, without rollouts: the rogue count among its N states.

    The same states as ``sample_region(corridor, region, N, seed)``: proposal block 0 is
    ``corridor.sample_initial_states(PROPOSAL_BLOCK_SIZE, proposal_generator(seed, 0))`` (P_0 blocks of
    ``prior_block_size`` raw draws rejected on g ≥ 0), then the first N states inside the region
    (Ω_δ for DirectCP, Ω_δ|h for JIST; both read the same proposals, as in `verify`).
    """
    value, score = corridor.value, corridor.inference_score
    draws = corridor.prior_block_size
    assert draws >= PROPOSAL_BLOCK_SIZE  # one P_0 block fills the proposal block (checked below)
    out = {method: np.empty(len(seeds), dtype=np.int64) for method in ("directcp", "jist")}
    for start in range(0, len(seeds), 500):
        chunk = seeds[start:start + 500]
        raw = [corridor.draw_prior(draws, proposal_generator(int(seed), 0)) for seed in chunk]
        z = torch.as_tensor(np.stack([r[0] for r in raw]), dtype=corridor.dtype)  # (S, draws, 4), like P_0
        rogue = np.stack([r[1] for r in raw]) == ROGUE
        with torch.no_grad():
            keep_g = (corridor.margin(z, check=False) >= 0).numpy()
            in_safe_set = (value(z) >= LEVEL).numpy()
            regions = {"directcp": in_safe_set, "jist": in_safe_set & (score(z) >= 0).numpy()}
        for row in range(len(chunk)):
            kept = np.flatnonzero(keep_g[row])[:PROPOSAL_BLOCK_SIZE]
            assert len(kept) == PROPOSAL_BLOCK_SIZE
            for method, inside in regions.items():
                accepted = kept[inside[row, kept]][:N]
                assert len(accepted) == N  # block 0 always holds N states of the region here (acceptance ≥ 0.6)
                out[method][start + row] = int(rogue[row, accepted].sum())
    return out


def miss_fraction_within_band(failures: np.ndarray, p: Fraction, violation) -> tuple[bool, float, float, float]:
    """(inside q ± 3σ, miss fraction, q, σ) for certificates ``violation(k)`` at the measured k."""
    table = np.array([violation(k) for k in range(N + 1)])
    misses = table[failures] < float(p)
    q = exact_miss_probability(p)
    sigma = math.sqrt(q * (1 - q) / len(failures))
    fraction = float(misses.mean())
    return abs(fraction - q) <= 3 * sigma, fraction, q, sigma


def correct(k: int) -> float:
    return violation_bound(N, k, BETA)


def off_by_one(k: int) -> float:
    """A deliberately wrong certificate: one failure forgotten (ε from k − 1)."""
    return violation_bound(N, max(k - 1, 0), BETA)


@pytest.fixture(scope="module")
def failures(corridor):
    return shortcut_failures(corridor, np.arange(R))


@pytest.mark.parametrize("method", ["directcp", "jist"])
def test_miss_fraction_matches_the_exact_miss_probability_over_ten_thousand_certificates(corridor, failures,
                                                                                          method):
    p = exact_failure_probability(corridor, method)  # 1/5 (DirectCP), 1/4 (JIST)
    inside, fraction, q, sigma = miss_fraction_within_band(failures[method], p, correct)
    assert inside, (method, fraction, q, sigma)
    assert q <= BETA  # validity of the exact inversion (Prop. 1 / Thm. 1), and it is not loose:
    assert q > BETA / 2, q  # ≈ 0.09 and 0.08 here (the discreteness of k keeps q a little below β)
    assert 3 * sigma < 0.01  # the band is ten times narrower than 300 repeats gave (± 0.047)
    # The k themselves follow Bin(N, p): their mean is N p within 4 standard errors.
    k = failures[method]
    assert abs(k.mean() - N * float(p)) <= 4 * math.sqrt(N * float(p) * (1 - float(p)) / R)


@pytest.mark.parametrize("method", ["directcp", "jist"])
def test_the_band_catches_an_off_by_one_certificate(corridor, failures, method):
    p = exact_failure_probability(corridor, method)
    inside, fraction, q_correct, sigma = miss_fraction_within_band(failures[method], p, correct)
    assert inside
    # The same check, applied to certificates that forget one failure: the misses jump by P(k = k* + 1).
    wrong_inside, wrong_fraction, _, _ = miss_fraction_within_band(failures[method], p, off_by_one)
    assert not wrong_inside, (method, wrong_fraction)
    assert wrong_fraction > q_correct + 10 * sigma  # far outside the band, not a near miss
    assert wrong_fraction > BETA  # and the wrong certificate is invalid: it misses more than β of the time


@pytest.mark.parametrize("method", ["directcp", "jist"])
def test_shortcut_equals_the_rollout_k(corridor, failures, method):
    """The rollout cross-check: `verify` (rejection sampling + closed-loop rollouts) gives the shortcut's k."""
    safety_filter = SwitchFilter(corridor, corridor.value, corridor.fallback, level=LEVEL)
    for seed in CROSS_CHECK_SEEDS:
        certificate = verify(corridor, safety_filter, method=method, n_samples=N, confidence=BETA, seed=seed,
                             progress=False).certificate
        assert certificate.n_failures == failures[method][seed], (method, seed)
        assert certificate.violation == correct(certificate.n_failures)
        # every rogue trial fails and every inference failure is a rogue trial, so both are counted as failures
        assert certificate.n_failures_with_inference_failure == certificate.n_inference_failures
        if method == "jist":
            assert certificate.n_inference_failures == 0  # Ω_δ|h: h_L ≥ 0 ⇒ Û = D
