"""Binomial-tail certificate bounds (paper Prop. 1 / Thm. 1).

With ``N`` i.i.d. rollouts of which ``k`` are unsafe, a violation level ``ε`` and a
confidence parameter ``β`` are certified together when

    Σ_{i=0}^{k} C(N, i) ε^i (1 − ε)^(N − i) ≤ β,

in which case, with probability at least ``1 − β``, P(unsafe) ≤ ε. The left-hand side is
``binom.cdf(k, N, ε)``, so the three functions here are its inversions:

* `violation_bound`: ε from (N, k, β);
* `confidence_for`: β from (N, k, ε);
* `samples_needed`: N from (ε, β, k).

This module is a leaf: it imports only the standard library, numpy and scipy. scipy.stats, which takes
a second to import, is imported on first use: the pytest plugin imports this module in every session.
"""

import math
import numbers

import numpy as np

__all__ = ["check_open_unit", "confidence_for", "samples_needed", "violation_bound"]

# Largest N handled by samples_needed: above 2**53 sample counts stop being exact floats.
_MAX_SAMPLES = 2**53


def violation_bound(n_samples: int, n_failures: int, confidence: float) -> float:
    """Smallest violation level ε certified by ``k`` failures among ``N`` samples.

    Inverts the binomial tail exactly: ε is the ``1 − β`` quantile of Beta(k + 1, N − k),
    the smallest ε with ``binom.cdf(k, N, ε) ≤ β``. The returned value is checked against
    that inequality and nudged up to the next floats if rounding broke it, so the
    certificate it defines always holds as evaluated by ``scipy.stats.binom``.

    Args:
        n_samples: N, the number of i.i.d. rollouts (a positive integer).
        n_failures: k, the number of unsafe rollouts, ``0 ≤ k ≤ N``.
        confidence: β in (0, 1); the bound holds with probability at least ``1 − β``.

    Returns:
        ε in (0, 1], such that P(unsafe) ≤ ε with probability at least ``1 − β``.
        ``k = N`` gives 1.0: nothing is certifiable. ``k = 0`` equals ``1 − β^(1/N)``.

    Raises:
        ValueError: if an argument is outside its range (the message names it).
    """
    N = _check_n_samples(n_samples)
    k = _check_n_failures(n_failures, N)
    beta = check_open_unit(confidence, "confidence")
    if k == N:
        return 1.0
    from scipy.stats import beta as beta_distribution

    # Σ_{i≤k} C(N,i) ε^i (1−ε)^(N−i) = β  ⇔  ε = Beta(k+1, N−k).isf(β)   (Prop. 1)
    epsilon = float(beta_distribution.isf(beta, k + 1, N - k))
    return _smallest_passing_violation(N, k, beta, epsilon)


def confidence_for(n_samples: int, n_failures: int, violation: float) -> float:
    """Confidence parameter β certified for a violation level ε by ``k`` of ``N`` failures.

    Args:
        n_samples: N, the number of i.i.d. rollouts (a positive integer).
        n_failures: k, the number of unsafe rollouts, ``0 ≤ k ≤ N``.
        violation: ε in (0, 1), the violation level to certify.

    Returns:
        β = Σ_{i≤k} C(N, i) ε^i (1 − ε)^(N − i); P(unsafe) ≤ ε with probability ≥ 1 − β.

    Raises:
        ValueError: if an argument is outside its range (the message names it).
    """
    N = _check_n_samples(n_samples)
    k = _check_n_failures(n_failures, N)
    epsilon = check_open_unit(violation, "violation")
    from scipy.stats import binom

    return float(binom.cdf(k, N, epsilon))  # β = Σ_{i≤k} C(N,i) ε^i (1−ε)^(N−i)   (Prop. 1)


