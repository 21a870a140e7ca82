"""Scenarios by name: the 18-D running example and small systems with known values.

>>> import toolbox as tb
>>> sc = tb.scenarios.get("vehicle_pedestrian")
"""

from __future__ import annotations

from typing import Callable

from toolbox.scenarios.base import FullBound, InferredBound, InitialStates, InteractionScenario, OpponentBound
from toolbox.scenarios.declaration import DeclaredScenario, ScenarioDeclaration

__all__ = ["get", "register", "names", "InteractionScenario", "InitialStates", "OpponentBound",
           "InferredBound", "FullBound", "ScenarioDeclaration", "DeclaredScenario"]

_REGISTRY: dict[str, Callable[..., InteractionScenario]] = {}
_CACHE: dict[tuple, InteractionScenario] = {}


def register(name: str, factory: Callable[..., InteractionScenario]) -> None:
    """Register a scenario factory under ``name`` (keyword arguments pass through :func:`get`).

    Re-registering a name replaces its factory and drops the instances :func:`get` cached for it.
    """
    if not name or not isinstance(name, str):
        raise ValueError(f"name must be a nonempty string, got {name!r}")
    if not callable(factory):
        raise ValueError(f"factory must be callable (**options) -> InteractionScenario, got {factory!r}")
    _REGISTRY[name] = factory
    for key in [k for k in _CACHE if k[0] == name]:
        del _CACHE[key]


def names() -> list[str]:
    """Registered scenario names."""
    return sorted(_REGISTRY)


def get(name: str, **options) -> InteractionScenario:
    """The scenario registered as ``name`` (built once per distinct options, then cached)."""
    if name not in _REGISTRY:
        raise ValueError(f"unknown scenario {name!r}; registered: {names()}")
    key = (name, tuple(sorted((k, repr(v)) for k, v in options.items())))
    if key not in _CACHE:
        _CACHE[key] = _REGISTRY[name](**options)
    return _CACHE[key]


def _vehicle_pedestrian(**options) -> InteractionScenario:
    from toolbox.scenarios.vehicle_pedestrian import VehiclePedestrian

    return VehiclePedestrian(**options)


register("vehicle_pedestrian", _vehicle_pedestrian)


def _vehicle_pedestrian_narrow(**options) -> InteractionScenario:
    from toolbox.scenarios.vehicle_pedestrian import NARROW_PARAMETERS, VehiclePedestrian

    options.setdefault("parameters", NARROW_PARAMETERS)
    return VehiclePedestrian(name="vehicle_pedestrian_narrow", **options)


register("vehicle_pedestrian_narrow", _vehicle_pedestrian_narrow)


def _corridor(**options) -> InteractionScenario:
    from toolbox.scenarios.corridor import CorridorScenario

    return CorridorScenario(**options)


register("corridor", _corridor)


def _vehicle_pedestrian_noisy(**options) -> InteractionScenario:
    from toolbox.scenarios.vehicle_pedestrian_noisy import VehiclePedestrianNoisy

    return VehiclePedestrianNoisy(**options)


register("vehicle_pedestrian_noisy", _vehicle_pedestrian_noisy)
