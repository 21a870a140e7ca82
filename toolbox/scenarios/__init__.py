"""Scenarios by name: the 18-D running example and small systems with known values.

>>> import toolbox as tb
>>> sc = tb.scenarios.get("vehicle_pedestrian")
"""

from __future__ import annotations

from typing import Callable

from toolbox.scenarios.base import FullBound, InferredBound, InitialStates, InteractionScenario, OpponentBound
from toolbox.scenarios.declaration import DeclaredScenario, ScenarioDeclaration, StateLayout

__all__ = ["get", "register", "names", "ENTRY_POINT_GROUP", "InteractionScenario", "InitialStates", "OpponentBound",
           "InferredBound", "FullBound", "ScenarioDeclaration", "DeclaredScenario", "StateLayout"]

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


ENTRY_POINT_GROUP = "toolbox.scenarios"
"""The entry-point group through which an installed package registers scenarios: each entry point's name is
the scenario's name and its object a :class:`ScenarioDeclaration`, a factory or a scenario (see :func:`get`).
In ``setup.cfg``::

    [options.entry_points]
    toolbox.scenarios =
        crossing = mylab.crossing:declaration
"""


def _entry_points() -> dict[str, object]:
    """The entry points of `ENTRY_POINT_GROUP` of the installed distributions, by name (not yet loaded)."""
    from importlib.metadata import entry_points

    return {ep.name: ep for ep in entry_points(group=ENTRY_POINT_GROUP)}


def names() -> list[str]:
    """Registered scenario names, and the names installed packages register through `ENTRY_POINT_GROUP`."""
    return sorted(set(_REGISTRY) | set(_entry_points()))


def _as_scenario(obj: object, spelling: str, options: dict) -> InteractionScenario:
    """The scenario that ``obj`` (a declaration, a scenario or a factory of either) stands for."""
    if isinstance(obj, ScenarioDeclaration):
        return DeclaredScenario(obj, **options)
    if isinstance(obj, InteractionScenario):
        if options:
            raise ValueError(f"scenario {spelling!r} names a scenario object, which takes no options; got "
                             f"{sorted(options)}")
        return obj
    if callable(obj):
        built = obj(**options)
        if isinstance(built, ScenarioDeclaration):
            return DeclaredScenario(built)
        if isinstance(built, InteractionScenario):
            return built
        raise ValueError(f"scenario factory {spelling!r} returned {type(built).__name__}; expected a "
                         "ScenarioDeclaration or an InteractionScenario")
    raise ValueError(f"scenario {spelling!r} names a {type(obj).__name__}; expected a ScenarioDeclaration, an "
                     "InteractionScenario or a factory returning one")


def _resolve_module_attribute(spelling: str) -> object:
    """The object ``package.module:attribute`` names (the attribute may be dotted). A module not found on
    ``sys.path`` is looked for in the working directory too (appended to ``sys.path``), as ``python -m`` does."""
    import importlib
    import os
    import sys

    module_name, _, attribute = spelling.partition(":")
    if not module_name or not attribute:
        raise ValueError(f"scenario {spelling!r}: expected 'package.module:attribute'")
    try:
        try:
            obj: object = importlib.import_module(module_name)
        except ModuleNotFoundError as missing:
            # a console script (`toolbox train`) does not put the working directory on sys.path, as `python -m`
            # does: look there last, so that `examples.NAME:declaration` resolves from the repository root
            top, here = module_name.split(".")[0], os.getcwd()
            if missing.name != top or here in sys.path or not any(
                    os.path.exists(os.path.join(here, top + suffix)) for suffix in ("", ".py")):
                raise
            sys.path.append(here)
            obj = importlib.import_module(module_name)
    except ImportError as error:
        raise ValueError(f"scenario {spelling!r}: cannot import module {module_name!r} ({error}); is it on "
                         "sys.path (run from the directory that contains it, or install its package)?") from error
    for part in attribute.split("."):
        if not hasattr(obj, part):
            raise ValueError(f"scenario {spelling!r}: module {module_name!r} has no attribute {attribute!r}")
        obj = getattr(obj, part)
    return obj


def get(name: str, **options) -> InteractionScenario:
    """The scenario ``name`` stands for (built once per distinct options, then cached).

    Args:
        name: a registered name (:func:`register`), a name an installed package registers through the
            entry-point group `ENTRY_POINT_GROUP`, or ``package.module:attribute``, naming a
            :class:`ScenarioDeclaration`, an :class:`InteractionScenario`, or a factory
            ``(**options) -> either``.
        **options: passed to the factory (or to :class:`DeclaredScenario` for a declaration).

    Raises:
        ValueError: the name is unknown, its module cannot be imported, or it names something else.
    """
    if not isinstance(name, str) or not name:
        raise ValueError(f"name must be a nonempty string, got {name!r}")
    key = (name, tuple(sorted((k, repr(v)) for k, v in options.items())))
    if key in _CACHE:
        return _CACHE[key]
    if name in _REGISTRY:
        scenario = _REGISTRY[name](**options)
    elif ":" in name:
        scenario = _as_scenario(_resolve_module_attribute(name), name, options)
    else:
        installed = _entry_points()
        if name not in installed:
            raise ValueError(f"unknown scenario {name!r}; registered: {names()}, or name your own as "
                             "'package.module:attribute'")
        scenario = _as_scenario(installed[name].load(), name, options)  # type: ignore[attr-defined]
    _CACHE[key] = scenario
    return scenario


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
