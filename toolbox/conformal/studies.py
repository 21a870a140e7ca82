"""Studies over the safe-set level δ: certificate sweeps, the DirectCP baseline level, rejection rates (paper Sec. 5).

* `sweep_levels` certifies a filter at every δ of a grid with DirectCP and JIST; picking a δ *from*
  the sweep is a multiple comparison, so the sweep reports the Bonferroni family confidence
  β·m beside each per-certificate β (m certificates): with probability ≥ 1 − β·m, all of them
  hold at once, so any one picked after looking at the results holds.
* `baseline_level` is δ_baseline, the least restrictive grid level at which DirectCP certifies
  JIST's coverage.
* `rejection_rates` measures, on fresh states from P_0, how often each method's deployment check
  (Algorithm 2) rejects z_0; `compare_at_equal_coverage` puts DirectCP at δ_baseline beside JIST at δ.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from os import PathLike
from pathlib import Path
from typing import Any, Callable, Mapping, Optional, Sequence, Union

import numpy as np
import torch

from toolbox.conformal.bounds import _check_open_unit
from toolbox.conformal.certificate import METHODS, Certificate
from toolbox.conformal.regions import _evaluate, sample_region
from toolbox.conformal.streams import EVALUATION_STREAM, check_seed
from toolbox.conformal.verify import verify

__all__ = [
    "EVALUATION_STREAM",
    "EqualCoverageComparison",
    "LevelSweep",
    "RejectionRates",
    "baseline_level",
    "compare_at_equal_coverage",
    "rejection_rates",
    "sweep_levels",
]

_DISPLAY_NAMES = {"directcp": "DirectCP", "jist": "JIST"}



# ---- the sweep ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class LevelSweep:
    """Certificates of one filter family at every (method, δ) of a grid, with their family confidence.

    Attributes:
        levels: the δ grid, increasing.
        methods: the methods, e.g. ``("directcp", "jist")``.
        certificates: one per (method, δ), method-major: ``certificates[i * len(levels) + j]``
            is method ``methods[i]`` at ``levels[j]``.
        confidence: β of every certificate.
    """

    levels: tuple[float, ...]
    methods: tuple[str, ...]
    certificates: tuple[Certificate, ...]
    confidence: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "levels", _check_levels(self.levels))
        object.__setattr__(self, "methods", _check_methods(self.methods))
        object.__setattr__(self, "confidence", _check_open_unit(self.confidence, "confidence"))
        certificates = tuple(self.certificates)
        object.__setattr__(self, "certificates", certificates)
        expected = [(m, d) for m in self.methods for d in self.levels]
        if len(certificates) != len(expected):
            raise ValueError(f"certificates must hold {len(expected)} certificates (methods × levels), "
                             f"got {len(certificates)}")
        for certificate, (method, level) in zip(certificates, expected):
            if not isinstance(certificate, Certificate):
                raise ValueError(f"certificates must be Certificates, got {type(certificate).__name__}")
            if (certificate.method, certificate.level) != (method, level):
                raise ValueError(f"certificates must be ordered method-major: expected ({method}, δ={level:g}), "
                                 f"got ({certificate.method}, δ={certificate.level:g})")
            if certificate.confidence != self.confidence:
                raise ValueError(f"every certificate must have confidence {self.confidence:g}, got "
                                 f"{certificate.confidence:g} for ({method}, δ={level:g})")

    @property
    def n_certificates(self) -> int:
        """m, the number of certificates in the family."""
        return len(self.certificates)

    @property
    def family_confidence(self) -> float:
        """Bonferroni β·m (capped at 1): with probability ≥ 1 − β·m every certificate holds simultaneously.

        This is the confidence to report for a δ (or method) picked after looking at the sweep. The
        union bound needs no independence, so the certificates may share their seed.
        """
        return min(1.0, self.confidence * self.n_certificates)

    def certificate(self, method: str, level: float) -> Certificate:
        """The certificate of ``method`` at δ = ``level`` (a grid level)."""
        name = method.lower() if isinstance(method, str) else method
        if name not in self.methods:
            raise ValueError(f"method must be one of {self.methods}, got {method!r}")
        for j, grid_level in enumerate(self.levels):
            if grid_level == level:
                return self.certificates[self.methods.index(name) * len(self.levels) + j]
        raise ValueError(f"level must be a grid level {self.levels}, got {level!r}")

    def coverages(self, method: str) -> tuple[float, ...]:
        """Certified coverage 1 − ε of ``method`` at every grid level."""
        return tuple(self.certificate(method, level).coverage for level in self.levels)

    def empirical_safe_rates(self, method: str) -> tuple[float, ...]:
        """Empirical safe rate 1 − k/N of ``method`` at every grid level."""
        return tuple(self.certificate(method, level).empirical_safe_rate for level in self.levels)

    def table(self) -> list[dict[str, Any]]:
        """One row per certificate, for printing or a data frame.

        Each row has ``method``, ``level`` (δ), ``n_samples`` (N), ``n_failures`` (k),
        ``empirical_safe_rate`` (1 − k/N) beside ``coverage`` (certified 1 − ε), ``violation`` (ε),
        ``confidence`` (per-certificate β) beside ``family_confidence`` (β·m),
        ``acceptance_rate``, ``n_inference_failures``, ``n_failures_with_inference_failure`` and
        ``n_solver_failures``.
        """
        return [
            {
                "method": c.method,
                "level": c.level,
                "n_samples": c.n_samples,
                "n_failures": c.n_failures,
                "empirical_safe_rate": c.empirical_safe_rate,
                "coverage": c.coverage,
                "violation": c.violation,
                "confidence": c.confidence,
                "family_confidence": self.family_confidence,
                "acceptance_rate": c.acceptance_rate,
                "n_inference_failures": c.n_inference_failures,
                "n_failures_with_inference_failure": c.n_failures_with_inference_failure,
                "n_solver_failures": c.n_solver_failures,
            }
            for c in self.certificates
        ]

    def format_table(self) -> str:
        """The table as aligned text, percentages with two decimals."""
        header = ("method", "δ", "N", "k", "safe 1−k/N", "certified 1−ε", "β", "family β", "acceptance",
                  "inf. fail", "fail ∧ inf. fail")
        rows = [header] + [
            (_DISPLAY_NAMES[r["method"]], f"{r['level']:g}", str(r["n_samples"]), str(r["n_failures"]),
             f"{100 * r['empirical_safe_rate']:.2f} %", f"{100 * r['coverage']:.2f} %", f"{r['confidence']:g}",
             f"{r['family_confidence']:g}", f"{100 * r['acceptance_rate']:.1f} %", str(r["n_inference_failures"]),
             str(r["n_failures_with_inference_failure"]))
            for r in self.table()
        ]
        widths = [max(len(row[i]) for row in rows) for i in range(len(header))]
        return "\n".join("  ".join(cell.rjust(w) for cell, w in zip(row, widths)) for row in rows)

    def to_dict(self) -> dict[str, Any]:
        """Built-in types only (the inverse of `from_dict`); ``family_confidence`` is included for readers."""
        return {
            "levels": list(self.levels),
            "methods": list(self.methods),
            "confidence": self.confidence,
            "family_confidence": self.family_confidence,
            "certificates": [c.to_dict() for c in self.certificates],
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "LevelSweep":
        """Rebuild a sweep from `to_dict` output (``family_confidence`` is recomputed and checked)."""
        sweep = cls(levels=tuple(data["levels"]), methods=tuple(data["methods"]),
                    certificates=tuple(Certificate.from_dict(c) for c in data["certificates"]),
                    confidence=data["confidence"])
        if "family_confidence" in data and data["family_confidence"] != sweep.family_confidence:
            raise ValueError(f"family_confidence {data['family_confidence']!r} does not match β·m = "
                             f"{sweep.family_confidence!r}")
        return sweep

    def to_json(self, path: Union[str, PathLike, None] = None) -> str:
        """JSON text (sorted keys, indent 2); also written to ``path`` if given."""
        text = json.dumps(self.to_dict(), sort_keys=True, indent=2, allow_nan=False)
        if path is not None:
            Path(path).write_text(text + "\n", encoding="utf-8")
        return text

    @classmethod
    def from_json(cls, path_or_text: Union[str, PathLike]) -> "LevelSweep":
        """Read a sweep from JSON text or a JSON file."""
        if isinstance(path_or_text, str) and path_or_text.lstrip().startswith("{"):
            text = path_or_text
        else:
            text = Path(path_or_text).read_text(encoding="utf-8")
        return cls.from_dict(json.loads(text))

    def __str__(self) -> str:
        return (f"LevelSweep: {self.n_certificates} certificates at β = {self.confidence:g} each; "
                f"family confidence β·m = {self.family_confidence:g}\n{self.format_table()}")


def sweep_levels(
    scenario,
    make_filter: Callable[[float], Any],
    levels: Sequence[float],
    *,
    methods: Sequence[str] = ("directcp", "jist"),
    n: int,
    confidence: float,
    seed: int,
    **verify_options: Any,
) -> LevelSweep:
    """Certify ``make_filter(δ)`` with each method at each δ of a grid.

    Every certificate uses the same ``seed``: the states at two levels then come from the same
    proposals (common random numbers, so curves over δ are not jagged by sampling noise). The
    Bonferroni family confidence needs no independence, so this costs no validity.

    Args:
        scenario: the system.
        make_filter: δ -> the safety filter at that level (its ``value`` defines the region).
        levels: the δ grid (finite, distinct; sorted increasing in the result).
        methods: a subset of ``("directcp", "jist")``.
        n: N per certificate.
        confidence: β per certificate; the family confidence is β·m.
        seed: non-negative seed shared by all certificates.
        **verify_options: passed to `verify` (``opponent``, ``inference_score``, ``horizon``,
            ``executor``, ``shard_size``, ``max_draws``, ``progress``, ``value``).

    Returns:
        The sweep.

    Raises:
        ValueError: on an empty or non-finite grid, duplicate levels, an unknown method, or any
            argument `verify` rejects.
    """
    grid = _check_levels(levels)
    names = _check_methods(methods)
    beta = _check_open_unit(confidence, "confidence")
    for reserved in ("method", "level", "return_rollouts"):
        if reserved in verify_options:
            raise ValueError(f"{reserved} is set by sweep_levels; do not pass it in verify_options")
    certificates = []
    for method in names:
        for level in grid:
            safety_filter = make_filter(level)
            certificates.append(verify(scenario, safety_filter, method=method, n=n, confidence=beta, seed=seed,
                                       level=level, **verify_options))
    return LevelSweep(levels=grid, methods=names, certificates=tuple(certificates), confidence=beta)


def baseline_level(sweep: LevelSweep, *, reference_level: Optional[float] = None) -> Optional[float]:
    """δ_baseline: the smallest grid δ at which DirectCP certifies at least JIST's coverage at the reference δ.

    Precisely, with c = coverage 1 − ε of JIST at ``reference_level`` (default: the smallest grid δ),
    δ_baseline = min {δ in the grid : coverage of DirectCP at δ ≥ c}. DirectCP's coverage need not be
    monotone in δ, so this is the least restrictive level that reaches c, not the first crossing of a
    fitted curve. It may lie below the reference δ, when DirectCP is not more conservative there.

    Args:
        sweep: a sweep holding both methods.
        reference_level: the JIST level whose coverage is matched; a grid level.

    Returns:
        δ_baseline, or ``None`` if DirectCP reaches c at no grid level.

    Raises:
        ValueError: if the sweep lacks a method or ``reference_level`` is not a grid level.
    """
    for method in ("directcp", "jist"):
        if method not in sweep.methods:
            raise ValueError(f"sweep must hold method {method!r}, has {sweep.methods}")
    reference = sweep.levels[0] if reference_level is None else reference_level
    target = sweep.certificate("jist", reference).coverage
    for level in sweep.levels:  # increasing
        if sweep.certificate("directcp", level).coverage >= target:
            return level
    return None


# ---- rejection rates ------------------------------------------------------------------------------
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
    _value: np.ndarray = field(default=None, repr=False, compare=False)  # V(z_0), NaN kept
    _score: np.ndarray = field(default=None, repr=False, compare=False)  # h_L(z_0), NaN kept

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
    n: int,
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
        n: number of fresh states.
        seed: non-negative seed.

    Returns:
        The rates; ``rate(method, δ)`` also answers off the grid.
    """
    grid = _check_levels(levels)
    stream = np.random.SeedSequence(check_seed(seed), spawn_key=(EVALUATION_STREAM,))
    initial = sample_region(scenario, None, n, stream).initial
    with torch.no_grad():
        V = _as_vector(_evaluate(value, initial.states, "value"))
        h = _as_vector(_evaluate(inference_score, initial.states, "inference_score"))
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


