"""Split a feature map φ(z) by what its entries read: the ego block of z, or only the rest of it.

Value iteration evaluates V on F(z, u_e^i, u_o^k) for every pair (i, k). The ego part of the
successor depends on u_e only and the opponent/belief part on u_o only (see
:func:`toolbox.filters.maxmin.minimax_grid`), so every entry of φ that does not read the ego block
(the beliefs, the plausibility indicators, the box of Û(z), the scaled human position) is the same
for all I ego candidates of a pair row. :func:`separate` finds those entries by CasADi's structural
dependency analysis (``ca.depends_on``), so nothing about the scenario is written twice: the K
opponent-only features are computed once per opponent candidate, and only the entries that mix both
blocks once per pair.

The two parts are exact sub-expressions of φ; reassembled (:meth:`SeparableFeatures.assemble`) they
give φ(z) entry for entry up to the rounding of elementwise kernels.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import torch

from toolbox.symbolic.adapters import first_output
from toolbox.symbolic.lowering import TorchFunction, lower

__all__ = ["SeparatedFunction", "SeparableFeatures", "separate"]


@dataclass(frozen=True)
class SeparatedFunction:
    """φ(z) = assemble(pair(z), opponent(z[ego_dim:])), symbolically.

    Attributes:
        pair: the entries of φ that read z[:ego_dim]: a Function of the whole z.
        opponent: the entries that read only z[ego_dim:]: a Function of that tail.
        pair_index: their positions in φ's output.
        opponent_index: the positions of the opponent-only entries.
        ego_dim: the length of the ego block.
    """

    pair: ca.Function
    opponent: ca.Function
    pair_index: tuple[int, ...]
    opponent_index: tuple[int, ...]
    ego_dim: int


def separate(function: ca.Function, ego_dim: int) -> SeparatedFunction:
    """Split the single (column) output of ``function`` by whether each entry reads z[:ego_dim].

    Args:
        function: φ with one input z of length n and one column output.
        ego_dim: the length of the ego block at the start of z, 0 < ego_dim < n.

    Raises:
        ValueError: if ``function`` does not have one vector input and one vector output, or ego_dim
            is out of range.
    """
    if not isinstance(function, ca.Function):
        raise ValueError(f"function must be a casadi.Function, got {type(function).__name__}")
    if function.n_in() != 1 or function.n_out() != 1 or function.size2_in(0) != 1 or function.size2_out(0) != 1:
        raise ValueError(f"function must map one column vector to one column vector, got {function}")
    n = function.size1_in(0)
    if isinstance(ego_dim, bool) or not isinstance(ego_dim, int) or not 0 < ego_dim < n:
        raise ValueError(f"ego_dim must be an integer in (0, {n}), got {ego_dim!r}")
    ego = ca.SX.sym("z_ego", ego_dim)
    rest = ca.SX.sym("z_rest", n - ego_dim)
    out = function(ca.vertcat(ego, rest))
    out = out if isinstance(out, ca.SX) else ca.SX(out)
    entries = [out[i] for i in range(out.numel())]
    pair_index = tuple(i for i, e in enumerate(entries) if ca.depends_on(e, ego))
    opponent_index = tuple(i for i in range(len(entries)) if i not in set(pair_index))
    name = function.name()
    pair = ca.Function(f"{name}_pair", [ca.vertcat(ego, rest)], [ca.vertcat(*[entries[i] for i in pair_index])],
                       ["z"], ["features"])
    opponent = ca.Function(f"{name}_opponent", [rest], [ca.vertcat(*[entries[i] for i in opponent_index])],
                           ["z_rest"], ["features"])
    return SeparatedFunction(pair=pair, opponent=opponent, pair_index=pair_index, opponent_index=opponent_index,
                             ego_dim=ego_dim)


class SeparableFeatures:
    """The lowered parts of a :class:`SeparatedFunction`, batched in torch.

    ``assemble(pair(z), opponent(z[..., ego_dim:]))`` equals φ(z). The opponent part may be computed
    on fewer rows and broadcast (e.g. (P, 1, d_o) against (P, I, d_p)).
    """

    def __init__(self, separated: SeparatedFunction) -> None:
        self.separated = separated
        self.ego_dim = separated.ego_dim
        self._pair: TorchFunction = lower(separated.pair)
        self._opponent: TorchFunction = lower(separated.opponent)
        order = list(separated.pair_index) + list(separated.opponent_index)
        #: φ's indices in the order [pair part, opponent part]: ``cat([pair, opponent])`` is ``φ[..., order]``
        self.order = torch.as_tensor(order, dtype=torch.long)
        self._inverse = torch.as_tensor([order.index(i) for i in range(len(order))], dtype=torch.long)

    @property
    def pair_dim(self) -> int:
        return len(self.separated.pair_index)

    @property
    def opponent_dim(self) -> int:
        return len(self.separated.opponent_index)

    def pair(self, states: torch.Tensor) -> torch.Tensor:
        """(…, n) -> (…, d_p): the entries that read the ego block."""
        return first_output(self._pair(states))

    def opponent(self, rest: torch.Tensor) -> torch.Tensor:
        """(…, n − ego_dim) -> (…, d_o): the entries that read only the rest of z."""
        return first_output(self._opponent(rest))

    def assemble(self, pair: torch.Tensor, opponent: torch.Tensor) -> torch.Tensor:
        """φ in its original order from the two parts (leading dimensions broadcast)."""
        lead = torch.broadcast_shapes(pair.shape[:-1], opponent.shape[:-1])
        both = torch.cat([pair.expand(*lead, -1), opponent.expand(*lead, -1)], dim=-1)
        return both.index_select(-1, self._inverse.to(both.device))

    def __call__(self, states: torch.Tensor) -> torch.Tensor:
        return self.assemble(self.pair(states), self.opponent(states[..., self.ego_dim:]))
