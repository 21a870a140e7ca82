"""What a cached stage or label set was made from, on the scenario's side: its declaration's fingerprint.

Every cache of synthesis (the finished stages and checkpoints of :func:`~toolbox.synthesis.pipeline.train_all`,
the h_L label cache of :func:`~toolbox.synthesis.inference_score.train_inference_score`) hashes
:func:`scenario_identity`: the scenario's name and
:meth:`~toolbox.scenarios.declaration.ScenarioDeclaration.fingerprint` (the serialised CasADi Functions, the
prior's source or declared version, the layout and the parameters). An edit of the dynamics, the margin or
the prior changes the fingerprint, so every cached stage and label made before it is refused.
"""

from __future__ import annotations

from typing import Any

__all__ = ["scenario_fingerprint", "scenario_identity"]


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
