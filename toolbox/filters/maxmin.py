"""The max–min over finite control candidates, batched: max_i min_k V(F(z, u_e^i, u_o^k)).

One kernel for the Isaacs equation's max–min (paper eq. 4), which value iteration
(:mod:`toolbox.synthesis.value_iteration`) and the exact fallback (:mod:`toolbox.filters.fallback`)
both evaluate. It lives in the filters layer so that filters need not import synthesis.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Protocol, cast

import torch

from toolbox.scenarios.base import InteractionScenario, OpponentBound
from toolbox.scenarios.capabilities import CustomEgoCandidates, supports

__all__ = ["MinimaxGrid", "minimax_grid", "MaxMinChoice", "maxmin_choice", "ego_candidates", "task_candidate_index",
           "PartsHead"]


class PartsHead(Protocol):
    """A value whose head takes the features in the two parts of a separable feature map
    (:meth:`toolbox.networks.ValueNetwork.head_from_parts`)."""

    def head_from_parts(self, pair: torch.Tensor, opponent: torch.Tensor, separable) -> torch.Tensor: ...


def ego_candidates(scenario: InteractionScenario, states: torch.Tensor) -> torch.Tensor:
    """E(z), (B, I, m_e): the scenario's ``ego_action_candidates`` if it declares them, else a 3^m_e grid
    over the ego control box with the task action appended."""
    if supports(scenario, CustomEgoCandidates):
        return cast(CustomEgoCandidates, scenario).ego_action_candidates(states)
    low, high = scenario.ego_control_low, scenario.ego_control_high
    grid = torch.stack(torch.meshgrid(*[torch.linspace(float(a), float(b), 3) for a, b in zip(low, high)],
                                      indexing="ij"), -1).reshape(-1, low.numel()).to(states)
    return torch.cat([grid.expand(states.shape[0], *grid.shape), scenario.task_policy(states, check=False)[:, None]],
                     1)


def task_candidate_index(scenario: InteractionScenario, n_candidates: int) -> int:
    """Column of the task action in :func:`ego_candidates`: the scenario's ``task_candidate_index`` when it
    declares ``ego_action_candidates``, else the last column (the default grid appends it)."""
    if supports(scenario, CustomEgoCandidates):
        return int(cast(CustomEgoCandidates, scenario).task_candidate_index)
    return n_candidates - 1


@dataclass(frozen=True)
class MinimaxGrid:
    """V(F(z, u_e^i, u_o^k)) for every ego candidate i and valid opponent candidate k.

    Attributes:
        table: (B, I, K) values, +inf where the opponent candidate is invalid.
        ego_candidates: (B, I, m_e).
        opponent_candidates: (B, K, m_o).
        opponent_mask: (B, K) bool.
    """

    table: torch.Tensor
    ego_candidates: torch.Tensor
    opponent_candidates: torch.Tensor
    opponent_mask: torch.Tensor

    @property
    def worst_case(self) -> torch.Tensor:
        """(B, I): min over the opponent's candidates, per ego candidate (NaN if one of them is NaN)."""
        return self.table.amin(dim=2)

    @property
    def maxmin(self) -> torch.Tensor:
        """(B,): max_i min_k V(F(z, u_e^i, u_o^k))."""
        return self.worst_case.amax(dim=1)

    @property
    def best_ego_index(self) -> torch.Tensor:
        return self.worst_case.argmax(dim=1)

    @property
    def best_ego_action(self) -> torch.Tensor:
        """(B, m_e): the greedy minimax ego action (a fallback policy)."""
        i = self.best_ego_index
        return self.ego_candidates[torch.arange(i.shape[0], device=i.device), i]