@dataclass(frozen=True)
class EqualCoverageComparison:
    """DirectCP at δ_baseline beside JIST at δ: the same certified coverage, different rejection rates.

    Attributes:
        jist_level: δ of JIST (the reference level).
        jist_coverage: JIST's certified coverage there, the target.
        jist_rejection_rate: P(V < δ or h_L < 0).
        baseline_level: δ_baseline, or None if DirectCP reaches the target nowhere on the grid.
        directcp_coverage: DirectCP's certified coverage at δ_baseline (None if unreached).
        directcp_rejection_rate: P(V < δ_baseline) (None if unreached).
        family_confidence: the sweep's Bonferroni β·m, under which both coverages hold together.
    """

    jist_level: float
    jist_coverage: float
    jist_rejection_rate: float
    baseline_level: Optional[float]
    directcp_coverage: Optional[float]
    directcp_rejection_rate: Optional[float]
    family_confidence: float

    def to_dict(self) -> dict[str, Any]:
        """Built-in types only."""
        return dataclasses.asdict(self)


def compare_at_equal_coverage(sweep: LevelSweep, rates: RejectionRates, *,
                              reference_level: Optional[float] = None) -> EqualCoverageComparison:
    """Rejection rate of DirectCP at δ_baseline vs JIST at the reference δ (paper Fig. "rejection rates").

    Args:
        sweep: certificates of both methods (see `baseline_level`).
        rates: rejection rates on fresh states, from the same V and h_L as the sweep.
        reference_level: JIST's δ; default the smallest grid level.
    """
    reference = sweep.levels[0] if reference_level is None else reference_level
    baseline = baseline_level(sweep, reference_level=reference)
    return EqualCoverageComparison(
        jist_level=reference,
        jist_coverage=sweep.certificate("jist", reference).coverage,
        jist_rejection_rate=rates.rate("jist", reference),
        baseline_level=baseline,
        directcp_coverage=None if baseline is None else sweep.certificate("directcp", baseline).coverage,
        directcp_rejection_rate=None if baseline is None else rates.rate("directcp", baseline),
        family_confidence=sweep.family_confidence,
    )


# ---- helpers ----------------------------------------------------------------------------------------
def _rejection_rate(V: np.ndarray, h: Optional[np.ndarray], level: float) -> float:
    accepted = V >= level  # NaN compares False: rejected
    if h is not None:
        accepted &= h >= 0
    return float(1.0 - accepted.mean())


def _as_vector(values: torch.Tensor) -> np.ndarray:
    return values.detach().cpu().double().numpy().reshape(-1)


def _check_levels(levels: Sequence[float]) -> tuple[float, ...]:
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


def _check_methods(methods: Sequence[str]) -> tuple[str, ...]:
    if isinstance(methods, str):
        methods = (methods,)
    names = tuple(m.lower() if isinstance(m, str) else m for m in methods)
    if not names or any(m not in METHODS for m in names) or len(set(names)) != len(names):
        raise ValueError(f"methods must be distinct values of {METHODS}, got {methods!r}")
    return names
