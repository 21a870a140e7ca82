"""Is this the filter (and opponent) a certificate is about? One comparison for every deployment.

`deployment_identity` computes what a certificate of a filter would record, as `verify` records it, and
`identity_mismatches` compares it with a certificate. The gymnasium wrapper (:mod:`toolbox.deploy.gym`) and
the exported C code (:mod:`toolbox.deploy.codegen`) refuse a certificate on which they differ.
"""

from __future__ import annotations

import math
from typing import Any

from toolbox.identity import object_hash
from toolbox.rollout.opponents import opponent_model_of

__all__ = ["deployment_identity", "identity_mismatches", "as_certificate", "format_identity"]


def deployment_identity(safety_filter, *, opponent: Any = None, scenario: Any = None) -> dict[str, Any]:
    """What a certificate of ``safety_filter`` against ``opponent`` would record, computed as `verify` does.

    Args:
        safety_filter: the filter (a `VerifiedFilter` answers for the filter it deploys).
        opponent: the opponent it runs against (None: left out).
        scenario: the system (None: left out).

    Returns:
        ``{"scenario", "level", "value_hash", "bound_thresholds", "opponent_hash", "opponent_model"}``, the
        keys of what was given: the name, δ, `toolbox.identity.object_hash` of V, the thresholds ε of the
        filter's inferred bound (``()`` without one), the opponent's hash and its opponent model.
    """
    thresholds = getattr(getattr(safety_filter, "bound", None), "thresholds", None)
    identity: dict[str, Any] = {
        "level": float(safety_filter.level),
        "value_hash": object_hash(getattr(safety_filter, "value", None)),
        "bound_thresholds": tuple(float(t) for t in thresholds) if thresholds is not None else (),
    }
    if scenario is not None:
        identity["scenario"] = str(getattr(scenario, "name", type(scenario).__name__))
    if opponent is not None:
        identity["opponent_hash"] = object_hash(opponent)
        identity["opponent_model"] = opponent_model_of(opponent)
    return identity


def identity_mismatches(certificate, identity: dict[str, Any]) -> dict[str, tuple[Any, Any]]:
    """The fields on which ``identity`` (from `deployment_identity`) differs from what ``certificate`` records.

    A field the certificate does not record (a hash ``""``, thresholds ``()``, an empty scenario name: older
    certificates) is not compared; δ and the opponent model always are.

    Args:
        certificate: a `toolbox.conformal.Certificate` or a `toolbox.conformal.Verification`.
        identity: the deployment's identity.

    Returns:
        ``{field: (certified, deployed)}``, empty when they agree.
    """
    certificate = as_certificate(certificate)
    differences: dict[str, tuple[Any, Any]] = {}
    for name, deployed in identity.items():
        certified = getattr(certificate, name)
        if name == "level":
            same = math.isclose(float(certified), float(deployed), rel_tol=0.0, abs_tol=1e-12)
        elif name == "bound_thresholds":
            certified = tuple(certified)
            same = not certified or (len(certified) == len(deployed) and all(
                math.isclose(a, b, rel_tol=0.0, abs_tol=1e-12) for a, b in zip(certified, deployed)))
        elif name == "opponent_model":
            same = certified == deployed
        else:  # a hash or the scenario name: compared where recorded
            same = not certified or certified == deployed
        if not same:
            differences[name] = (certified, deployed)
    return differences


def as_certificate(certificate):
    inner = getattr(certificate, "certificate", None)
    if inner is not None and hasattr(inner, "violation"):  # a Verification
        return inner
    if not hasattr(certificate, "violation") or not hasattr(certificate, "level"):
        raise ValueError(f"certificate must be a toolbox.conformal.Certificate or Verification, got "
                         f"{type(certificate).__name__}")
    return certificate


def format_identity(identity: dict[str, Any]) -> str:
    def value(name: str, v: Any) -> str:
        if name.endswith("_hash"):
            return (v[:16] + "…") if v else "(not recorded)"
        return repr(v)

    return "{" + ", ".join(f"{name}: {value(name, v)}" for name, v in identity.items()) + "}"
