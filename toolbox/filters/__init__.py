"""Safety filters: the protocol, the switch filter, the QP projection filter, and verified deployment."""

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
           "solve_projection_cvxpy", "solve_projection_exact", "solve_projection_osqp"]

Switch = SwitchFilter
QP = QPFilter
Verified = VerifiedFilter


def make_filter(scenario, name: str, *, level: float = 0.0, physical: bool = False, **options) -> SafetyFilter:
    """The shipped BeliefSF (or, with ``physical=True``, the physical baseline) as a ``name`` filter.

    Args:
        scenario: a scenario with shipped networks (``value``, ``fallback``, ``physical_value``, …).
        name: "switch" or "qp".
        level: δ.
        physical: use the physical-space baseline networks and the full opponent box D.
        **options: keyword arguments of the filter's constructor, e.g. ``refine_steps`` (both),
            ``relinearisations`` and ``float64_linearisation`` (QP).
    """
    value = scenario.physical_value if physical else scenario.value
    fallback = scenario.physical_fallback if physical else scenario.fallback
    bound = scenario.full_bound() if physical else scenario.inferred_bound()
    if name == "switch":
        return SwitchFilter(scenario, value, fallback, level=level, bound=bound, **options)
    if name == "qp":
        from toolbox.filters.qp import QPFilter

        return QPFilter(scenario, value, fallback, level=level, bound=bound, **options)
    raise ValueError(f"filter name must be 'switch' or 'qp', got {name!r}")