def samples_needed(violation: float, confidence: float, n_failures: int = 0) -> int:
    """Smallest N for which ``k`` failures still certify ε at confidence β.

    Args:
        violation: ε in (0, 1), the target violation level.
        confidence: β in (0, 1), the target confidence parameter.
        n_failures: k ≥ 0, the number of failures the budget must tolerate.

    Returns:
        The smallest N with ``violation_bound(N, k, β) ≤ ε``.

    Raises:
        ValueError: if an argument is outside its range, or if more than 2**53 samples
            would be needed.
    """
    epsilon = check_open_unit(violation, "violation")
    beta = check_open_unit(confidence, "confidence")
    k = _check_count(n_failures, "n_failures")

    def certifies(N: int) -> bool:
        return violation_bound(N, k, beta) <= epsilon

    # k = 0: (1 − ε)^N ≤ β  ⇔  N ≥ log β / log(1 − ε); exact for k = 0, a lower bound for k > 0.
    estimate = math.ceil(math.log(beta) / math.log1p(-epsilon))
    high = max(k + 1, min(estimate, _MAX_SAMPLES))  # N = k would give ε = 1
    low = k  # invariant: N = low does not certify (N ≤ k never does), N = high does
    if certifies(high):
        if high - 1 <= k or not certifies(high - 1):
            return high  # the closed form was exact
        high -= 1
    else:
        while not certifies(high):  # exponential search for a certifying N
            if high >= _MAX_SAMPLES:
                raise ValueError(
                    f"violation={violation!r}, confidence={confidence!r}, n_failures={k} "
                    f"needs more than 2**53 samples"
                )
            low = high
            high = min(2 * high, _MAX_SAMPLES)
    while high - low > 1:
        middle = (low + high) // 2
        if middle > k and certifies(middle):
            high = middle
        else:
            low = middle
    return high


def _smallest_passing_violation(N: int, k: int, beta: float, epsilon: float) -> float:
    """Return ``epsilon`` or the smallest float above it with ``binom.cdf(k, N, ·) ≤ β``."""
    from scipy.stats import binom

    if binom.cdf(k, N, epsilon) <= beta:
        return epsilon
    failing = epsilon
    passing = 1.0  # binom.cdf(k, N, 1) = 0 for k < N
    step = float(np.spacing(epsilon))
    for _ in range(2100):  # doubling from one ulp reaches 1.0 in < 1100 steps
        candidate = min(failing + step, 1.0)
        if binom.cdf(k, N, candidate) <= beta:
            passing = candidate
            break
        failing = candidate
        step *= 2.0
    for _ in range(2100):  # bisect down to adjacent floats
        middle = failing + (passing - failing) / 2.0
        if middle <= failing or middle >= passing:
            break
        if binom.cdf(k, N, middle) <= beta:
            passing = middle
        else:
            failing = middle
    above = float(np.nextafter(failing, 1.0))
    if above < passing and binom.cdf(k, N, above) <= beta:
        passing = above
    return passing


def _check_n_samples(value: object) -> int:
    count = _as_int(value, "n_samples")
    if count < 1:
        raise ValueError(f"n_samples must be a positive integer, got {value!r}")
    return count


def _check_n_failures(value: object, n_samples: int) -> int:
    count = _as_int(value, "n_failures")
    if not 0 <= count <= n_samples:
        raise ValueError(
            f"n_failures must be in [0, n_samples={n_samples}], got {value!r}"
        )
    return count


def _check_count(value: object, name: str) -> int:
    count = _as_int(value, name)
    if count < 0:
        raise ValueError(f"{name} must be a non-negative integer, got {value!r}")
    return count


def _as_int(value: object, name: str) -> int:
    """Accept ints, numpy integers and integral floats; reject bools, NaN and fractions."""
    if isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{name} must be an integer, got the bool {value!r}")
    if isinstance(value, numbers.Integral):
        return int(value)
    if isinstance(value, numbers.Real) and math.isfinite(value) and float(value).is_integer():
        # exact for any Real (float(value) would round a large Fraction); typeshed's Real has no __int__
        return int(value)  # type: ignore[call-overload]
    raise ValueError(f"{name} must be an integer, got {value!r}")


def check_open_unit(value: object, name: str) -> float:
    """``value`` as a float if it is a real number in the open interval (0, 1) (β, ε), else a ValueError naming ``name``."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
        raise ValueError(f"{name} must be a real number in (0, 1), got {value!r}")
    number = float(value)
    if not 0.0 < number < 1.0:  # also rejects NaN
        raise ValueError(f"{name} must be in (0, 1), got {value!r}")
    return number
