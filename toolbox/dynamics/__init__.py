"""Symbolic dynamics: discrete systems declared in CasADi (bicycle, particle) and the joint system F.

The names are imported on first use (``from toolbox.dynamics import InteractionSystem``), so importing the
package stays cheap and free of cycles with `toolbox.belief`.
"""

from toolbox._lazy import lazy_exports

_LAZY_EXPORTS = {
    "DiscreteSystem": "system",
    "EgoOpponentSteps": "joint",
    "InteractionSystem": "joint",
    "SensedInteractionSystem": "sensed",
    "kinematic_bicycle": "bicycle",
    "velocity_particle": "particle",
}

__all__ = ["DiscreteSystem", "EgoOpponentSteps", "InteractionSystem", "SensedInteractionSystem", "kinematic_bicycle", "velocity_particle"]


__getattr__, __dir__ = lazy_exports(__name__, _LAZY_EXPORTS, __all__)
