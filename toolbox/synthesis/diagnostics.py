"""Measurable optimism of a learned V where no oracle exists (issue 21): two checks any V must pass.

* **V ≤ g_s.** The value of the game is at most the shaped margin now, so V(z) > g_s(z) + ``tolerance`` is an
  over-estimate, whatever the game.
* **Bellman consistency.** V(z) ≥ 0 while its own undiscounted one-step target
  min{g_s(z), max_{u_e ∈ E(z)} min_{u_o ∈ Û(z)} V(F(z, u_e, u_o))} is < 0: V claims z safe although every ego
  candidate leads, against some candidate opponent, to a state V itself calls unsafe.

Both are measured on states the caller draws (P_0 and the training box, e.g.), each also restricted to the band
|V| < ``band`` × ``margin_cap`` around the boundary, where the filter's decisions are made.

    from toolbox.synthesis.diagnostics import value_diagnostics
    print(value_diagnostics(scenario, scenario.value, states).to_dict())
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch

from toolbox.filters.maxmin import ego_candidates, minimax_grid

__all__ = ["ValueDiagnostics", "value_diagnostics"]


@dataclass(frozen=True)
class ValueDiagnostics:
    """The two optimism rates of a V on a set of states.

    Attributes:
        states: states measured.
        above_margin: fraction of the states with g ≥ 0 where V > g_s + ``tolerance``.
        above_margin_max: the largest V − g_s there (0 if none).
        inconsistent: fraction of all states with V ≥ 0 and a one-step target < 0.
        band_states: states with |V| < ``band`` × ``margin_cap``.
        inconsistent_in_band: the same fraction among the band's states (NaN if the band is empty).
        tolerance: the tolerance of ``above_margin``.
        band: the band, as a fraction of ``margin_cap``.
    """

    states: int
    above_margin: float
    above_margin_max: float
    inconsistent: float
    band_states: int
    inconsistent_in_band: float
    tolerance: float
    band: float

    def to_dict(self) -> dict:
        """The fields as a JSON-able dict."""
        return asdict(self)


def _check_states(scenario, states: torch.Tensor) -> torch.Tensor:
    if not isinstance(states, torch.Tensor) or states.ndim != 2 or states.shape[1] != scenario.state_dim:
        shape = tuple(states.shape) if isinstance(states, torch.Tensor) else type(states).__name__
        raise ValueError(f"states must be a (B, {scenario.state_dim}) tensor, got {shape}")
    if states.shape[0] == 0:
        raise ValueError("states must hold at least one state")
    if not torch.isfinite(states).all():
        raise ValueError("states must be finite")
    return states.to(scenario.dtype)


@torch.no_grad()
def value_diagnostics(scenario, value, states: torch.Tensor, *, bound=None, tolerance: float = 0.02,
                      band: float = 0.25, margin_cap: float = 1.0, chunk_rows: int = 32768) -> ValueDiagnostics:
    """The rates of V > g_s + ``tolerance`` and of Bellman-inconsistent states (see the module docstring).

    Args:
        scenario: the system (its ``margin``, E(z), F and bound).
        value: V, (B, n) states -> (B,).
        states: (B, n) the states measured.
        bound: the opponent bound of the target; default the scenario's inferred bound Û(z).
        tolerance: the slack of V ≤ g_s (≥ 0).
        band: the boundary band |V| < ``band`` × ``margin_cap`` (> 0).
        margin_cap: c of the shaped margin g_s (the value's training setting).
        chunk_rows: at most this many network rows per V call.

    Returns:
        The :class:`ValueDiagnostics`.

    Raises:
        ValueError: states of the wrong shape or not finite, a negative tolerance or a band that is not
            positive, or V NaN at a measured state or successor (a NaN is never counted as consistent).
    """
    from toolbox.synthesis.value_iteration import shaped_margin

    states = _check_states(scenario, states)
    if not (math.isfinite(tolerance) and tolerance >= 0):
        raise ValueError(f"tolerance must be finite and ≥ 0, got {tolerance}")
    if not (math.isfinite(band) and band > 0):
        raise ValueError(f"band must be positive and finite, got {band}")
    bound = scenario.inferred_bound() if bound is None else bound
    v = value(states).to(states.dtype)
    g = scenario.margin(states, check=False)
    g_s = shaped_margin(g, margin_cap)
    maxmin = minimax_grid(scenario, value, bound, states, ego_candidates(scenario, states),
                          chunk_rows=chunk_rows).maxmin.to(states.dtype)
    if torch.isnan(v).any() or torch.isnan(maxmin).any():
        raise ValueError("V is NaN at a measured state or at one of its successors")
    target = torch.minimum(g_s, maxmin)
    safe = g >= 0
    excess = (v - g_s)[safe]
    above = excess > tolerance
    bad = (v >= 0) & (target < 0)
    in_band = v.abs() < band * margin_cap
    n_band = int(in_band.sum())
    return ValueDiagnostics(
        states=int(states.shape[0]),
        above_margin=float(above.float().mean()) if safe.any() else float("nan"),
        above_margin_max=float(excess.max().clamp(min=0.0)) if safe.any() else 0.0,
        inconsistent=float(bad.float().mean()),
        band_states=n_band,
        inconsistent_in_band=float(bad[in_band].float().mean()) if n_band else float("nan"),
        tolerance=float(tolerance), band=float(band))
