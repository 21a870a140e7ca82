"""How a scenario gets its trained networks without importing :mod:`toolbox.networks` (dependency inversion).

The scenario layer sits below the networks layer (docs/concepts/layers.md), so a scenario cannot build
a network itself. This module is the seam between the two:

* :class:`NetworkSource` is what a scenario needs from wherever its networks live: their names and
  ``load(name, scenario, dtype=..., device=...)``. :class:`toolbox.networks.bundle.Bundle` (a directory
  with a manifest keyed by the declaration's fingerprint) is the one the toolbox ships.
* :func:`register_network_finder` is called by the networks layer when it is imported: it registers
  :func:`toolbox.networks.bundle.find_bundle`, which knows where to look for a scenario's bundle.
* :class:`ScenarioNetworks` is a scenario's typed, lazy view of them: ``networks.load(scenario, "value")``
  finds the source on first use (through the registered finder, unless one was attached with
  :meth:`ScenarioNetworks.attach`), loads the network once and keeps it.

A scenario class with shipped networks (the vehicle–pedestrian family) declares them as properties that
read one :class:`ScenarioNetworks`; a declared scenario gets them from
:func:`toolbox.networks.bundle.attach_networks`. Any process that uses networks imports the networks
layer (``toolbox.filters``, ``toolbox.conformal``'s verification, the command line, ... all do), so the
finder is registered before the first network is asked for. A process that imported only
``toolbox.scenarios`` finds the finder through the entry-point group :data:`FINDER_ENTRY_POINTS`, which
the package's ``setup.cfg`` fills with the bundle search: the scenario layer names no module above it.
"""

from __future__ import annotations

from typing import Any, Callable, Protocol, runtime_checkable

import torch

__all__ = ["NETWORK_NAMES", "NetworkSource", "NetworkFinder", "ScenarioNetworks", "register_network_finder",
           "network_finder", "FINDER_ENTRY_POINTS"]

NETWORK_NAMES: tuple[str, ...] = ("value", "fallback", "adversary", "inference_score", "inference_score_free",
                                  "physical_value", "physical_fallback")
"""The networks a scenario may have, by the names of the capability protocols' members
(:mod:`toolbox.scenarios.capabilities`) and of the training stages' artifacts."""


@runtime_checkable
class NetworkSource(Protocol):
    """Where one scenario's trained networks live (e.g. :class:`toolbox.networks.bundle.Bundle`)."""

    @property
    def names(self) -> tuple[str, ...]:
        """The networks it holds."""

    def load(self, name: str, scenario: Any, *, dtype: torch.dtype = torch.float32,
             device: str | torch.device = "cpu") -> torch.nn.Module:
        """Network ``name`` wired to ``scenario``'s own feature Functions."""

    def describe(self) -> str:
        """Where it is, for messages (e.g. the directory and the fingerprint it is keyed by)."""


NetworkFinder = Callable[[Any], NetworkSource]
"""``finder(scenario) -> NetworkSource``: the source of ``scenario``'s networks; raises (a
FileNotFoundError naming where it looked, or a ValueError for a source made for another declaration)."""

_FINDER: list[NetworkFinder] = []


def register_network_finder(finder: NetworkFinder) -> None:
    """Make ``finder`` the way scenarios find their networks (the networks layer registers its bundle search).

    Args:
        finder: ``(scenario) -> NetworkSource``.

    Raises:
        ValueError: ``finder`` is not callable.
    """
    if not callable(finder):
        raise ValueError(f"finder must be callable (scenario) -> NetworkSource, got {finder!r}")
    _FINDER[:] = [finder]


FINDER_ENTRY_POINTS = "toolbox.network_finders"
"""The entry-point group a finder is looked up in when none was registered in this process (the package
registers its bundle search there, so a scenario finds its networks whatever was imported first)."""


def network_finder() -> NetworkFinder | None:
    """The registered finder; else the first (by name) of the entry-point group :data:`FINDER_ENTRY_POINTS`,
    loaded and registered; else None."""
    if not _FINDER:
        from importlib.metadata import entry_points

        for entry in sorted(entry_points(group=FINDER_ENTRY_POINTS), key=lambda e: e.name):
            register_network_finder(entry.load())  # loading it imports the networks layer, which registers it
            break
    return _FINDER[0] if _FINDER else None


class ScenarioNetworks:
    """One scenario's trained networks (names in :data:`NETWORK_NAMES`), each loaded on first use, then kept.

    Args:
        source: where they live; None (the default) finds it on first use with the registered finder.

    Example:
        >>> networks = ScenarioNetworks()
        >>> networks.loaded
        ()
    """

    def __init__(self, source: NetworkSource | None = None) -> None:
        self._source: NetworkSource | None = None
        self._loaded: dict[str, torch.nn.Module] = {}
        if source is not None:
            self.attach(source)

    def attach(self, source: NetworkSource) -> None:
        """Take the networks from ``source`` from now on; the networks loaded from the previous one are dropped.

        Raises:
            ValueError: ``source`` is not a :class:`NetworkSource`.
        """
        if not isinstance(source, NetworkSource):
            raise ValueError(f"source must be a NetworkSource (names, load, describe), got {type(source).__name__}")
        self._source = source
        self._loaded.clear()

    @property
    def attached(self) -> NetworkSource | None:
        """The source attached or found so far (None before the first load without an attached source)."""
        return self._source

    @property
    def loaded(self) -> tuple[str, ...]:
        """The names of the networks loaded so far."""
        return tuple(self._loaded)

    def source(self, scenario: Any) -> NetworkSource:
        """The attached source, else the one the registered finder finds for ``scenario`` (then kept).

        Raises:
            LookupError: no source is attached and no finder is registered (the networks layer was not imported).
        """
        if self._source is None:
            finder = network_finder()
            if finder is None:
                name = getattr(scenario, "name", type(scenario).__name__)
                raise LookupError(f"scenario {name!r} has no network source attached, and none can be found: the "
                                  "networks layer registers its bundle search when it is imported (import "
                                  "toolbox.networks, or toolbox.filters, which imports it)")
            self.attach(finder(scenario))
        assert self._source is not None
        return self._source

    def load(self, scenario: Any, name: str) -> torch.nn.Module:
        """Network ``name`` of ``scenario`` (its dtype and device), loaded from the source on first use.

        Raises:
            ValueError: ``name`` is not in :data:`NETWORK_NAMES`.
            LookupError: see :meth:`source`.
        """
        if name not in NETWORK_NAMES:
            raise ValueError(f"network name must be one of {NETWORK_NAMES}, got {name!r}")
        if name not in self._loaded:
            self._loaded[name] = self.source(scenario).load(name, scenario, dtype=scenario.dtype,
                                                             device=scenario.device)
        return self._loaded[name]
