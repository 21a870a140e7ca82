"""The one certification path: rollout outcomes on a region → a `Certificate` that identifies what it certifies.

`verify`, the case study's level sweep and its δ_baseline bisection all end here (`certify_trials`), so a
certificate records the same fields, whichever of them computed it: ε from (N, k, β) (Prop. 1 / Thm. 1),
the counts, and the identity of the certified system: the hashes of V, h_L and the opponent, the region's
h_L threshold, the thresholds of the filter's inferred opponent bound Û, and the numerics (backend, dtype)
the rollouts ran on.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Mapping

import numpy as np

from toolbox.conformal.certificate import Certificate, certify

if TYPE_CHECKING:
    from toolbox.conformal.regions import Region
    from toolbox.rollout.closed_loop import RolloutResult

__all__ = ["TrialCounts", "certify_trials"]


@dataclass(frozen=True)
class TrialCounts:
    """The counts a certificate needs from its N trials (J = min_t g(z_t) < 0 is unsafe, eq. 6).

    Attributes:
        n_trials: N, the trials counted.
        n_unsafe: k, the unsafe trials.
        n_inference_failed: trials on which inference failed.
        n_unsafe_and_inference_failed: unsafe trials on which inference failed.
        n_solver_failed: trials on which the filter's solver failed at least once.
    """

    n_trials: int = 0
    n_unsafe: int = 0
    n_inference_failed: int = 0
    n_unsafe_and_inference_failed: int = 0
    n_solver_failed: int = 0

    @classmethod
    def of_arrays(cls, arrays: Mapping[str, np.ndarray]) -> "TrialCounts":
        """The counts of one shard's per-trial arrays (``safety_score``, ``inference_failed``, ``solver_failures``)."""
        unsafe = np.asarray(arrays["safety_score"]) < 0
        inference_failed = np.asarray(arrays["inference_failed"], dtype=bool)
        return cls(n_trials=len(unsafe), n_unsafe=int(unsafe.sum()), n_inference_failed=int(inference_failed.sum()),
                   n_unsafe_and_inference_failed=int((unsafe & inference_failed).sum()),
                   n_solver_failed=int((np.asarray(arrays["solver_failures"]) > 0).sum()))

    @classmethod
    def of_rollouts(cls, rollouts: RolloutResult) -> "TrialCounts":
        """The counts of a `toolbox.rollout.RolloutResult` (e.g. ``rollouts.select(rows)``)."""
        return cls.of_arrays({name: getattr(rollouts, name).detach().cpu().numpy()
                              for name in ("safety_score", "inference_failed", "solver_failures")})

    def __add__(self, other: "TrialCounts") -> "TrialCounts":
        return TrialCounts(*(a + b for a, b in zip(self._values(), other._values())))

    def _values(self) -> tuple[int, ...]:
        return (self.n_trials, self.n_unsafe, self.n_inference_failed, self.n_unsafe_and_inference_failed,
                self.n_solver_failed)


def certify_trials(counts: TrialCounts, *, region: Region, confidence: float, seed: int, horizon: int,
                   acceptance_rate: float, wall_time_s: float, scenario: Any, safety_filter: Any,
                   opponent: Any) -> Certificate:
    """The certificate of ``counts``, trials from ``region`` of the filtered closed loop against ``opponent``.

    ε = violation_bound(N, k, β) (Prop. 1 for DirectCP, Thm. 1 for JIST; the method and δ are the region's).

    Args:
        counts: the N trials' counts (N = ``counts.n_trials``).
        region: Ω_δ (DirectCP) or Ω_δ|h (JIST) the initial states were drawn from; its V and h_L are hashed.
        confidence: β in (0, 1).
        seed: the seed of the initial-state sampler.
        horizon: T in steps.
        acceptance_rate: the fraction of P_0 proposals the region sampler accepted.
        wall_time_s: the wall time of the run (provenance: not part of the result).
        scenario: the scenario (its name and dtype are recorded).
        safety_filter: φ (its description and the thresholds of its bound Û are recorded).
        opponent: π_o (its description, content hash and opponent model are recorded).

    Returns:
        The certificate, with every identity field.

    Raises:
        ValueError: on an invalid count or argument (`Certificate`'s checks).
    """
    from toolbox.filters.numerics import batched_numerics
    from toolbox.identity import describe, object_hash
    from toolbox.rollout.opponents import opponent_model_of

    jist = region.method == "jist"
    inference_score = getattr(region, "inference_score", None) if jist else None
    bound_thresholds = getattr(getattr(safety_filter, "bound", None), "thresholds", None)
    backend, dtype = batched_numerics(scenario)  # shards are batches: the torch twins, whatever the filter's online flag
    return certify(
        region.method, region.level, counts.n_trials, counts.n_unsafe, confidence,  # ε = violation_bound(N, k, β)
        seed=seed, horizon=horizon, acceptance_rate=acceptance_rate,
        n_inference_failures=counts.n_inference_failed,
        n_failures_with_inference_failure=counts.n_unsafe_and_inference_failed,
        n_solver_failures=counts.n_solver_failed, wall_time_s=wall_time_s,
        scenario=str(getattr(scenario, "name", type(scenario).__name__)), filter=describe(safety_filter),
        opponent=describe(opponent), opponent_model=opponent_model_of(opponent),
        value_hash=object_hash(getattr(region, "value")), inference_score_hash=object_hash(inference_score),
        opponent_hash=object_hash(opponent),
        inference_threshold=0.0 if jist else None,  # Ω_δ|h = {V ≥ δ, h_L ≥ 0}
        bound_thresholds=tuple(bound_thresholds) if bound_thresholds is not None else (),
        backend=backend, dtype=dtype)
