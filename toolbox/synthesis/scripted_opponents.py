"""Which of the league's scripted opponents synthesis plays on a scenario: a rule on the scenario's layout.

Lead pursuit (:class:`~toolbox.rollout.league.LeadPursuit`) reads the ego as (x, y, v, ψ, …) and the opponent
as a planar position; it plays only where the layout says so (:func:`lead_pursuit_applies`), never because a
scenario happens to be the running example. The constant plans need nothing but the opponent's box.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from toolbox.rollout.league import ConstantPlan, LeadPursuit, default_constant_coordinates

__all__ = ["LEAD_PURSUIT_MODES", "lead_pursuit_applies", "use_lead_pursuit", "scripted_opponents"]

LEAD_PURSUIT_MODES = ("auto", "always", "never")
"""Whether the league's lead pursuit is used: where the layout supports it (:func:`lead_pursuit_applies`),
always (an error where the layout does not), or never."""


def lead_pursuit_applies(scenario) -> bool:
    """Whether the league's :class:`~toolbox.rollout.league.LeadPursuit` can play ``scenario``: its layout (any
    mapping, e.g. the declared :class:`~toolbox.scenarios.declaration.StateLayout`) names an ``"ego"`` part of
    at least 4 entries (x, y, v, ψ, …) and a ``"human"`` part of 2 (x_H, y_H), and the opponent control is 2-D
    (a planar velocity). Lead pursuit reads exactly those entries."""
    layout = getattr(scenario, "layout", None)
    if not isinstance(layout, Mapping) or "ego" not in layout or "human" not in layout:
        return False
    ego, human = layout["ego"], layout["human"]
    if not (isinstance(ego, slice) and isinstance(human, slice)):
        return False
    return (len(range(scenario.state_dim)[ego]) >= 4 and len(range(scenario.state_dim)[human]) == 2
            and int(scenario.opponent_control_dim) == 2)


def use_lead_pursuit(scenario, mode: str) -> bool:
    """Whether lead pursuit plays, by ``mode`` (:data:`LEAD_PURSUIT_MODES`).

    Raises:
        ValueError: ``mode == "always"`` where :func:`lead_pursuit_applies` is false, or an unknown mode.
    """
    if mode not in LEAD_PURSUIT_MODES:
        raise ValueError(f"lead_pursuit must be one of {LEAD_PURSUIT_MODES}, got {mode!r}")
    applies = lead_pursuit_applies(scenario)
    if mode == "always" and not applies:
        raise ValueError(f"lead_pursuit='always', but scenario {getattr(scenario, 'name', '?')!r} has no layout "
                         "with an 'ego' part (x, y, v, ψ, …) and a 'human' part (x, y) and a 2-D opponent control")
    return applies if mode == "auto" else mode == "always"


def scripted_opponents(scenario, lead_pursuit: str = "auto") -> list:
    """The league's scripted state-feedback members that need no filter, for value iteration's collected data:
    lead pursuit (where ``lead_pursuit`` lets it play, :func:`use_lead_pursuit`) and the constant plans at
    the box-relative points {0, ½, 1}^m of A*(x).

    Raises:
        ValueError: ``lead_pursuit="always"`` where the layout does not support it, or an unknown mode.
    """
    members: list[Any] = []
    if use_lead_pursuit(scenario, lead_pursuit):
        members.append(LeadPursuit(scenario))
    members += [ConstantPlan(scenario, r) for r in default_constant_coordinates(scenario.opponent_control_dim)]
    return members
