"""The ``--scenario`` and ``--bundle`` options every sub-command shares: argument parsing only.

A helper outside the layers (it imports none of them, so the command line's parser is built without torch
or CasADi); the options are resolved by :func:`toolbox.networks.resolve.scenario_from_arguments`, which
every sub-command calls.
"""

from __future__ import annotations

import argparse
import os
import sys

__all__ = ["SCENARIO_HELP", "BUNDLE_HELP", "add_scenario_arguments", "add_bundle_argument",
           "importable_working_directory"]

SCENARIO_HELP = ("a registered scenario, one an installed package registers (entry-point group toolbox.scenarios), "
                 "or package.module:attribute naming a ScenarioDeclaration or a factory, importable from the working "
                 "directory (default: %(default)s)")
BUNDLE_HELP = ("the bundle of trained networks to use (a directory with bundle.json, for this scenario's declaration); "
               "default: the shipped one, else the one toolbox train installed for this declaration")


def add_scenario_arguments(parser: argparse.ArgumentParser, *, default: str = "vehicle_pedestrian",
                           help: str | None = None, bundle: bool = True) -> None:
    """Add ``--scenario`` (and ``--bundle DIR``) to a sub-command's parser.

    Args:
        parser: the sub-command's parser.
        default: the default scenario.
        help: ``--scenario``'s help (default :data:`SCENARIO_HELP`).
        bundle: also add ``--bundle`` (:func:`add_bundle_argument`).
    """
    parser.add_argument("--scenario", default=default, help=help or SCENARIO_HELP)
    if bundle:
        add_bundle_argument(parser)


def add_bundle_argument(parser: argparse.ArgumentParser, *, repeated: bool = False) -> None:
    """Add ``--bundle DIR``; ``repeated``: it may be given once per scenario (``toolbox regimes``), as a list."""
    if repeated:
        parser.add_argument("--bundle", action="append", default=None, metavar="DIR",
                            help=BUNDLE_HELP + "; once per scenario, each attached to the scenario its manifest names")
    else:
        parser.add_argument("--bundle", default=None, metavar="DIR", help=BUNDLE_HELP)


def importable_working_directory() -> None:
    """Put the working directory first on ``sys.path`` (as ``python -m`` does) unless it is on it already, so
    that the ``toolbox`` console script finds ``--scenario examples.NAME:declaration`` from the repository root."""
    cwd = os.getcwd()
    if not any(os.path.abspath(p or os.curdir) == cwd for p in sys.path):
        sys.path.insert(0, cwd)
