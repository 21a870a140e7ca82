"""The typed result of a conformal safety verification, and its JSON form."""

import dataclasses
import json
import math
import numbers
from dataclasses import dataclass
from os import PathLike
from pathlib import Path
from typing import Any, Mapping, Optional, Union

from toolbox.conformal.bounds import violation_bound
from toolbox.identity import as_level

__all__ = ["IDENTITY_FIELDS", "METHODS", "Certificate", "certify"]

OPPONENT_MODELS = ("typed", "free")  # the same names as toolbox.rollout.opponents (no torch import here)
METHODS = ("directcp", "jist")
"""Verification methods: ``"directcp"`` (Prop. 1) and ``"jist"`` (Thm. 1)."""

_DISPLAY_NAMES = {"directcp": "DirectCP", "jist": "JIST"}
# Fields that describe how a run was produced rather than what it certified.
_PROVENANCE_FIELDS = frozenset({"wall_time_s", "toolbox_version"})
IDENTITY_FIELDS = ("value_hash", "inference_score_hash", "opponent_hash", "inference_threshold", "bound_thresholds",
                   "backend", "dtype")
"""Fields that identify what was certified (added in toolbox 0.2; older certificates have their defaults)."""


@dataclass(frozen=True, kw_only=True, repr=False)
class Certificate:
    """A probabilistic safety certificate: P(unsafe) ≤ ε with probability ≥ 1 − β.

    Construct it with `certify`, which computes ε
    from (N, k, β), or directly (e.g. for JIST, where β is computed for a chosen ε).
    Integer and float fields are normalised to built-in ``int``/``float`` so a certificate
    built from numpy counts serialises and compares like one read back from JSON.

    Attributes:
        method: ``"directcp"`` or ``"jist"`` (case-insensitive on input, stored lower-case).
        level: δ, the safe-set level the initial states were sampled under.
        n_samples: N, the number of i.i.d. rollouts.
        n_failures: k, the number of unsafe rollouts.
        violation: ε in [0, 1], the certified bound on P(unsafe).
        confidence: β in (0, 1); the certificate holds with probability at least 1 − β.
        seed: seed of the random generator that drew the N initial states.
        horizon: T, the rollout horizon in steps.
        acceptance_rate: fraction of proposals the region sampler accepted, in [0, 1].
        n_inference_failures: rollouts on which inference failed.
        n_failures_with_inference_failure: rollouts that were unsafe and on which inference
            failed.
        n_solver_failures: rollouts on which the filter's solver failed.
        wall_time_s: wall-clock time of the verification, in seconds.
        toolbox_version: version of toolbox that produced the certificate.
        scenario: name of the scenario.
        filter: description of the certified safety filter.
        opponent: description of the opponent policy.
        opponent_model: the opponent model the certificate holds for: ``"typed"`` (θ* ~ b_0, actions in
            A*(x)) or ``"free"`` (a deterministic adversary anywhere in D); see
            :mod:`toolbox.rollout.opponents`.
        value_hash: content hash of V, the value network defining the region
            (`toolbox.identity.object_hash`, i.e. `toolbox.networks.artifacts.network_hash` for a
            network); ``""`` when not recorded (certificates from before these fields existed).
        inference_score_hash: content hash of h_L (JIST); ``""`` for DirectCP or when not recorded.
        opponent_hash: content hash of the opponent π_o the rollouts were run against; ``""`` when not recorded.
        inference_threshold: the h_L threshold of the region, Ω_δ|h = {V ≥ δ, h_L ≥ threshold} (JIST: 0.0);
            ``None`` for DirectCP or when not recorded.
        bound_thresholds: the thresholds ε_θ of the filter's inferred opponent bound Û; ``()`` when the filter
            has none (e.g. the physical baseline) or when not recorded.
        backend: the numerics the rollouts ran on, ``"torch-batched"`` (every `verify`); ``""`` when not
            recorded. A one-state deployment may run another (``"casadi-online"``): see
            :class:`~toolbox.filters.verified.VerifiedFilter`.
        dtype: the floating type of those numerics, e.g. ``"float32"``; ``""`` when not recorded.
    """

    method: str  # "directcp" | "jist"
    level: float  # δ
    n_samples: int  # N
    n_failures: int  # k
    violation: float  # ε: P(unsafe) ≤ ε with probability ≥ 1 − β
    confidence: float  # β
    seed: int
    horizon: int  # T, steps
    acceptance_rate: float
    n_inference_failures: int
    n_failures_with_inference_failure: int
    n_solver_failures: int = 0
    wall_time_s: float
    toolbox_version: str
    scenario: str = ""
    filter: str = ""
    opponent: str = ""
    opponent_model: str = "typed"
    value_hash: str = ""
    inference_score_hash: str = ""
    opponent_hash: str = ""
    inference_threshold: Optional[float] = None
    bound_thresholds: tuple[float, ...] = ()
    backend: str = ""
    dtype: str = ""

    def __post_init__(self) -> None:
        if not isinstance(self.method, str) or self.method.lower() not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {self.method!r}")
        self._set("method", self.method.lower())
        for name in ("scenario", "filter", "opponent", "toolbox_version", "value_hash", "inference_score_hash",
                     "opponent_hash", "backend", "dtype"):
            if not isinstance(getattr(self, name), str):
                raise ValueError(f"{name} must be a str, got {getattr(self, name)!r}")
        if self.opponent_model not in OPPONENT_MODELS:
            raise ValueError(f"opponent_model must be one of {OPPONENT_MODELS}, got {self.opponent_model!r}")

        if self.inference_threshold is not None:
            threshold = self._normalise_float("inference_threshold")
            if not math.isfinite(threshold):
                raise ValueError(f"inference_threshold must be finite or None, got {threshold!r}")
        thresholds = self.bound_thresholds
        if isinstance(thresholds, (str, bytes)) or not isinstance(thresholds, (tuple, list)) or not all(
                isinstance(t, numbers.Real) and not isinstance(t, bool) and math.isfinite(t) for t in thresholds):
            raise ValueError(f"bound_thresholds must be a sequence of finite numbers, got {thresholds!r}")
        self._set("bound_thresholds", tuple(float(t) for t in thresholds))

        self._set("level", as_level(self.level, "level"))  # numpy and 0-d torch scalars too
        violation = self._normalise_float("violation")
        if not 0.0 <= violation <= 1.0:
            raise ValueError(f"violation must be in [0, 1], got {violation!r}")
        confidence = self._normalise_float("confidence")
        if not 0.0 < confidence < 1.0:
            raise ValueError(f"confidence must be in (0, 1), got {confidence!r}")
        acceptance_rate = self._normalise_float("acceptance_rate")
        if not 0.0 <= acceptance_rate <= 1.0:
            raise ValueError(f"acceptance_rate must be in [0, 1], got {acceptance_rate!r}")
        wall_time_s = self._normalise_float("wall_time_s")
        if not (math.isfinite(wall_time_s) and wall_time_s >= 0.0):
            raise ValueError(f"wall_time_s must be finite and >= 0, got {wall_time_s!r}")

        self._normalise_int("seed")
        N = self._normalise_int("n_samples")
        if N < 1:
            raise ValueError(f"n_samples must be a positive integer, got {N}")
        if self._normalise_int("horizon") < 1:
            raise ValueError(f"horizon must be a positive integer, got {self.horizon}")
        k = self._normalise_int("n_failures")
        if not 0 <= k <= N:
            raise ValueError(f"n_failures must be in [0, n_samples={N}], got {k}")
        for name in ("n_inference_failures", "n_solver_failures"):
            count = self._normalise_int(name)
            if not 0 <= count <= N:
                raise ValueError(f"{name} must be in [0, n_samples={N}], got {count}")
        both = self._normalise_int("n_failures_with_inference_failure")
        ceiling = min(k, self.n_inference_failures)
        if not 0 <= both <= ceiling:
            raise ValueError(
                f"n_failures_with_inference_failure must be in [0, min(n_failures={k}, "
                f"n_inference_failures={self.n_inference_failures})], got {both}"
            )

    @property
    def coverage(self) -> float:
        """Certified safe probability 1 − ε."""
        return 1.0 - self.violation

    @property
    def empirical_safe_rate(self) -> float:
        """Fraction of the N rollouts that were safe, 1 − k/N."""
        return 1.0 - self.n_failures / self.n_samples

    def same_result_as(self, other: "Certificate") -> bool:
        """Whether ``other`` certifies the same result: all fields equal but provenance.

        ``wall_time_s`` and ``toolbox_version`` are ignored; everything else, floats
        included, must be exactly equal (same seed and same code give the same bits).
        """
        return not self.result_differences(other)

    def result_differences(self, other: "Certificate") -> dict[str, tuple[Any, Any]]:
        """Fields, other than provenance, whose values differ, as ``{name: (self, other)}``.

        ``other`` may also be a `toolbox.conformal.Verification` (its certificate is compared).
        """
        if not isinstance(other, Certificate) and isinstance(getattr(other, "certificate", None), Certificate):
            other = other.certificate
        if not isinstance(other, Certificate):
            raise TypeError(f"other must be a Certificate, got {type(other).__name__}")
        return {
            field.name: (getattr(self, field.name), getattr(other, field.name))
            for field in dataclasses.fields(self)
            if field.name not in _PROVENANCE_FIELDS
            and getattr(self, field.name) != getattr(other, field.name)
        }

    def identifies(self) -> dict[str, Any]:
        """The identification fields that were recorded (not at their defaults), as ``{name: value}``."""
        defaults = {field.name: field.default for field in dataclasses.fields(self)}
        return {name: getattr(self, name) for name in IDENTITY_FIELDS if getattr(self, name) != defaults[name]}

    def to_dict(self) -> dict[str, Any]:
        """All fields as a dict of built-in types (the inverse of `from_dict`)."""
        return {field.name: getattr(self, field.name) for field in dataclasses.fields(self)}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "Certificate":
        """Build a certificate from `to_dict` output.

        Args:
            data: one value per field; fields with a default may be omitted.

        Raises:
            ValueError: on unknown keys, on missing required keys, or on invalid values.
        """
        fields = dataclasses.fields(cls)
        known = {field.name for field in fields}
        required = {
            field.name
            for field in fields
            if field.default is dataclasses.MISSING
            and field.default_factory is dataclasses.MISSING
        }
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"data has unknown Certificate keys {unknown}")
        missing = sorted(required - set(data))
        if missing:
            raise ValueError(f"data is missing Certificate keys {missing}")
        return cls(**data)

    def to_json(self, path: Union[str, PathLike, None] = None) -> str:
        """Serialise to JSON (sorted keys, indent 2; floats round-trip exactly).

        Args:
            path: if given, also write the JSON (with a trailing newline) to this file.

        Returns:
            The JSON text.
        """
        text = json.dumps(self.to_dict(), sort_keys=True, indent=2, allow_nan=False)
        if path is not None:
            Path(path).write_text(text + "\n", encoding="utf-8")
        return text

    @classmethod
    def from_json(cls, path_or_text: Union[str, PathLike]) -> "Certificate":
        """Read a certificate from JSON text or from a JSON file.

        Args:
            path_or_text: a path, or a str holding the JSON object itself (starts with "{").

        Raises:
            ValueError: if the JSON is not an object or does not describe a certificate.
        """
        if isinstance(path_or_text, str) and path_or_text.lstrip().startswith("{"):
            text = path_or_text
        else:
            text = Path(path_or_text).read_text(encoding="utf-8")
        data = json.loads(text)
        if not isinstance(data, dict):
            raise ValueError(f"path_or_text must hold a JSON object, got {type(data).__name__}")
        return cls.from_dict(data)

    def __repr__(self) -> str:
        coverage_percent = 100.0 * self.coverage
        parts = [
            _DISPLAY_NAMES[self.method],
            f"δ={_format_level(self.level)}",
            f"N={self.n_samples}",
            f"k={self.n_failures}",
            f"1−ε={coverage_percent:.2f} % at β={self.confidence:g}",
            f"acceptance {100.0 * self.acceptance_rate:.1f} %",
            f"{self.n_failures_with_inference_failure} failures with failed inference",
        ]
        if self.n_solver_failures:
            parts.append(f"{self.n_solver_failures} solver failures")
        parts.append(f"{self.wall_time_s:.1f} s")
        return f"Certificate({', '.join(parts)})"

    __str__ = __repr__

    def _set(self, name: str, value: Any) -> None:
        object.__setattr__(self, name, value)  # frozen: normalise in __post_init__ only

    def _normalise_int(self, name: str) -> int:
        value = getattr(self, name)
        if isinstance(value, bool) or not isinstance(value, numbers.Integral):
            raise ValueError(f"{name} must be an integer, got {value!r}")
        self._set(name, int(value))
        return int(value)

    def _normalise_float(self, name: str) -> float:
        value = getattr(self, name)
        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            raise ValueError(f"{name} must be a real number, got {value!r}")
        self._set(name, float(value))
        return float(value)


