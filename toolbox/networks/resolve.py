"""The one resolver of every ``--scenario``: a scenario by name or ``package.module:attribute``, with its networks.

Every command line (``toolbox``'s sub-commands, ``toolbox export``) and the pytest plugin call
:func:`resolve_scenario` (or :func:`scenario_from_arguments`): it resolves the spelling with
:func:`toolbox.scenarios.get` and attaches the networks of the scenario's bundle
(:func:`~toolbox.networks.bundle.find_bundle`, or the ``--bundle DIR`` given).
"""

from __future__ import annotations

import argparse
import inspect
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from toolbox.networks.bundle import BundleNotFoundError, attach_networks, find_bundle, load_bundle, read_manifest
from toolbox.scenario_options import importable_working_directory
from toolbox.scenarios.networks import NETWORK_NAMES, ScenarioNetworks

__all__ = ["resolve_scenario", "resolve_scenarios", "scenario_from_arguments", "why_no_networks"]

_NOT_FOUND: dict[str, str] = {}  # scenario spelling -> why resolve_scenario found no bundle for it


def _defines_networks(scenario: Any) -> bool:
    """Whether the scenario's class defines network properties itself (e.g. the corridor's closed forms): it
    takes no bundle unless one is passed explicitly."""
    return any(_static(type(scenario), n) is not None for n in NETWORK_NAMES)


def _static(obj: Any, name: str) -> Any:
    try:
        return inspect.getattr_static(obj, name)
    except AttributeError:
        return None


def _networks_property(scenario: Any) -> Any:
    return _static(scenario, "networks")


def resolve_scenario(name: str, *, bundle: str | Path | None = None, **options) -> Any:
    """``scenarios.get(name, **options)`` with its networks: the one resolver of every ``--scenario``.

    Args:
        name: a registered name, an installed entry point's, or ``package.module:attribute`` (a declaration or
            a factory; see :func:`toolbox.scenarios.get`); the working directory is made importable for it.
        bundle: an explicit bundle directory (``--bundle DIR``), attached to the scenario; it must match.
        **options: passed to the scenario's factory.

    Without ``bundle``, a scenario with network properties of its own finds its bundle on first use (or, like
    the corridor, computes its networks in closed form and takes no bundle); any other scenario gets the networks of the bundle :func:`~toolbox.networks.bundle.find_bundle` finds, if there is one (a scenario
    with no trained networks still resolves: it can be simulated unfiltered, or trained).

    The networks are attached to the object ``scenarios.get`` caches, so the library functions that resolve
    the same name later (``simulate``, ``run_study``, ...) get them too.

    Raises:
        ValueError: an unknown or malformed ``name``; a ``bundle`` of another scenario or declaration.
    """
    from toolbox import scenarios

    if isinstance(name, str) and ":" in name:
        importable_working_directory()
    scenario = scenarios.get(name, **options)
    if bundle is not None:
        return attach_networks(scenario, load_bundle(bundle, scenario))
    if not isinstance(_networks_property(scenario), ScenarioNetworks) and not _defines_networks(scenario):
        try:
            attach_networks(scenario, find_bundle(scenario))
        except BundleNotFoundError as error:
            _NOT_FOUND[name] = str(error)
        else:
            _NOT_FOUND.pop(name, None)
    return scenario


def why_no_networks(name: str) -> str | None:
    """Why :func:`resolve_scenario` of ``name`` attached no networks (the search's message: where it looked and how
    to get them), or None if it found a bundle or was not asked; what the command line adds to an error about
    missing networks."""
    return _NOT_FOUND.get(name)


def resolve_scenarios(names: Sequence[str], bundles: Sequence[str | Path] = ()) -> list[Any]:
    """:func:`resolve_scenario` of each name, each bundle attached to the scenario its manifest names.

    Args:
        names: scenario spellings (e.g. the scenarios of ``toolbox regimes``).
        bundles: bundle directories (``--bundle DIR``, once per scenario).

    Raises:
        ValueError: a bundle whose scenario none of ``names`` resolves to, or two bundles for one scenario;
            see also :func:`~toolbox.networks.bundle.load_bundle`.
    """
    resolved = [resolve_scenario(n) for n in names]
    taken: dict[str, Path] = {}
    for directory in map(Path, bundles):
        wanted = read_manifest(directory).scenario
        matching = [sc for sc in resolved if sc.name == wanted]
        if not matching:
            raise ValueError(f"bundle {directory} is for scenario {wanted!r}, which is none of "
                             f"{sorted({sc.name for sc in resolved})}")
        if wanted in taken:
            raise ValueError(f"two bundles for scenario {wanted!r}: {taken[wanted]} and {directory}")
        taken[wanted] = directory
        for sc in matching:
            attach_networks(sc, load_bundle(directory, sc))
    return resolved


def scenario_from_arguments(args: argparse.Namespace, **options) -> Any:
    """:func:`resolve_scenario` of ``args.scenario`` with ``args.bundle`` (None when the command has no
    ``--bundle``): what every sub-command calls (the options come from
    :func:`toolbox.scenario_options.add_scenario_arguments`)."""
    return resolve_scenario(args.scenario, bundle=getattr(args, "bundle", None), **options)
