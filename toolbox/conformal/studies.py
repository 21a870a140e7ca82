"""Studies over the safe-set level δ: certificate sweeps, the DirectCP baseline level, rejection rates (paper Sec. 5).

* `sweep_levels` certifies a filter at every δ of a grid with DirectCP and JIST; picking a δ *from*
  the sweep is a multiple comparison, so the sweep reports the Bonferroni family confidence
  β·m beside each per-certificate β (m certificates): with probability ≥ 1 − β·m, all of them
  hold at once, so any one picked after looking at the results holds.
* `baseline_level` is δ_baseline on the grid: the least grid level δ' ≥ δ_JIST at which DirectCP
  certifies JIST's coverage; `locate_baseline_level` refines it by bisection between the two
  bracketing grid levels with extra DirectCP certificates (or reports the bracket when no extra
  run is allowed), and `family_confidence` charges every certificate actually run to the
  Bonferroni β.
* `rejection_rates` measures, on fresh states from P_0, how often each method's deployment check
  (Algorithm 2) rejects z_0; `compare_at_equal_coverage` puts DirectCP at δ_baseline beside JIST at δ.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from os import PathLike
from pathlib import Path
from typing import Any, Callable, Mapping, Optional, Sequence, Union

import numpy as np

from toolbox.conformal.bounds import check_open_unit
from toolbox.conformal.certificate import METHODS, Certificate
from toolbox.conformal.rejection import RejectionRates, check_levels
from toolbox.conformal.verify import verify

__all__ = [
    "BASELINE_SEARCHES",
    "BaselineLevel",
    "EqualCoverageComparison",
    "LevelSweep",
    "baseline_level",
    "compare_at_equal_coverage",
    "directcp_certifier",
    "family_confidence",
    "locate_baseline_level",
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
        object.__setattr__(self, "levels", check_levels(self.levels))
        object.__setattr__(self, "methods", _check_methods(self.methods))
        object.__setattr__(self, "confidence", check_open_unit(self.confidence, "confidence"))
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
    n_samples: int,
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
        n_samples: N per certificate.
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
    grid = check_levels(levels)
    names = _check_methods(methods)
    beta = check_open_unit(confidence, "confidence")
    for reserved in ("method", "level"):
        if reserved in verify_options:
            raise ValueError(f"{reserved} is set by sweep_levels; do not pass it in verify_options")
    certificates = []
    for method in names:
        for level in grid:
            safety_filter = make_filter(level)
            certificates.append(verify(scenario, safety_filter, method=method, n_samples=n_samples,
                                       confidence=beta, seed=seed, level=level, **verify_options).certificate)
    return LevelSweep(levels=grid, methods=names, certificates=tuple(certificates), confidence=beta)


def baseline_level(sweep: LevelSweep, *, reference_level: Optional[float] = None) -> Optional[float]:
    """δ_baseline on the grid: the smallest grid δ' ≥ δ_JIST at which DirectCP certifies at least JIST's coverage.

    Precisely, with c = coverage 1 − ε of JIST at ``reference_level`` = δ_JIST (default: the smallest
    grid δ), δ_baseline = min {δ' in the grid : δ' ≥ δ_JIST, coverage of DirectCP at δ' ≥ c}. The paper
    defines δ_baseline ≥ δ (DirectCP is compared at a level at least as restrictive as JIST's), so
    grid levels below δ_JIST are never returned. DirectCP's coverage need not be monotone in δ', so
    this is the least restrictive such level, not the first crossing of a fitted curve. The grid
    rounds δ_baseline *up* to the next grid level; `locate_baseline_level` narrows it.

    Args:
        sweep: a sweep holding both methods.
        reference_level: the JIST level δ_JIST whose coverage is matched; a grid level.

    Returns:
        δ_baseline, or ``None`` if DirectCP reaches c at no grid level ≥ δ_JIST.

    Raises:
        ValueError: if the sweep lacks a method or ``reference_level`` is not a grid level.
    """
    reference, target = _baseline_target(sweep, reference_level)
    for level in sweep.levels:  # increasing
        if level >= reference and sweep.certificate("directcp", level).coverage >= target:
            return level
    return None


BASELINE_SEARCHES = ("bisection", "grid")
"""How `locate_baseline_level` located δ_baseline: refined by bisection with extra DirectCP
certificates, or reported as the bracketing grid levels."""


@dataclass(frozen=True)
class BaselineLevel:
    """δ_baseline for one JIST level, with how it was found and the certificates that found it.

    DirectCP certifies the target at ``level`` and did not at ``lower_level``, the greatest level
    tried between δ_JIST and ``level``; δ_baseline lies in (``lower_level``, ``level``] if DirectCP's
    coverage is monotone there (bisection assumes it; the certificates it ran are in
    ``extra_certificates``).

    Attributes:
        reference_level: δ_JIST.
        target_coverage: JIST's certified coverage at δ_JIST.
        search: "bisection" (refined with extra DirectCP runs) or "grid" (the bracketing grid levels).
        level: δ_baseline, the least level ≥ δ_JIST found where DirectCP certifies the target; None if
            no grid level reaches it.
        coverage: DirectCP's certified coverage at ``level`` (None if unreached).
        lower_level: the greatest level tried in [δ_JIST, ``level``) where DirectCP fell short; None if
            DirectCP already reaches the target at δ_JIST (then δ_baseline = δ_JIST exactly). When
            ``level`` is None, the greatest grid level.
        lower_coverage: DirectCP's certified coverage at ``lower_level``.
        tolerance: the bisection stopped once ``level − lower_level`` ≤ this (or after ``max_steps``).
        extra_certificates: the DirectCP certificates run by the bisection, in order (empty for "grid").
    """

    reference_level: float
    target_coverage: float
    search: str
    level: Optional[float]
    coverage: Optional[float]
    lower_level: Optional[float]
    lower_coverage: Optional[float]
    tolerance: float
    extra_certificates: tuple[Certificate, ...] = ()

    def __post_init__(self) -> None:
        if self.search not in BASELINE_SEARCHES:
            raise ValueError(f"search must be one of {BASELINE_SEARCHES}, got {self.search!r}")
        object.__setattr__(self, "extra_certificates", tuple(self.extra_certificates))

    @property
    def n_extra_certificates(self) -> int:
        """Certificates run beyond the sweep to locate δ_baseline."""
        return len(self.extra_certificates)

    @property
    def bracket_width(self) -> Optional[float]:
        """``level − lower_level`` (0 when δ_baseline = δ_JIST; None when unreached)."""
        if self.level is None:
            return None
        return 0.0 if self.lower_level is None else round(self.level - self.lower_level, 9)

    def to_dict(self) -> dict[str, Any]:
        """Built-in types only; the extra certificates as dicts."""
        return {"reference_level": self.reference_level, "target_coverage": self.target_coverage,
                "search": self.search, "level": self.level, "coverage": self.coverage,
                "lower_level": self.lower_level, "lower_coverage": self.lower_coverage, "tolerance": self.tolerance,
                "bracket_width": self.bracket_width, "n_extra_certificates": self.n_extra_certificates,
                "extra_certificates": [c.to_dict() for c in self.extra_certificates]}


def locate_baseline_level(
    sweep: LevelSweep,
    *,
    reference_level: Optional[float] = None,
    certify_directcp: Optional[Callable[[float], Certificate]] = None,
    tolerance: float = 0.025,
    max_steps: int = 8,
) -> BaselineLevel:
    """δ_baseline ≥ δ_JIST, refined between the bracketing grid levels by bisection with extra DirectCP runs.

    First the grid: the least grid level ≥ δ_JIST where DirectCP reaches JIST's coverage (as
    `baseline_level`) and the grid level below it. If DirectCP reaches the target at δ_JIST, that
    is δ_baseline and nothing more is run. Otherwise, with ``certify_directcp``, the bracket is
    bisected: DirectCP is certified at the midpoint and the half that still brackets the crossing
    is kept, until the bracket is at most ``tolerance`` wide or ``max_steps`` certificates were run.
    Without ``certify_directcp`` (or with ``max_steps = 0``) the two bracketing grid levels are
    reported (``search = "grid"``). Every extra certificate is part of the family: report
    `family_confidence` (sweep and extra certificates), not the sweep's alone.

    Args:
        sweep: a sweep holding both methods.
        reference_level: δ_JIST, a grid level (default: the smallest).
        certify_directcp: δ' -> the DirectCP certificate at δ', with the sweep's β (and, for
            common random numbers, its N and seed); see `directcp_certifier`.
        tolerance: stop when the bracket is at most this wide (≥ 1e-6).
        max_steps: at most this many extra certificates (≥ 0).

    Returns:
        The located δ_baseline with its bracket and the extra certificates.

    Raises:
        ValueError: on a bad argument, or if ``certify_directcp`` returns anything but a DirectCP
            certificate at the requested level with the sweep's confidence.
    """
    reference, target = _baseline_target(sweep, reference_level)
    if isinstance(tolerance, bool) or not isinstance(tolerance, (int, float)) or not (
            math.isfinite(tolerance) and tolerance >= 1e-6):
        raise ValueError(f"tolerance must be a finite number ≥ 1e-6, got {tolerance!r}")
    if isinstance(max_steps, bool) or not isinstance(max_steps, (int, np.integer)) or max_steps < 0:
        raise ValueError(f"max_steps must be a non-negative integer, got {max_steps!r}")
    if certify_directcp is not None and not callable(certify_directcp):
        raise ValueError(f"certify_directcp must be callable (δ -> Certificate), got {certify_directcp!r}")
    coverage = {level: sweep.certificate("directcp", level).coverage for level in sweep.levels if level >= reference}
    upper = next((level for level in sorted(coverage) if coverage[level] >= target), None)
    below = [level for level in sorted(coverage) if upper is None or level < upper]
    lower = below[-1] if below else None
    search = "bisection" if (certify_directcp is not None and max_steps > 0 and upper is not None
                             and lower is not None) else "grid"
    extra: list[Certificate] = []
    if search == "bisection":
        assert upper is not None and lower is not None and certify_directcp is not None  # what "bisection" needs
        while round(upper - lower, 9) > tolerance and len(extra) < max_steps:
            middle = round(0.5 * (lower + upper), 9)  # readable levels; tolerance ≥ 1e-6 keeps it inside
            certificate = certify_directcp(middle)
            _check_extra_certificate(certificate, middle, sweep.confidence)
            extra.append(certificate)
            if certificate.coverage >= target:
                upper = middle
            else:
                lower = middle
            coverage[middle] = certificate.coverage
    return BaselineLevel(reference_level=reference, target_coverage=target, search=search, level=upper,
                         coverage=None if upper is None else coverage[upper], lower_level=lower,
                         lower_coverage=None if lower is None else coverage[lower], tolerance=float(tolerance),
                         extra_certificates=tuple(extra))


def family_confidence(sweep: LevelSweep, baselines: Sequence[BaselineLevel] = ()) -> float:
    """Bonferroni β·m over every certificate actually run: the sweep's and the bisections' (capped at 1).

    A certificate at the same (method, δ) reached by two bisections (the same seed gives the same
    certificate) is one event and counted once; any other repeat is counted again.

    Args:
        sweep: the sweep.
        baselines: the located δ_baseline, whose extra certificates enter the count.
    """
    seen = {(c.method, c.level): c for c in sweep.certificates}
    m = len(sweep.certificates)
    for baseline in baselines:
        for certificate in baseline.extra_certificates:
            key = (certificate.method, certificate.level)
            if key in seen and seen[key].same_result_as(certificate):
                continue
            seen[key] = certificate
            m += 1
    return min(1.0, sweep.confidence * m)


def directcp_certifier(scenario, make_filter: Callable[[float], Any], *, n_samples: int,
                       confidence: float, seed: int, **verify_options: Any) -> Callable[[float], Certificate]:
    """A ``certify_directcp`` for `locate_baseline_level`: δ' -> `verify` with DirectCP at δ', cached by δ'.

    Use the sweep's ``n_samples``, ``confidence`` and ``seed``, so the extra certificates share its proposals.

    Args:
        scenario: the system.
        make_filter: δ -> the safety filter at that level.
        n_samples: N per certificate (the sweep's).
        confidence: β per certificate (the sweep's).
        seed: the sweep's seed.
        **verify_options: passed to `verify`, as in `sweep_levels`.
    """
    cache: dict[float, Certificate] = {}

    def certify_directcp(level: float) -> Certificate:
        if level not in cache:
            cache[level] = verify(scenario, make_filter(level), method="directcp", n_samples=n_samples,
                                  confidence=confidence, seed=seed, level=level, **verify_options).certificate
        return cache[level]

    return certify_directcp


def _baseline_target(sweep: LevelSweep, reference_level: Optional[float]) -> tuple[float, float]:
    for method in ("directcp", "jist"):
        if method not in sweep.methods:
            raise ValueError(f"sweep must hold method {method!r}, has {sweep.methods}")
    reference = sweep.levels[0] if reference_level is None else reference_level
    return reference, sweep.certificate("jist", reference).coverage


def _check_extra_certificate(certificate: object, level: float, confidence: float) -> None:
    if not isinstance(certificate, Certificate):
        raise ValueError(f"certify_directcp must return a Certificate, got {type(certificate).__name__}")
    if certificate.method != "directcp" or certificate.level != level:
        raise ValueError(f"certify_directcp({level!r}) must return a DirectCP certificate at δ = {level!r}, got "
                         f"{certificate.method} at δ = {certificate.level!r}")
    if certificate.confidence != confidence:
        raise ValueError(f"certify_directcp must certify with the sweep's confidence {confidence:g}, got "
                         f"{certificate.confidence:g}")


@dataclass(frozen=True)
class EqualCoverageComparison:
    """DirectCP at δ_baseline beside JIST at δ: the same certified coverage, different rejection rates.

    Attributes:
        jist_level: δ of JIST (the reference level).
        jist_coverage: JIST's certified coverage there, the target.
        jist_rejection_rate: P(V < δ or h_L < 0).
        baseline_level: δ_baseline ≥ δ, or None if DirectCP reaches the target nowhere on the grid.
        directcp_coverage: DirectCP's certified coverage at δ_baseline (None if unreached).
        directcp_rejection_rate: P(V < δ_baseline) (None if unreached).
        family_confidence: Bonferroni β·m over the sweep *and* the extra bisection certificates,
            under which all coverages hold together.
        search: how δ_baseline was located, "bisection" or "grid" (see `BaselineLevel`).
        lower_level: the greatest level tried below δ_baseline where DirectCP fell short (None if
            δ_baseline = δ).
        lower_coverage: DirectCP's certified coverage there.
        lower_rejection_rate: P(V < lower_level): with "grid", δ_baseline's rejection rate lies
            between this and ``directcp_rejection_rate``.
        n_extra_certificates: DirectCP certificates run beyond the sweep.
    """

    jist_level: float
    jist_coverage: float
    jist_rejection_rate: float
    baseline_level: Optional[float]
    directcp_coverage: Optional[float]
    directcp_rejection_rate: Optional[float]
    family_confidence: float
    search: str = "grid"
    lower_level: Optional[float] = None
    lower_coverage: Optional[float] = None
    lower_rejection_rate: Optional[float] = None
    n_extra_certificates: int = 0

    def to_dict(self) -> dict[str, Any]:
        """Built-in types only."""
        return dataclasses.asdict(self)


def compare_at_equal_coverage(sweep: LevelSweep, rates: RejectionRates, *,
                              reference_level: Optional[float] = None,
                              certify_directcp: Optional[Callable[[float], Certificate]] = None,
                              tolerance: float = 0.025, max_steps: int = 8) -> EqualCoverageComparison:
    """Rejection rate of DirectCP at δ_baseline vs JIST at the reference δ (paper Fig. "rejection rates").

    Args:
        sweep: certificates of both methods (see `locate_baseline_level`).
        rates: rejection rates on fresh states, from the same V and h_L as the sweep; they answer
            at any δ, so a bisected δ_baseline needs no new evaluation states.
        reference_level: JIST's δ; default the smallest grid level.
        certify_directcp: as `locate_baseline_level`; without it the bracketing grid levels are
            reported (``search = "grid"``).
        tolerance: as `locate_baseline_level`.
        max_steps: as `locate_baseline_level`.
    """
    located = locate_baseline_level(sweep, reference_level=reference_level, certify_directcp=certify_directcp,
                                    tolerance=tolerance, max_steps=max_steps)
    baseline, lower = located.level, located.lower_level
    return EqualCoverageComparison(
        jist_level=located.reference_level,
        jist_coverage=located.target_coverage,
        jist_rejection_rate=rates.rate("jist", located.reference_level),
        baseline_level=baseline,
        directcp_coverage=located.coverage,
        directcp_rejection_rate=None if baseline is None else rates.rate("directcp", baseline),
        family_confidence=family_confidence(sweep, [located]),
        search=located.search,
        lower_level=lower,
        lower_coverage=located.lower_coverage,
        lower_rejection_rate=None if lower is None else rates.rate("directcp", lower),
        n_extra_certificates=located.n_extra_certificates,
    )


# ---- helpers ----------------------------------------------------------------------------------------
def _check_methods(methods: Sequence[str]) -> tuple[str, ...]:
    if isinstance(methods, str):
        methods = (methods,)
    names = tuple(m.lower() if isinstance(m, str) else m for m in methods)
    if not names or any(m not in METHODS for m in names) or len(set(names)) != len(names):
        raise ValueError(f"methods must be distinct values of {METHODS}, got {methods!r}")
    return names
