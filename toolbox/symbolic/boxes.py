"""The vertices of a box, in one order, for torch tensors and CasADi expressions alike.

The finite candidate sets of the max–min (an inferred bound's type boxes, the full box D) are the
2^m vertices of each box followed by its centre, the vertices in ``itertools.product`` order over
(low, high) per coordinate. Every such set in the toolbox is built here.
"""

from __future__ import annotations

import itertools

import torch

__all__ = ["box_corners", "box_vertices_and_centre", "box_vertices_and_centre_sx"]


def box_corners(m: int) -> tuple[tuple[bool, ...], ...]:
    """The 2^m corner patterns: entry j is True where the vertex takes the high side of coordinate j."""
    if isinstance(m, bool) or not isinstance(m, int) or m < 0:
        raise ValueError(f"m must be a non-negative integer, got {m!r}")
    return tuple(itertools.product((False, True), repeat=m))


def box_vertices_and_centre(low: torch.Tensor, high: torch.Tensor) -> torch.Tensor:
    """(…, 2^m + 1, m): the vertices of each box [low, high] (in :func:`box_corners` order) and its centre."""
    m = low.shape[-1]
    corners = [torch.where(torch.tensor(c, dtype=torch.bool, device=low.device), high, low) for c in box_corners(m)]
    return torch.stack(corners + [0.5 * (low + high)], dim=-2)


def box_vertices_and_centre_sx(low, high, m: int) -> list:
    """The same points of one symbolic box (CasADi SX rows 1 × m: ``low``, ``high``) as 1 × m row vectors."""
    import casadi as ca

    out = [ca.horzcat(*[high[j] if c[j] else low[j] for j in range(m)]) for c in box_corners(m)]
    out.append(0.5 * (low + high))
    return out
