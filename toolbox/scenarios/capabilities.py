"""What a scenario may add to :class:`~toolbox.scenarios.base.InteractionScenario`: capability protocols.

Every scenario has the base contract (dynamics, margin, task policy, P_0, the inferred bound). Some
scenarios add more, and the layers above use it only through these protocols:

* :class:`FilterNetworks` — ``value``, ``fallback``: what a filter is built from, so that
  :func:`~toolbox.filters.make_filter` needs no networks passed;
* :class:`ProvidesNetworks` — those and ``adversary``, ``inference_score``: all the shipped (or
  closed-form) networks, so that verification and studies can run without passing them.
* :class:`PhysicalBaseline` — ``physical_value``, ``physical_fallback``: the physical-space baseline.
* :class:`Trainable` — ``FEATURES``, ``feature_function``, ``draw_training_states``: what the synthesis
  pipeline (value iteration, policies, h_L) and artifact loading need. Every
  :class:`~toolbox.scenarios.declaration.DeclaredScenario` has it (declared, or defaults derived from its
  declaration: :mod:`toolbox.scenarios.features`).
* :class:`CustomEgoCandidates` — ``ego_action_candidates``, ``task_candidate_index``: the ego's E(z) of
  the max–min (otherwise a 3^m_e grid over the control box plus the task action).

Check a capability once, where it is first needed, with :func:`require` (a ValueError that names the
capability and the missing members) or :func:`supports` (a bool). Both look members up statically
(``inspect.getattr_static``), so checking never loads a network: on Python 3.11, ``isinstance`` against a
runtime-checkable protocol evaluates properties, which would load (or fail to find) shipped artifacts.

>>> from toolbox import scenarios
>>> from toolbox.scenarios.capabilities import PhysicalBaseline, supports
>>> supports(scenarios.get("corridor"), PhysicalBaseline)
False
"""

from __future__ import annotations

import inspect
from typing import Any, Protocol, runtime_checkable

import torch

__all__ = ["FilterNetworks", "ProvidesNetworks", "PhysicalBaseline", "Trainable", "CustomEgoCandidates", "CAPABILITIES",
           "capability_members", "missing_members", "supports", "require", "capabilities_of"]


@runtime_checkable
class FilterNetworks(Protocol):
    """The networks a filter is built from: V and π^shield (what :func:`~toolbox.filters.make_filter` needs)."""

    @property
    def value(self) -> Any:
        """V(z): (B, n) -> (B,)."""

    @property
    def fallback(self) -> Any:
        """π^shield(z): (B, n) -> (B, m_e)."""


@runtime_checkable
class ProvidesNetworks(FilterNetworks, Protocol):
    """All the shipped (or closed-form) networks: V and π^shield, the adversarial opponent and h_L."""

    @property
    def adversary(self) -> Any:
        """π_o(z, θ*): (B, n), (B,) -> (B, m_o)."""

    @property
    def inference_score(self) -> Any:
        """h_L(z): (B, n) -> (B,), ≥ 0 where inference is predicted to hold."""


@runtime_checkable
class PhysicalBaseline(Protocol):
    """The physical-space baseline's networks (V and π^shield of the physical state, against D)."""

    @property
    def physical_value(self) -> Any:
        """V_phys(z): (B, n) -> (B,)."""

    @property
    def physical_fallback(self) -> Any:
        """π^shield_phys(z): (B, n) -> (B, m_e)."""


@runtime_checkable
class Trainable(Protocol):
    """What synthesis needs: network inputs by name and a broad training distribution."""

    FEATURES: tuple[str, ...]
    """The names of the feature sets the scenario provides (what ``feature_function`` accepts)."""

    def feature_function(self, name: str) -> Any:
        """The feature map ``name`` (one of ``FEATURES``): (…, n) -> (…, d), with an ``interval(lo, hi)`` mode
        for bounds (e.g. :class:`~toolbox.symbolic.adapters.SingleOutput` of a lowered CasADi Function); a
        ValueError naming ``FEATURES`` for an unknown name."""

    def draw_training_states(self, n: int, rng: Any) -> torch.Tensor:
        """(n, state_dim) states from a box wider than P_0, for learning only."""


@runtime_checkable
class CustomEgoCandidates(Protocol):
    """The scenario's own ego candidates E(z) for the max–min, and where the task action is among them."""

    task_candidate_index: int

    def ego_action_candidates(self, states: torch.Tensor) -> torch.Tensor:
        """(B, I, m_e) ego actions."""


CAPABILITIES: dict[str, type] = {
    "filter networks": FilterNetworks,
    "networks": ProvidesNetworks,
    "physical baseline": PhysicalBaseline,
    "training": Trainable,
    "ego candidates": CustomEgoCandidates,
}


def capability_members(capability: type) -> tuple[str, ...]:
    """The attribute names a capability protocol declares, in declaration order."""
    if capability not in CAPABILITIES.values():
        raise ValueError(f"capability must be one of {[c.__name__ for c in CAPABILITIES.values()]}, got {capability!r}")
    names: list[str] = []
    for cls in reversed(capability.__mro__):  # inherited capabilities' members first
        if cls in CAPABILITIES.values():
            names += [k for k in vars(cls).get("__annotations__", {}) if k not in names]
            names += [k for k in vars(cls) if not k.startswith("_") and k not in names]
    return tuple(names)


def _label(capability: type) -> str:
    return next(k for k, v in CAPABILITIES.items() if v is capability)


def missing_members(scenario: Any, capability: type) -> tuple[str, ...]:
    """The members of ``capability`` that ``scenario`` lacks (statically: no property is evaluated)."""
    missing = []
    for name in capability_members(capability):
        try:
            inspect.getattr_static(scenario, name)
        except AttributeError:
            missing.append(name)
    return tuple(missing)


def supports(scenario: Any, capability: type) -> bool:
    """Whether ``scenario`` has every member of ``capability`` (a static check: nothing is loaded)."""
    return not missing_members(scenario, capability)


def require(scenario: Any, capability: type, *, purpose: str = "", hint: str = "") -> Any:
    """``scenario`` if it has ``capability``, else a ValueError naming the capability and what is missing.

    Args:
        scenario: the scenario.
        capability: one of :data:`CAPABILITIES`' protocols.
        purpose: what needs it (e.g. ``"make_filter(physical=True)"``), for the message.
        hint: how to do without (e.g. ``"pass value= and fallback_network="``), for the message.
    """
    missing = missing_members(scenario, capability)
    if missing:
        name = getattr(scenario, "name", type(scenario).__name__)
        need = f"{purpose} needs" if purpose else "this needs"
        raise ValueError(
            f"{need} the {_label(capability)} capability ({capability.__name__}), which scenario {name!r} "
            f"({type(scenario).__name__}) does not provide: no {', '.join(missing)}" + (f"; {hint}" if hint else ""))
    return scenario


def capabilities_of(scenario: Any) -> tuple[str, ...]:
    """The names (keys of :data:`CAPABILITIES`) of the capabilities ``scenario`` provides."""
    return tuple(k for k, v in CAPABILITIES.items() if supports(scenario, v))
