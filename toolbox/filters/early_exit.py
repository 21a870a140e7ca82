"""Certified early exit for the switch filter: keep π_task without enumerating Û(z) when a lower bound
of V over the whole successor box already clears δ.

For a state z and the task action u, every candidate u_o^k of the bound lies in the bounding box of the
valid candidates (:meth:`~toolbox.scenarios.base.OpponentBound.bounding_box`; for Û(z), the box of the
plausible type boxes). The successors F(z, u, u_o) for u_o in that box lie in a box of states
(:meth:`~toolbox.scenarios.base.InteractionScenario.successor_box`: the ego part is the point
F_ego(z, u), the opponent part the interval twin of its step, the belief part a bound of Bayes' rule).
The features' interval twin and V's MLP bounds (:mod:`toolbox.networks.bounds`: IBP, refined by
CROWN-style linear bounds on a ReLU MLP where IBP does not decide) bound V over that box below by
``lower``. If ``lower >= δ + margin``, then min_k V(F(z, u, u_o^k)) ≥ δ: the full check keeps u too,
so the early exit decides exactly as the enumeration. The other states are enumerated.

``margin`` absorbs floating-point rounding between the interval program and the point program (both run
in the scenario's dtype): a bound is exact in real arithmetic, the enumerated values carry rounding. It
is relative to the scale of V, ``margin = rtol · (1 + |δ|)``; see :data:`DEFAULT_RTOL`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch

from toolbox.networks.bounds import network_interval, supports_interval
from toolbox.scenarios.base import InteractionScenario, OpponentBound

__all__ = ["DEFAULT_RTOL", "MIN_ROWS", "EarlyExitCheck", "successor_value_lower_bound", "early_exit_rows",
           "supports_early_exit", "worst_value_with_early_exit"]

DEFAULT_RTOL = 1e-4
"""Margin of the early exit relative to 1 + |δ|. On degenerate boxes of the shipped V (float32) the bound
exceeds the point value by at most 4e-6 (``benchmarks/bench_early_exit.py``), 28× below the margin at δ = 0.1."""

MIN_ROWS = 1500
"""The switch filter bounds a batch only from this many rows on. The bound's interval programs cost about 25 ms
a call whatever the batch (thousands of small tensor operations), then about 24 µs a row; enumerating a row costs
about 70 µs (one V per candidate). Along the shipped narrow regimes' rollouts the early exit broke even at about
1000 rows with 72 % of the rows certified (typed opponent model) and at about 1500 rows with 61 % (free), and lost
below (``benchmarks/bench_fast_paths.py``). The
decisions do not depend on it: a certified row is one the enumeration keeps."""


def supports_early_exit(scenario: InteractionScenario, value) -> bool:
    """Whether the early exit can bound ``value``: a feature network whose features have an interval
    twin, on a scenario with :meth:`~toolbox.scenarios.base.InteractionScenario.successor_box` whose
    system bounds its belief step (``belief_step_bounds``; a system without it, e.g. a sensed system with
    a Kalman belief, is enumerated on every row)."""
    system = getattr(scenario, "system", None)
    return (supports_interval(value) and callable(getattr(scenario, "successor_box", None))
            and callable(getattr(system, "belief_step_bounds", None)))


def successor_value_lower_bound(scenario: InteractionScenario, value, bound: OpponentBound, states: torch.Tensor,
                                ego_actions: torch.Tensor, *, method: str = "crown",
                                refine_below: float | None = None) -> torch.Tensor:
    """(B,) lower bound of V(F(z, u_e, u_o)) over the bounding box of the bound's valid candidates; NaN
    where there is none (no valid candidate, or a NaN anywhere in the box).

    Args:
        scenario: the system.
        value: V, a feature network with interval bounds.
        bound: the opponent set (its :meth:`~toolbox.scenarios.base.OpponentBound.bounding_box`).
        states: (B, n).
        ego_actions: (B, m_e).
        method: the MLP bound, "crown" (linear relaxation; ReLU networks) or "ibp".
        refine_below: with "crown", run the linear bounds only where IBP's lower bound is below this.
    """
    low, high, any_valid = bound.bounding_box(states)
    s_lo, s_hi = scenario.successor_box(states, ego_actions, low, high)
    lower, _ = network_interval(value, s_lo, s_hi, method=method, lower_only=True, refine_below=refine_below)
    return torch.where(any_valid, lower, torch.full_like(lower, float("nan")))


def _is_relu_mlp(value) -> bool:
    layers = getattr(getattr(value, "body", None), "layers", None)
    return isinstance(layers, torch.nn.Sequential) and all(
        isinstance(m, (torch.nn.Linear, torch.nn.ReLU)) for m in layers)


@dataclass(frozen=True)
class EarlyExitCheck:
    """What one early-exit pass decided.

    Attributes:
        worst: (B,) the value the decision used: the certified lower bound where ``certified``, else the
            enumerated min over the candidates (NaN if any V is NaN).
        certified: (B,) bool, the states kept by the bound alone, without enumeration.
        lower_bound: (B,) the lower bound of V over each successor box (NaN: no bound).
    """

    worst: torch.Tensor
    certified: torch.Tensor
    lower_bound: torch.Tensor

    @property
    def fraction_certified(self) -> float:
        return float(self.certified.float().mean()) if self.certified.numel() else 0.0


def worst_value_with_early_exit(
    scenario: InteractionScenario,
    value,
    bound: OpponentBound,
    states: torch.Tensor,
    ego_actions: torch.Tensor,
    level: float,
    *,
    enumerate_worst: Callable[..., torch.Tensor],
    rtol: float = DEFAULT_RTOL,
    method: str | None = None,
) -> EarlyExitCheck:
    """The switch filter's check with the certified early exit.

    Args:
        scenario: the system.
        value: V, a feature network with interval bounds (see :func:`supports_early_exit`).
        bound: the opponent set; its candidates define the box.
        states: (B, n).
        ego_actions: (B, m_e), the actions to check (the task actions).
        level: δ.
        enumerate_worst: ``(scenario, value, bound, states, ego_actions) -> (B,)``, the full check run
            on the states the bound does not decide (``worst_successor_value``).
        rtol: the margin relative to 1 + |δ|.
        method: the MLP bound, "crown" or "ibp"; by default "crown" for a ReLU MLP, else "ibp".

    Returns:
        The per-state worst value and which states exited early. ``worst >= level`` decides exactly as
        the full enumeration on every state.
    """
    certified, lower = early_exit_rows(scenario, value, bound, states, ego_actions, level, rtol=rtol, method=method)
    worst = lower.clone()
    rest = (~certified).nonzero(as_tuple=True)[0]
    if rest.numel():
        worst[rest] = enumerate_worst(scenario, value, bound, states[rest], ego_actions[rest]).to(worst.dtype)
    return EarlyExitCheck(worst=worst, certified=certified, lower_bound=lower)


def early_exit_rows(scenario: InteractionScenario, value, bound: OpponentBound, states: torch.Tensor,
                    ego_actions: torch.Tensor, level: float, *, rtol: float = DEFAULT_RTOL,
                    method: str | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """The rows the early exit decides: (certified (B,) bool, lower bound (B,)).

    A row is certified where the lower bound of V over its successor box is ≥ δ + rtol · (1 + |δ|); the
    full check keeps its action too. Arguments as :func:`worst_value_with_early_exit`.
    """
    if not (rtol >= 0):
        raise ValueError(f"rtol must be >= 0, got {rtol!r}")
    if method is None:
        method = "crown" if _is_relu_mlp(value) else "ibp"
    threshold = level + rtol * (1.0 + abs(level))
    lower = successor_value_lower_bound(scenario, value, bound, states, ego_actions, method=method,
                                        refine_below=threshold)
    return lower >= threshold, lower  # False where NaN
