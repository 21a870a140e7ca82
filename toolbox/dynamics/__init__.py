"""Symbolic dynamics: discrete systems declared in CasADi (bicycle, particle) and the joint system F.

The names are imported on first use (``from toolbox.dynamics import InteractionSystem``), so importing the
package stays cheap and free of cycles with `toolbox.belief`.
"""

from importlib import import_module
from typing import Any

_LAZY_EXPORTS = {
    "DiscreteSystem": "system",
    "EgoOpponentSteps": "joint",
    "InteractionSystem": "joint",
    "SensedInteractionSystem": "sensed",
    "kinematic_bicycle": "bicycle",
    "velocity_particle": "particle",
}

__all__ = ["DiscreteSystem", "EgoOpponentSteps", "InteractionSystem", "SensedInteractionSystem", "kinematic_bicycle", "velocity_particle"]


def __getattr__(name: str) -> Any:
    module_name = _LAZY_EXPORTS.get(name)
    if module_name is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(import_module(f"{__name__}.{module_name}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
