"""Input checks shared by every batched entry point: shapes, finiteness, simplex beliefs."""

from __future__ import annotations

import torch

__all__ = ["check_batch", "check_beliefs", "BELIEF_TOLERANCE"]

BELIEF_TOLERANCE = 1e-4
"""Beliefs on the simplex: every probability ≥ −tolerance and each family's sum within tolerance of 1."""


def check_batch(name: str, value: torch.Tensor, last_dim: int, *, finite: bool = True) -> torch.Tensor:
    """Raise ValueError naming ``name`` unless ``value`` is a tensor of shape (..., last_dim), all finite."""
    if not isinstance(value, torch.Tensor):
        raise ValueError(f"{name} must be a torch.Tensor of shape (batch, {last_dim}), got {type(value).__name__}")
    if value.ndim < 1 or value.shape[-1] != last_dim:
        raise ValueError(f"{name} must have shape (batch, {last_dim}), got {tuple(value.shape)}")
    if not value.is_floating_point():
        raise ValueError(f"{name} must be a floating-point tensor, got {value.dtype}")
    if finite and not bool(torch.isfinite(value).all()):
        bad = (~torch.isfinite(value)).any(dim=-1).nonzero()
        raise ValueError(f"{name} contains NaN or inf (first bad row {bad[0].tolist()})")
    return value


def check_beliefs(name: str, beliefs: torch.Tensor, slices: list[slice], *, tolerance: float = BELIEF_TOLERANCE
                  ) -> None:
    """Raise ValueError naming ``name`` unless each family's belief is nonnegative and sums to 1.

    Args:
        name: the argument's name, for the message.
        beliefs: (..., d) tensor holding the families at ``slices`` of its last axis.
        slices: where each family sits in the last axis.
        tolerance: the rounding allowed: probabilities ≥ −tolerance, |sum − 1| ≤ tolerance.
    """
    for k, s in enumerate(slices):
        family = beliefs[..., s]
        if bool((family < -tolerance).any()):
            raise ValueError(f"{name}: belief family {k} has negative probabilities (must be >= 0 within {tolerance:g})")
        sums = family.sum(dim=-1)
        if bool(((sums - 1.0).abs() > tolerance).any()):
            worst = float((sums - 1.0).abs().max())
            raise ValueError(f"{name}: belief family {k} must sum to 1 within {tolerance:g} (worst deviation {worst:.3g})")
