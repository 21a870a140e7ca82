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


def make_fallback(scenario, *, physical: bool = False, fallback: str = "exact", bound=None):
    """π^shield of the shipped BeliefSF (or, with ``physical=True``, of the physical baseline).

    Args:
        scenario: a scenario with shipped networks.
        physical: the physical baseline's V, network and full opponent box D.
        fallback: "exact" (the max–min over E(z) plus the network's action, :class:`MaxMinFallback`) or
            "network" (the shipped fallback network alone).
        bound: the opponent set of the max–min (default: Û(z), or D with ``physical=True``).
    """
    if fallback not in FALLBACKS:
        raise ValueError(f"fallback must be one of {FALLBACKS}, got {fallback!r}")
    network = scenario.physical_fallback if physical else scenario.fallback
    if fallback == "network":
        return network
    value = scenario.physical_value if physical else scenario.value
    if bound is None:
        bound = scenario.full_bound() if physical else scenario.inferred_bound()
    return MaxMinFallback(scenario, value, bound, network)


def make_filter(scenario, name: str, *, level: float = 0.0, physical: bool = False, fallback: str = "exact",
                **options) -> SafetyFilter:
    """The shipped BeliefSF (or, with ``physical=True``, the physical baseline) as a ``name`` filter.

    Args:
        scenario: a scenario with shipped networks (``value``, ``fallback``, ``physical_value``, …).
        name: "switch", "qp" or "gameplay".
        level: δ.
        physical: use the physical-space baseline networks and the full opponent box D.
        fallback: π^shield: "exact" (default; the max–min over the scenario's ego candidates E(z) with the
            fallback network's action as one more candidate, against the filter's bound) or "network"
            (the fallback network alone).
        **options: keyword arguments of the filter's constructor, e.g. ``refine_steps`` (switch, QP),
            ``relinearisations`` and ``float64_linearisation`` (QP), ``online=False``, ``settings=`` (gameplay).
    """
    if name not in FILTER_NAMES:
        raise ValueError(f"filter name must be one of {FILTER_NAMES}, got {name!r}")
    value = scenario.physical_value if physical else scenario.value
    bound = scenario.full_bound() if physical else scenario.inferred_bound()
    shield = make_fallback(scenario, physical=physical, fallback=fallback, bound=bound)
    if name == "switch":
        return SwitchFilter(scenario, value, shield, level=level, bound=bound, **options)
    if name == "qp":
        return QPFilter(scenario, value, shield, level=level, bound=bound, **options)
    return GameplayFilter(scenario, value, shield, level=level, bound=bound, **options)