def minimax_grid(
    scenario: InteractionScenario,
    value: Callable[[torch.Tensor], torch.Tensor],
    bound: OpponentBound,
    states: torch.Tensor,
    ego_candidates: torch.Tensor,
    *,
    chunk_rows: int = 32768,
    separable=None,
) -> MinimaxGrid:
    """Evaluate V on F(z, u_e^i, u_o^k) for all valid pairs; the opponent candidates come from ``bound``.

    The ego part of F depends on u_e only and the opponent/belief part on u_o only, so each is
    stepped once and the pairs are formed at the network input. Rows are evaluated in chunks.

    Args:
        scenario: the system whose F is evaluated.
        value: V, (P, n) -> (P,).
        bound: the opponent candidates (and their mask) at each state.
        states: (B, n).
        ego_candidates: (B, I, m_e).
        chunk_rows: at most this many network rows per V call.
        separable: optional :class:`~toolbox.symbolic.separable.SeparableFeatures` of V's features (``value``
            must then have ``head_from_parts``, e.g. a :class:`~toolbox.networks.modules.ValueNetwork`): the features
            that read only the opponent/belief part are computed once per opponent candidate instead of
            once per pair, and so is their share of V's first layer. Equal to the plain path up to float
            rounding; value iteration uses it, the certified filters do not.
    """
    B, I = ego_candidates.shape[:2]
    cands, mask = bound.candidates(states)
    K = mask.shape[1]
    ego_next = scenario.ego_successors(states[:, None, :], ego_candidates)  # (B, I, ne)
    rows, cols = mask.nonzero(as_tuple=True)
    opp_next = scenario.opponent_successors(states[rows], cands[rows, cols])  # (P, n - ne)
    P = rows.shape[0]
    values = torch.empty(P, I, dtype=states.dtype, device=states.device)
    step = max(1, chunk_rows // max(I, 1))
    if separable is not None:
        if separable.ego_dim != ego_next.shape[-1]:
            raise ValueError(f"separable features split z after {separable.ego_dim} entries, but the ego part of "
                             f"the state has {ego_next.shape[-1]}")
        opp_features = separable.opponent(opp_next)  # (P, d_o): once per opponent candidate
    for start in range(0, P, step):
        r = rows[start:start + step]
        e = ego_next[r]  # (p, I, ne)
        o = opp_next[start:start + step, None, :].expand(-1, I, -1)
        if separable is None:
            values[start:start + step] = value(torch.cat([e, o], dim=-1).reshape(-1, states.shape[1])).reshape(-1, I)
        else:
            pair = separable.pair(torch.cat([e, o], dim=-1))  # (p, I, d_p)
            head = cast(PartsHead, value)  # documented: ``value`` must then have head_from_parts
            values[start:start + step] = head.head_from_parts(pair, opp_features[start:start + step],
                                                              separable).to(states.dtype)
    table = torch.full((B, K, I), float("inf"), dtype=states.dtype, device=states.device)
    table[rows, cols] = values
    return MinimaxGrid(table=table.transpose(1, 2), ego_candidates=ego_candidates, opponent_candidates=cands,
                       opponent_mask=mask)


@dataclass(frozen=True)
class MaxMinChoice:
    """Which ego candidate :func:`maxmin_choice` chose, as the full grid would.

    Attributes:
        best: (B,) the first maximum over i of min_k V(F(z, u_e^i, u_o^k)), a NaN candidate ranked −inf: the
            ``argmax`` of the full :class:`MinimaxGrid`'s ``worst_case`` with NaN as −inf (0 on an empty row).
        empty: (B,) bool, no valid opponent candidate.
        all_nan: (B,) bool, every candidate's worst case is NaN (and the row is not empty).
        evaluations: the number of V evaluations made (the full grid makes I × the valid pairs).
    """

    best: torch.Tensor
    empty: torch.Tensor
    all_nan: torch.Tensor
    evaluations: int


def maxmin_choice(
    scenario: InteractionScenario,
    value: Callable[[torch.Tensor], torch.Tensor],
    bound: OpponentBound,
    states: torch.Tensor,
    ego_candidates: torch.Tensor,
    *,
    chunk_rows: int = 32768,
    rounds: int = 2,
) -> MaxMinChoice:
    """The max–min argmax of :func:`minimax_grid`, exactly, with about a sixth of its V evaluations.

    Every V evaluated is one entry of the full table, computed on the same successor row (the ego and
    opponent parts are stepped as in :func:`minimax_grid`), so it is the same number bit for bit: V is
    row-invariant (canonical row blocks, :class:`~toolbox.networks.MLP`). A single entry V(F(z, u_e^i, u_o^k))
    bounds candidate i's worst case from above, so the search needs the full row of a candidate only
    where that bound does not rule it out:

    1. every candidate at one opponent candidate k₀ (the row's first valid one): an upper bound U_i;
    2. the full row of the open candidate with the largest U (NaN as −inf): its exact worst case raises the
       floor L (the best exact worst case so far), and its minimiser k is a strong opponent candidate;
    3. every open candidate at k: U_i ← min(U_i, V_i,k); steps 2–3 ``rounds`` times;
    4. the full row of every candidate still open. A candidate is open while U_i ≥ L or U_i is NaN: one with
       U_i < L has a worst case < L, so it is neither the maximum nor tied with it, and the first maximum
       (ties to the first candidate) is that of the full grid. While L is NaN (−inf) nothing is ruled out.

    Args:
        scenario: the system whose F is evaluated.
        value: V, (P, n) -> (P,), row-invariant (each row's value does not depend on the batch).
        bound: the opponent candidates (and their mask) at each state.
        states: (B, n).
        ego_candidates: (B, I, m_e).
        chunk_rows: at most this many rows per V call.
        rounds: repetitions of steps 2–3 (two prune about as much as more, on the shipped regimes).
    """
    B, I = ego_candidates.shape[:2]
    dtype, device = states.dtype, states.device
    cands, mask = bound.candidates(states)
    K = mask.shape[1]
    ego_next = scenario.ego_successors(states[:, None, :], ego_candidates)  # (B, I, ne), as in minimax_grid
    rows, cols = mask.nonzero(as_tuple=True)
    opp_next = scenario.opponent_successors(states[rows], cands[rows, cols])  # (P, n - ne), as in minimax_grid
    counts = mask.sum(dim=1)  # valid pairs per row; the row's pairs are rows[first:first + count] (row-major)
    first = torch.cumsum(counts, 0) - counts
    empty = counts == 0
    evaluations = 0

    def entries(b: torch.Tensor, i: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        """V(F(z_b, u_e^i, u_o^p)) for the flat index triples, in chunks, in the states' dtype."""
        nonlocal evaluations
        evaluations += int(b.numel())
        out = torch.empty(b.numel(), dtype=dtype, device=device)
        for start in range(0, b.numel(), chunk_rows):
            s = slice(start, start + chunk_rows)
            x = torch.cat([ego_next[b[s], i[s]], opp_next[p[s]]], dim=-1)
            out[s] = value(x)
        return out

    def full_rows(b: torch.Tensor, i: torch.Tensor) -> torch.Tensor:
        """(M, K) V over every valid opponent candidate of candidate i at row b, +inf past the row's count."""
        n = counts[b]
        seg = torch.repeat_interleave(torch.arange(b.numel(), device=device), n)
        offset = torch.arange(int(n.sum()), device=device) - torch.repeat_interleave(torch.cumsum(n, 0) - n, n)
        table = torch.full((b.numel(), K), float("inf"), dtype=dtype, device=device)
        table[seg, offset] = entries(b[seg], i[seg], first[b][seg] + offset)
        return table

    def ranked(x: torch.Tensor) -> torch.Tensor:
        return torch.where(torch.isnan(x), torch.full_like(x, -float("inf")), x)

    worst = torch.full((B, I), float("inf"), dtype=dtype, device=device)  # exact where known
    live = (~empty).nonzero(as_tuple=True)[0]
    if live.numel():
        n = live.numel()
        # 1. every candidate at the row's first valid opponent candidate: U_i
        upper = entries(live.repeat_interleave(I), torch.arange(I, device=device).repeat(n),
                        first[live].repeat_interleave(I)).reshape(n, I)
        known = torch.full((n, I), -float("inf"), dtype=dtype, device=device)  # ruled out: below L
        done = torch.zeros(n, I, dtype=torch.bool, device=device)
        floor = torch.full((n,), -float("inf"), dtype=dtype, device=device)  # L, the best exact worst case so far
        for _ in range(rounds):
            open_ = ~done & ~(upper < floor[:, None])
            r = open_.any(dim=1).nonzero(as_tuple=True)[0]
            if not r.numel():
                break
            # 2. the full row of the most promising open candidate (the first open one if all are NaN)
            score = torch.where(open_[r], ranked(upper[r]), torch.full_like(upper[r], -float("inf")))
            lead = torch.where(score.amax(dim=1) > -float("inf"), score.argmax(dim=1), open_[r].float().argmax(dim=1))
            table = full_rows(live[r], lead)
            known[r, lead], done[r, lead] = table.amin(dim=1), True
            floor[r] = torch.maximum(floor[r], ranked(known[r, lead]))
            k = ranked(table).argmin(dim=1)  # the lead's worst opponent candidate (a NaN one first)
            # 3. the open candidates at that opponent candidate: U_i <- min(U_i, V_i,k)
            rr, ii = (~done[r] & ~(upper[r] < floor[r][:, None])).nonzero(as_tuple=True)
            if rr.numel():
                at = entries(live[r[rr]], ii, first[live[r[rr]]] + k[rr])
                upper[r[rr], ii] = torch.minimum(upper[r[rr], ii], at)
        # 4. the full rows of the candidates still open
        rr, ii = (~done & ~(upper < floor[:, None])).nonzero(as_tuple=True)
        if rr.numel():
            known[rr, ii] = full_rows(live[rr], ii).amin(dim=1)
        worst[live] = known
    nan = torch.isnan(worst)
    best = ranked(worst).argmax(dim=1)
    return MaxMinChoice(best=best, empty=empty, all_nan=nan.all(dim=1) & ~empty, evaluations=evaluations)
