"""What a cached stage or label set was made from, on the scenario's side: its declaration's fingerprint.

Every cache of synthesis (the finished stages and checkpoints of :func:`~toolbox.synthesis.pipeline.train_all`,
the h_L label cache of :func:`~toolbox.synthesis.inference_score.train_inference_score`) hashes
:func:`scenario_identity`: the scenario's name and
:meth:`~toolbox.scenarios.declaration.ScenarioDeclaration.fingerprint` (the serialised CasADi Functions, the
prior's source or declared version, the layout and the parameters). An edit of the dynamics, the margin or
the prior changes the fingerprint, so every cached stage and label made before it is refused. A stage's key
also hashes the feature maps it reads (:func:`feature_hashes`), which a scenario may define outside its
declaration.
"""

from __future__ import annotations

import hashlib
from typing import Any, Iterable

from toolbox.symbolic.adapters import casadi_function

__all__ = ["scenario_fingerprint", "scenario_identity", "feature_hashes"]


def scenario_fingerprint(scenario: Any) -> str:
    """``scenario.declaration.fingerprint()``: a SHA-256 hex digest of what the scenario computes.

    Args:
        scenario: an :class:`~toolbox.scenarios.base.InteractionScenario` (every one has a ``declaration``).

    Raises:
        ValueError: the scenario has no ``declaration``, or its fingerprint cannot be computed (e.g. the
            source of its prior is unavailable and it declares no ``version``); the message names the scenario.
    """
    name = getattr(scenario, "name", type(scenario).__name__)
    try:
        declaration = scenario.declaration
    except AttributeError as error:
        raise ValueError(f"cache keys hash scenario.declaration.fingerprint(), but scenario {name!r} "
                         f"({type(scenario).__name__}) has no declaration ({error})") from error
    try:
        return str(declaration.fingerprint())
    except ValueError as error:
        raise ValueError(f"cache keys hash scenario.declaration.fingerprint(), which failed for scenario "
                         f"{name!r}: {error}") from error


def scenario_identity(scenario: Any, fingerprint: str | None = None) -> dict[str, str]:
    """``{"name": …, "fingerprint": …}``, the scenario's part of every synthesis cache key.

    Args:
        scenario: the scenario.
        fingerprint: its :func:`scenario_fingerprint`, if already computed (it takes a fraction of a second
            on the 18-D scenario).
    """
    return {"name": str(scenario.name), "fingerprint": fingerprint or scenario_fingerprint(scenario)}


def feature_hashes(scenario: Any, names: Iterable[str]) -> dict[str, str]:
    """SHA-256 of each feature map ``names`` reads, by name: of its serialised CasADi Function, or, for a map
    written in torch (nothing to serialise), ``"torch:" + its class name`` (then only the fingerprint guards it).

    Args:
        scenario: the scenario (its ``feature_function``).
        names: feature-set names.

    Raises:
        ValueError: a name the scenario does not provide (its ``feature_function``'s error).
    """
    hashes = {}
    for name in names:
        features = scenario.feature_function(name)
        function = casadi_function(features)
        hashes[name] = ("torch:" + type(features).__name__ if function is None
                        else hashlib.sha256(function.serialize().encode("utf-8")).hexdigest())
    return hashes
