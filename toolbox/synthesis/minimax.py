"""The max–min over finite control candidates in the Isaacs equation (paper eq. 4), and the shaped margin.

The batched max–min kernel lives in :mod:`toolbox.filters.maxmin` (the exact fallback uses it too);
it is re-exported here for value iteration.
"""

from __future__ import annotations

import torch

from toolbox.filters.maxmin import MinimaxGrid, minimax_grid

__all__ = ["MinimaxGrid", "minimax_grid", "shaped_margin"]


def shaped_margin(g: torch.Tensor) -> torch.Tensor:
    """g_s: capped at 1 on the safe side, offset into [−2, −1) on the failure side.

    The offset lets a discounted value at γ ≈ 0.99 see a shallow failure a few steps ahead.
    """
    return torch.where(g >= 0, g.clamp(max=1.0), -1.0 + g.clamp(min=-1.0))