def certify(
    method: str,
    level: float,
    n_samples: int,
    n_failures: int,
    confidence: float,
    **metadata: Any,
) -> Certificate:
    """Certify ``k`` failures among ``N`` rollouts: ε = violation_bound(N, k, β).

    Args:
        method: ``"directcp"`` or ``"jist"``.
        level: δ, the safe-set level.
        n_samples: N, the number of rollouts.
        n_failures: k, the number of unsafe rollouts.
        confidence: β in (0, 1).
        **metadata: the remaining `Certificate` fields (``seed``, ``horizon``,
            ``acceptance_rate``, ``n_inference_failures``,
            ``n_failures_with_inference_failure``, ``wall_time_s``, and optionally
            ``n_solver_failures``, ``scenario``, ``filter``, ``opponent``, ``opponent_model`` and the
            identification fields ``value_hash``, ``inference_score_hash``, ``opponent_hash``,
            ``inference_threshold``, ``bound_thresholds``).
            ``toolbox_version`` defaults to the running toolbox's version.

    Returns:
        The certificate, with ``violation`` the smallest ε certified by (N, k, β).

    Raises:
        ValueError: on an invalid argument, or unknown or missing metadata keys.
    """
    reserved = {"method", "level", "n_samples", "n_failures", "confidence", "violation"}
    known = {field.name for field in dataclasses.fields(Certificate)} - reserved
    unknown = sorted(set(metadata) - known)
    if unknown:
        raise ValueError(f"metadata has unknown keys {unknown}; allowed: {sorted(known)}")
    metadata.setdefault("toolbox_version", _toolbox_version())
    violation = violation_bound(n_samples, n_failures, confidence)
    return Certificate.from_dict(
        dict(
            metadata,
            method=method,
            level=level,
            n_samples=n_samples,
            n_failures=n_failures,
            violation=violation,
            confidence=confidence,
        )
    )


def _format_level(level: float) -> str:
    two_decimals = f"{level:.2f}"
    return two_decimals if float(two_decimals) == level else f"{level:g}"


def _toolbox_version() -> str:
    import toolbox  # lazily: the root package holds only the version this module needs

    return str(getattr(toolbox, "__version__", "unknown"))
