"""Sign errors of a value against the truth: where V says safe and the game is lost, and the reverse.

With the true value V* (an exact oracle, :mod:`toolbox.synthesis.oracle`, or a closed form):

* **optimistic**: V(z) ≥ δ and V*(z) < 0 — the filter would let the ego into a lost state (a safety defect);
* **pessimistic**: V(z) < δ and V*(z) ≥ 0 — the filter would override where it need not (permissiveness).

The band is measured in units of the margin g (:func:`unshaped` undoes the shaped margin's offset of −1 on the
failure side), so that it holds the states on both sides of the boundary.

Measured on P_0 and on a band around the boundary {|V*| < width} (:func:`band_states`), where the two kinds of
error concentrate. States whose true value is less than ``tolerance`` from 0 (e.g. within the oracle's edge or
interpolation error) are counted as undecided and left out of both rates.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np
import torch

__all__ = ["SignErrors", "sign_errors", "band_states", "unshaped"]


@dataclass(frozen=True)
class SignErrors:
    """The sign errors of V on a set of states.

    Attributes:
        states: states considered (after the band, if any).
        decided: of them, those with |V*| ≥ tolerance (the denominator of the rates).
        optimistic: decided states with V ≥ level and V* < 0.
        pessimistic: decided states with V < level and V* ≥ 0.
        level: δ, the threshold V is read at.
        band: the band width |unshaped(V*)| < band the states were restricted to, or None.
    """

    states: int
    decided: int
    optimistic: int
    pessimistic: int
    level: float = 0.0
    band: float | None = None

    @property
    def optimistic_rate(self) -> float:
        """optimistic / decided (NaN without a decided state)."""
        return self.optimistic / self.decided if self.decided else math.nan

    @property
    def pessimistic_rate(self) -> float:
        """pessimistic / decided (NaN without a decided state)."""
        return self.pessimistic / self.decided if self.decided else math.nan

    def as_dict(self) -> dict:
        """The fields and both rates, for JSON."""
        return {**asdict(self), "optimistic_rate": self.optimistic_rate, "pessimistic_rate": self.pessimistic_rate}

    def __str__(self) -> str:
        where = f"|V*| < {self.band:g}" if self.band is not None else "all"
        return (f"{where}: optimistic {100 * self.optimistic_rate:.2f} % ({self.optimistic}/{self.decided}), "
                f"pessimistic {100 * self.pessimistic_rate:.2f} % ({self.pessimistic}/{self.decided}), "
                f"{self.states - self.decided} undecided")


def unshaped(values: torch.Tensor) -> torch.Tensor:
    """The inverse of the shaped margin g_s (:func:`~toolbox.synthesis.value_iteration.shaped_margin`) on its
    range: v ≥ 0 stays, v ∈ [−2, −1) becomes v + 1 ∈ [−1, 0). At γ = 1 the oracle's V* is a g_s, whose negative
    values lie below −1; its distance to the boundary in metres of margin is ``unshaped(V*)``."""
    return torch.where(values >= 0, values, values + 1.0)


def _values(source, states: torch.Tensor, name: str) -> torch.Tensor:
    if isinstance(source, torch.Tensor):
        out = source
    elif callable(source):
        with torch.no_grad():
            out = source(states)
    else:
        raise ValueError(f"{name} must be a callable on states or a tensor of values, got {type(source).__name__}")
    out = torch.as_tensor(out).detach().to(torch.float64).cpu().reshape(-1)
    if out.shape != (states.shape[0],):
        raise ValueError(f"{name} must give one value per state ({states.shape[0]}), got shape {tuple(out.shape)}")
    if bool(torch.isnan(out).any()):
        raise ValueError(f"{name} is NaN at {int(torch.isnan(out).sum())} states")
    return out


def sign_errors(value, oracle, states: torch.Tensor, *, level: float = 0.0, band: float | None = None,
                tolerance: float | torch.Tensor = 0.0) -> SignErrors:
    """Count V's sign errors against the true value V* on ``states``.

    Args:
        value: V, a callable (B, n) -> (B,) (a network, a closed form, an oracle) or a (B,) tensor of values.
        oracle: V*, the same kinds (e.g. an :class:`~toolbox.synthesis.oracle.OracleValue`).
        states: (B, n) states.
        level: δ: V says safe where V ≥ δ (the filter's Ω_δ); V* is always read at 0.
        band: keep only the states with |unshaped(V*)| < band (the boundary band, in units of the margin g: the
            shaped margin's negative values lie below −1, see :func:`unshaped`), or None for all of them.
        tolerance: states with |V*| < tolerance are undecided (a float, or a (B,) tensor such as an oracle's
            :meth:`~toolbox.synthesis.oracle.OracleValue.edge_error_bound`).

    Returns:
        The :class:`SignErrors`.

    Raises:
        ValueError: states that are not (B, n), values of the wrong shape or NaN, a bad level, band or tolerance.
    """
    if not isinstance(states, torch.Tensor) or states.ndim != 2:
        raise ValueError(f"states must be a (B, n) tensor, got {getattr(states, 'shape', type(states).__name__)}")
    if isinstance(level, bool) or not isinstance(level, (int, float)) or not math.isfinite(level):
        raise ValueError(f"level must be a finite number, got {level!r}")
    if band is not None and not (isinstance(band, (int, float)) and band > 0 and math.isfinite(band)):
        raise ValueError(f"band must be positive and finite or None, got {band!r}")
    v = _values(value, states, "value")
    truth = _values(oracle, states, "oracle")
    tol = torch.as_tensor(tolerance, dtype=torch.float64).cpu()
    if tol.ndim not in (0, 1) or (tol.ndim == 1 and tol.shape != (states.shape[0],)) or bool((tol < 0).any()) \
            or bool(torch.isnan(tol).any()):
        raise ValueError(f"tolerance must be a non-negative float or a ({states.shape[0]},) tensor")
    keep = torch.ones_like(truth, dtype=torch.bool) if band is None else unshaped(truth).abs() < band
    decided = keep & ~(truth.abs() < tol)
    safe_says = v >= level
    return SignErrors(states=int(keep.sum()), decided=int(decided.sum()),
                      optimistic=int((decided & safe_says & (truth < 0)).sum()),
                      pessimistic=int((decided & ~safe_says & (truth >= 0)).sum()),
                      level=float(level), band=None if band is None else float(band))


def band_states(oracle: Callable[[torch.Tensor], torch.Tensor],
                draw: Callable[[int, np.random.Generator], torch.Tensor], n: int, width: float,
                rng: np.random.Generator, *, max_draws: int = 1_000_000) -> torch.Tensor:
    """n states with |unshaped(V*)| < ``width``, by rejection from ``draw(m, rng)`` (e.g. a scenario's
    ``draw_training_states`` or P_0's states).

    Raises:
        ValueError: bad n or width, or fewer than n band states in ``max_draws`` draws.
    """
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"n must be a positive integer, got {n!r}")
    if not (width > 0 and math.isfinite(width)):
        raise ValueError(f"width must be positive and finite, got {width!r}")
    kept: list[torch.Tensor] = []
    have = drawn = 0
    block = max(4 * n, 1024)
    while have < n:
        if drawn >= max_draws:
            raise ValueError(f"only {have} of {n} states with |V*| < {width:g} in {drawn} draws; widen the band "
                             "or the sampler")
        z = draw(block, rng)
        drawn += block
        with torch.no_grad():
            near = unshaped(torch.as_tensor(oracle(z)).reshape(-1)).abs() < width
        kept.append(z[near.to(z.device)])
        have += int(near.sum())
    return torch.cat(kept)[:n]
