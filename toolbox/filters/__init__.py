"""Safety filters: the protocol, the switch, QP and gameplay filters, the exact fallback, and verified deployment."""

from toolbox.filters.fallback import FallbackChoice, MaxMinDecision, MaxMinFallback
from toolbox.filters.gameplay import GameplayFilter, GameplaySettings, greedy_opponent
from toolbox.filters.maxmin import MinimaxGrid, ego_candidates, minimax_grid
from toolbox.filters.protocol import FilterOutput, FilterStatus, Policy, SafetyFilter
from toolbox.filters.qp import QPFilter
from toolbox.filters.qp_solvers import (
    ProjectionQP,
    QPSolution,
    QPSolverSettings,
    QPStatus,
    project,
    solve_projection,
    solve_projection_cvxpy,
    solve_projection_exact,
    solve_projection_osqp,
)
from toolbox.filters.switch import SwitchFilter, worst_successor_value
from toolbox.filters.verified import Decision, Rejected, VerifiedFilter, VerifiedOutput

__all__ = ["FilterOutput", "FilterStatus", "Policy", "SafetyFilter", "SwitchFilter", "worst_successor_value",
           "make_filter", "Switch", "QPFilter", "QP", "VerifiedFilter", "Verified", "VerifiedOutput", "Decision",
           "Rejected", "ProjectionQP", "QPSolution", "QPSolverSettings", "QPStatus", "project", "solve_projection",
           "solve_projection_cvxpy", "solve_projection_exact", "solve_projection_osqp",
           "MaxMinFallback", "MaxMinDecision", "FallbackChoice", "make_fallback", "FALLBACKS", "FILTER_NAMES",
           "MinimaxGrid", "minimax_grid", "ego_candidates", "GameplayFilter", "GameplaySettings", "Gameplay",
           "greedy_opponent"]

Switch = SwitchFilter
QP = QPFilter
Verified = VerifiedFilter
Gameplay = GameplayFilter


FALLBACKS = ("exact", "network")
FILTER_NAMES = ("switch", "qp", "gameplay")


def _networks(scenario, physical: bool, value, network, *, need_value: bool, need_network: bool):
    """V and π_net: the explicit ones, else the scenario's (checked once against its capabilities)."""
    from toolbox.scenarios.capabilities import FilterNetworks, PhysicalBaseline, require

    capability = PhysicalBaseline if physical else FilterNetworks
    if (need_value and value is None) or (need_network and network is None):
        purpose = "make_filter(physical=True)" if physical else "make_filter without value= and fallback_network="
        require(scenario, capability, purpose=purpose,
                hint="pass value= and fallback_network= (and bound=) explicitly")
    if need_value and value is None:
        value = scenario.physical_value if physical else scenario.value
    if need_network and network is None:
        network = scenario.physical_fallback if physical else scenario.fallback
    return value, network


def make_fallback(scenario, *, physical: bool = False, fallback: str = "exact", bound=None, value=None,
                  fallback_network=None):
    """π^shield of the shipped BeliefSF (or, with ``physical=True``, of the physical baseline).

    Args:
        scenario: any scenario; without ``value`` / ``fallback_network`` it must provide networks
            (:class:`~toolbox.scenarios.capabilities.FilterNetworks`, or
            :class:`~toolbox.scenarios.capabilities.PhysicalBaseline` with ``physical=True``).
        physical: the physical baseline's V, network and full opponent box D.
        fallback: "exact" (the max–min over E(z) plus the network's action, :class:`MaxMinFallback`) or
            "network" (the fallback network alone).
        bound: the opponent set of the max–min (default: Û(z), or D with ``physical=True``).
        value: V of the max–min (default: the scenario's).
        fallback_network: π_net (default: the scenario's).

    Raises:
        ValueError: an unknown ``fallback``, or a scenario without the capability that a default needs.
    """
    if fallback not in FALLBACKS:
        raise ValueError(f"fallback must be one of {FALLBACKS}, got {fallback!r}")
    value, network = _networks(scenario, physical, value, fallback_network, need_value=(fallback == "exact"),
                               need_network=True)
    if fallback == "network":
        return network
    if bound is None:
        bound = scenario.full_bound() if physical else scenario.inferred_bound()
    return MaxMinFallback(scenario, value, bound, network)


def make_filter(scenario, name: str, *, level: float = 0.0, physical: bool = False, fallback: str = "exact",
                value=None, fallback_network=None, bound=None, **options) -> SafetyFilter:
    """The shipped BeliefSF (or, with ``physical=True``, the physical baseline) as a ``name`` filter.

    Works for any scenario given its networks: ``value`` and ``fallback_network`` default to the
    scenario's own (which then must provide them: a ValueError names the missing capability).

    Args:
        scenario: a scenario; with networks of its own (``value``, ``fallback``, or ``physical_value``,
            ``physical_fallback``), or any scenario given ``value`` and ``fallback_network``.
        name: "switch", "qp" or "gameplay".
        level: δ.
        physical: use the physical-space baseline networks and the full opponent box D.
        fallback: π^shield: "exact" (default; the max–min over the scenario's ego candidates E(z) with the
            fallback network's action as one more candidate, against the filter's bound) or "network"
            (the fallback network alone).
        value: V (default: ``scenario.value``, or ``scenario.physical_value`` with ``physical=True``).
        fallback_network: π_net (default: ``scenario.fallback`` / ``scenario.physical_fallback``).
        bound: the opponent set (default: Û(z) at the scenario's thresholds, or D with ``physical=True``).
        **options: keyword arguments of the filter's constructor, e.g. ``refine_steps`` (switch, QP),
            ``relinearisations`` and ``float64_linearisation`` (QP), ``online=False``, ``settings=`` (gameplay).
    """
    if name not in FILTER_NAMES:
        raise ValueError(f"filter name must be one of {FILTER_NAMES}, got {name!r}")
    value, network = _networks(scenario, physical, value, fallback_network, need_value=True, need_network=True)
    if bound is None:
        bound = scenario.full_bound() if physical else scenario.inferred_bound()
    shield = make_fallback(scenario, physical=physical, fallback=fallback, bound=bound, value=value,
                           fallback_network=network)
    if name == "switch":
        return SwitchFilter(scenario, value, shield, level=level, bound=bound, **options)
    if name == "qp":
        return QPFilter(scenario, value, shield, level=level, bound=bound, **options)
    return GameplayFilter(scenario, value, shield, level=level, bound=bound, **options)
