"""Rejection rates of the deployment checks (Algorithm 2) on fresh states from P_0 (paper Sec. 5).

DirectCP rejects z_0 iff V(z_0) < δ; JIST rejects iff V(z_0) < δ or h_L(z_0) < 0. `rejection_rates` draws
its states from the evaluation stream (`toolbox.streams.EVALUATION_STREAM`), which no calibration run uses.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable, Optional, Sequence

import numpy as np
import torch

from toolbox.conformal.certificate import METHODS
from toolbox.conformal.regions import evaluate_on_states, sample_region
from toolbox.streams import EVALUATION_STREAM, check_seed

__all__ = ["EVALUATION_STREAM", "RejectionRates", "check_levels", "rejection_rates"]


@dataclass(frozen=True)
class RejectionRates:
    """How often each method's deployment check rejects z_0, on fresh states from P_0 (Algorithm 2).

    DirectCP rejects iff V(z_0) < δ; JIST rejects iff V(z_0) < δ or h_L(z_0) < 0. A NaN V or h_L
    rejects (and is counted in ``n_nan``).

    Attributes:
        levels: the δ grid.
        directcp: P(V < δ) at each level.
        jist: P(V < δ or h_L < 0) at each level.
        inference_rejection_rate: P(h_L < 0), JIST's floor (the false-inference rate of Sec. 4.2).
        n_samples: number of fresh states.
        seed: their seed (stream `EVALUATION_STREAM`, disjoint from calibration).
        n_nan: states with a NaN V or h_L.
    """

    levels: tuple[float, ...]
    directcp: tuple[float, ...]
    jist: tuple[float, ...]
    inference_rejection_rate: float
    n_samples: int
    seed: int
    n_nan: int
    _value: np.ndarray | None = field(default=None, repr=False, compare=False)  # V(z_0), NaN kept
    _score: np.ndarray | None = field(default=None, repr=False, compare=False)  # h_L(z_0), NaN kept

    def rate(self, method: str, level: float) -> float:
        """The rejection rate of ``method`` at any δ, from the stored V and h_L of the fresh states."""
        name = method.lower() if isinstance(method, str) else method
        if name not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {method!r}")
        if self._value is None:
            if level in self.levels:
                return (self.directcp if name == "directcp" else self.jist)[self.levels.index(level)]
            raise ValueError(f"level must be a grid level {self.levels} (values were not kept), got {level!r}")
        return _rejection_rate(self._value, self._score if name == "jist" else None, float(level))

    def table(self) -> list[dict[str, Any]]:
        """One row per level: ``level``, ``directcp``, ``jist``."""
        return [{"level": d, "directcp": a, "jist": b} for d, a, b in zip(self.levels, self.directcp, self.jist)]

    def to_dict(self) -> dict[str, Any]:
        """Built-in types only (the per-state values are not included)."""
        return {"levels": list(self.levels), "directcp": list(self.directcp), "jist": list(self.jist),
                "inference_rejection_rate": self.inference_rejection_rate, "n_samples": self.n_samples,
                "seed": self.seed, "n_nan": self.n_nan}


def rejection_rates(
    scenario,
    value: Callable[[torch.Tensor], torch.Tensor],
    inference_score: Callable[[torch.Tensor], torch.Tensor],
    levels: Sequence[float],
    *,
    n_samples: int,
    seed: int,
) -> RejectionRates:
    """Rejection rates of DirectCP and JIST at each δ, on N fresh i.i.d. states from P_0.

    The states are drawn like `sample_region`'s proposals, from the stream
    ``SeedSequence(seed, spawn_key=(EVALUATION_STREAM,))``, which no calibration run uses even with
    the same integer seed; still, pass a seed of its own for clarity.

    Args:
        scenario: supplies P_0.
        value: V.
        inference_score: h_L.
        levels: the δ grid.
        n_samples: number of fresh states (a positive integer).
        seed: non-negative seed.

    Returns:
        The rates; ``rate(method, δ)`` also answers off the grid.
    """
    grid = check_levels(levels)
    stream = np.random.SeedSequence(check_seed(seed), spawn_key=(EVALUATION_STREAM,))
    initial = sample_region(scenario, None, n_samples, stream, progress=False).initial
    with torch.no_grad():
        V = _as_vector(evaluate_on_states(value, initial.states, "value"))
        h = _as_vector(evaluate_on_states(inference_score, initial.states, "inference_score"))
    n_nan = int((np.isnan(V) | np.isnan(h)).sum())
    return RejectionRates(
        levels=grid,
        directcp=tuple(_rejection_rate(V, None, d) for d in grid),
        jist=tuple(_rejection_rate(V, h, d) for d in grid),
        inference_rejection_rate=float(np.mean(~(h >= 0))),
        n_samples=len(initial),
        seed=int(seed),
        n_nan=n_nan,
        _value=V,
        _score=h,
    )


def _rejection_rate(V: np.ndarray, h: Optional[np.ndarray], level: float) -> float:
    accepted = V >= level  # NaN compares False: rejected
    if h is not None:
        accepted &= h >= 0
    return float(1.0 - accepted.mean())


def _as_vector(values: torch.Tensor) -> np.ndarray:
    return values.detach().cpu().double().numpy().reshape(-1)


def check_levels(levels: Sequence[float]) -> tuple[float, ...]:
    """A δ grid as a sorted tuple of floats, else a ValueError naming ``levels`` (empty, non-finite, repeated)."""
    try:
        grid = tuple(float(d) for d in levels)
    except (TypeError, ValueError) as error:
        raise ValueError(f"levels must be a sequence of numbers, got {levels!r}") from error
    if not grid:
        raise ValueError("levels must not be empty")
    if not all(math.isfinite(d) for d in grid):
        raise ValueError(f"levels must be finite, got {levels!r}")
    if len(set(grid)) != len(grid):
        raise ValueError(f"levels must be distinct, got {levels!r}")
    return tuple(sorted(grid))
