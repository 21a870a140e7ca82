"""Bellman targets of value iteration with fewer network evaluations, bit for bit those of the full grid.

The full grid (:func:`~toolbox.filters.maxmin.minimax_grid` with separable features) evaluates V on every
pair (ego candidate i, valid opponent candidate k): I × K entries a state, a few hundred. The target only needs
max_i min_k V (and, along a collected rollout, the greedy ego candidate, the task candidate's worst case and the
worst opponent candidate of the ego candidate played). :func:`pruned_targets` gets them from a few of the entries:

1. every candidate at the state's first valid opponent candidate: an upper bound U_i of its worst case w_i;
2. the full row of the open candidate with the largest U (its exact w raises the floor L, the best exact worst
   case so far), then every open candidate at that row's minimiser: U_i ← min(U_i, V_ik); ``rounds`` times;
3. the full row of every candidate still open. A candidate is open while U_i ≥ L: one with U_i < L has
   w_i ≤ U_i < L, so it is neither the maximum nor tied with it (the first maximum is the full grid's).

Where only the target is needed, a state is finished once L ≥ g_s: then min(g_s, max_i w_i) = g_s.

Every entry is the full grid's number bit for bit (:class:`GridEntries`): the features are computed as the full
grid computes them (same calls, same chunks: an elementwise kernel may round an element by where it sits in the
tensor), and V's layers run on blocks of exactly ``block_rows`` rows, on which a row's value does not depend on the
other rows (the premise of :data:`~toolbox.networks.modules.BLOCK_ROWS`); the rows that the full grid runs in a
chunk's last, shorter block (a product of fewer rows may round differently) are run in that same block, all of it.
A NaN or an infinity anywhere (an input feature, or the interval bound of V over a box that holds every input)
sends the call to the full grid, so NaN lands where it did. Calls of at most :data:`SEARCH_FROM_ROWS` rows (most
steps of a collected rollout) evaluate every entry, as the full grid. So the targets, and the weights that value
iteration learns from them, are those of the full grid (``tests/test_target_speed.py``).

The interval bounds of :mod:`toolbox.networks.bounds` prove nothing more here: an upper bound of w_i is any one
entry (exact), and the floor must be an exact worst case anyway (the target's value is one).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from toolbox.filters.maxmin import MinimaxGrid, minimax_grid
from toolbox.networks.bounds import mlp_interval

__all__ = ["SEARCH_FROM_ROWS", "GridEntries", "PrunedTargets", "pruned_targets", "full_targets", "supports_pruning",
           "batch_targets", "rollout_step"]

SEARCH_FROM_ROWS = 4096
"""The search runs on calls with more network rows (valid pairs × ego candidates) than this; smaller ones evaluate
every entry, as the full grid. On the shipped V one rollout step's grid took (median of 11, 1 thread, loaded
machine) 16 / 20 / 30 / 45 / 71 ms by the full grid and 17 / 19 / 25 / 31 / 39 ms by the search at 2148 / 4992 /
9732 / 19452 / 38376 rows: the search pays from about 4000 rows on."""

_CEILING = 1e30  # an interval bound of V above this (in magnitude) may overflow float32 somewhere: full grid


def supports_pruning(value, separable) -> bool:
    """Whether :func:`pruned_targets` applies: separable features and a value with ``head_from_parts`` whose
    MLP runs in canonical blocks (``body.block_rows`` set)."""
    body = getattr(value, "body", None)
    return (separable is not None and callable(getattr(value, "head_from_parts", None))
            and getattr(body, "block_rows", None) is not None)


class GridEntries:
    """The entries V(F(z_b, u_e^i, u_o^k)) of the separable full grid, computed on demand and cached.

    Entry (p, i), p the valid pair (row-major over (state, opponent candidate), as the full grid), is flat row
    g = p · I + i of the full grid's network input.

    Args:
        scenario: the system.
        value: V with ``head_from_parts`` (a :class:`~toolbox.networks.modules.ValueNetwork`).
        bound: the opponent candidates.
        states: (B, n).
        ego: (B, I, m_e) ego candidates.
        chunk_rows: the full grid's ``chunk_rows`` (its chunks decide its short blocks).
        separable: V's separable features.
    """

    def __init__(self, scenario, value, bound, states, ego, chunk_rows: int, separable) -> None:
        B, I = ego.shape[:2]
        self.cands, self.mask = bound.candidates(states)
        mask = self.mask
        ego_next = scenario.ego_successors(states[:, None, :], ego)
        self.rows, self.cols = mask.nonzero(as_tuple=True)
        if separable.ego_dim != ego_next.shape[-1]:
            raise ValueError(f"separable features split z after {separable.ego_dim} entries, but the ego part of "
                             f"the state has {ego_next.shape[-1]}")
        opp_next = scenario.opponent_successors(states[self.rows], self.cands[self.rows, self.cols])
        self.I, self.P, self.dtype = I, int(self.rows.shape[0]), states.dtype
        self.step = max(1, chunk_rows // max(I, 1))
        first = value.body.input_layer
        self.net_dtype = first.weight.dtype
        self.opp = separable.opponent(opp_next).to(self.net_dtype)  # once per pair, as the full grid
        pair = opp_next.new_empty(self.P, I, separable.pair_dim)
        for s in range(0, self.P, self.step):  # the full grid's chunks
            pair[s:s + self.step] = separable.pair(torch.cat([ego_next[self.rows[s:s + self.step]],
                                                              opp_next[s:s + self.step, None, :].expand(-1, I, -1)],
                                                             dim=-1))
        self.pair = pair.to(self.net_dtype)
        self.weight = first.weight.index_select(1, separable.order.to(first.weight.device))
        self.bias, self.rest, self.block = first.bias, value.body.layers[1:], int(value.body.block_rows)
        self.values = torch.empty(self.P * I, dtype=self.dtype, device=states.device)
        self.known = torch.zeros(self.P * I, dtype=torch.bool, device=states.device)
        counts = mask.sum(dim=1)
        self.counts, self.first = counts, torch.cumsum(counts, 0) - counts
        self.evaluations = 0

    def finite(self) -> bool:
        """Whether every input feature is finite and V's interval bound over the cube [−M, M]^d that holds them
        all (M their largest magnitude) is finite (then no entry can be NaN or infinite)."""
        if not self.P:
            return True
        ends = torch.stack([*torch.aminmax(self.pair), *torch.aminmax(self.opp)])  # NaN propagates
        if not bool(torch.isfinite(ends).all()):
            return False
        x_hi = ends.abs().max().expand(self.weight.shape[1])
        x_lo = -x_hi
        centre = torch.nn.functional.linear(0.5 * (x_lo + x_hi), self.weight, self.bias)  # the first layer's IBP
        radius = torch.nn.functional.linear(0.5 * (x_hi - x_lo), self.weight.abs())
        lo, hi = mlp_interval(self.rest, (centre - radius)[None], (centre + radius)[None])
        return bool(torch.isfinite(lo).all() and torch.isfinite(hi).all()
                    and lo.abs().max() < _CEILING and hi.abs().max() < _CEILING)

    def _inputs(self, flat: torch.Tensor, rows: int | None = None) -> torch.Tensor:
        """The network inputs of the flat rows, in a zero-padded buffer of ``rows`` rows (default: as many)."""
        p, i = flat // self.I, flat % self.I
        d_p = self.pair.shape[-1]
        x = self.pair.new_zeros(flat.numel() if rows is None else rows, d_p + self.opp.shape[-1])
        x[:flat.numel(), :d_p] = self.pair[p, i]
        x[:flat.numel(), d_p:] = self.opp[p]
        return x

    def _layers(self, x: torch.Tensor) -> torch.Tensor:
        return self.rest(torch.nn.functional.linear(x, self.weight, self.bias))[..., 0].to(self.dtype)

    def _short_block(self, flat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(start, size) of the full grid's block that holds each flat row, and whether it is a short one."""
        chunk = flat // (self.step * self.I)
        chunk_start = chunk * self.step * self.I
        chunk_rows = (torch.clamp((chunk + 1) * self.step, max=self.P) - chunk * self.step) * self.I
        start = chunk_start + (flat - chunk_start) // self.block * self.block
        return start, (chunk_start + chunk_rows - start) < self.block

    def compute(self, flat: torch.Tensor) -> None:
        """Evaluate the flat rows not known yet (each once, whatever the repeats in ``flat``)."""
        flat = torch.unique(flat[~self.known[flat]])
        if not flat.numel():
            return
        start, short = self._short_block(flat)
        full = flat[~short]
        if full.numel():
            n, R = full.numel(), self.block
            buffer = self._inputs(full, -(-n // R) * R)
            out = torch.cat([self._layers(buffer[s:s + R]) for s in range(0, buffer.shape[0], R)])
            self.values[full], self.known[full] = out[:n], True
            self.evaluations += n
        for s in torch.unique(start[short]).tolist():  # a short block: all of it, as the full grid runs it
            chunk_end = min((s // (self.step * self.I) + 1) * self.step, self.P) * self.I
            block = torch.arange(s, chunk_end, device=flat.device)
            self.values[block], self.known[block] = self._layers(self._inputs(block)), True
            self.evaluations += block.numel()

    def compute_all(self) -> None:
        """Evaluate every row as the full grid does (chunk by chunk, blocks of ``block_rows`` from each chunk's
        start): its arithmetic, so also its NaN."""
        I, R = self.I, self.block
        for s in range(0, self.P, self.step):
            x = torch.cat([self.pair[s:s + self.step], self.opp[s:s + self.step, None, :].expand(-1, I, -1)],
                          dim=-1).reshape(-1, self.pair.shape[-1] + self.opp.shape[-1])
            self.values[s * I:s * I + x.shape[0]] = torch.cat([self._layers(x[i:i + R]) for i in range(0, x.shape[0], R)])
        self.known[:] = True
        self.evaluations += self.P * I

    def at(self, b: torch.Tensor, i: torch.Tensor, j: torch.Tensor) -> torch.Tensor:
        """V at state b, ego candidate i and the state's j-th valid opponent candidate (computed if needed)."""
        flat = (self.first[b] + j) * self.I + i
        self.compute(flat)
        return self.values[flat]

    def full_rows(self, b: torch.Tensor, i: torch.Tensor) -> torch.Tensor:
        """(M, K_max) V over every valid opponent candidate of candidate i at state b, +inf past the count."""
        n = self.counts[b]
        width = int(n.max()) if n.numel() else 0
        j = torch.arange(width, device=b.device).expand(b.numel(), -1)
        valid = j < n[:, None]
        table = torch.full((b.numel(), width), float("inf"), dtype=self.dtype, device=b.device)
        bb, jj = b[:, None].expand_as(j)[valid], j[valid]
        table[valid] = self.at(bb, i[:, None].expand_as(j)[valid], jj)
        return table


@dataclass(frozen=True)
class PrunedTargets:
    """What :func:`pruned_targets` found, equal to the full grid's where it is defined.

    Attributes:
        y: (B,) Bellman targets (1 − γ) g_s + γ min{g_s, max_i min_k V}.
        best: (B,) the full grid's ``best_ego_index`` on the rows of ``need_best`` (else unspecified).
        task_worst: (B,) min_k V at the task candidate (+inf on an empty row), or None if not asked.
        entries: the cache of entries (for the worst opponent candidate of a played ego candidate), or None
            where the call went to the full grid.
        grid: the full grid where the call went to it (NaN or overflow), else None.
        evaluations: V evaluations made (the full grid makes I × the valid pairs).
    """

    y: torch.Tensor
    best: torch.Tensor
    task_worst: torch.Tensor | None
    entries: GridEntries | None
    grid: object | None
    evaluations: int

    def worst_opponent(self, ego_index: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
        """(M, m_o) the full grid's ``opponent_candidates[b, table[b, ego_index[b]].argmin()]`` for b in rows."""
        if self.grid is not None:
            g = self.grid
            return g.opponent_candidates[rows, g.table[rows, ego_index[rows]].argmin(dim=1)]  # type: ignore[attr-defined]
        e = self.entries
        assert e is not None
        table = e.full_rows(rows, ego_index[rows])
        j = table.argmin(dim=1) if table.shape[1] else torch.zeros_like(rows)
        empty = e.counts[rows] == 0  # the full grid's all-inf row: argmin 0, the first (invalid) column
        col = torch.where(empty, torch.zeros_like(j), e.cols[(e.first[rows] + j).clamp(max=max(e.P - 1, 0))])
        return e.cands[rows, col]


def full_targets(scenario, value, bound, states, ego, g_s, gamma: float, chunk_rows: int, separable,
                 task_index: int | None = None) -> PrunedTargets:
    """The full grid's answer in :class:`PrunedTargets` form (the reference, and the path for NaN)."""
    grid = minimax_grid(scenario, value, bound, states, ego, chunk_rows=chunk_rows, separable=separable)
    y = (1.0 - gamma) * g_s + gamma * torch.minimum(g_s, grid.maxmin)
    task = grid.worst_case[:, task_index] if task_index is not None else None
    return PrunedTargets(y=y, best=grid.best_ego_index, task_worst=task, entries=None, grid=grid,
                         evaluations=int(grid.opponent_mask.sum()) * ego.shape[1])


def _from_every_entry(e: GridEntries, ego, g_s, gamma: float, task_index: int | None) -> PrunedTargets:
    """Every entry, as the full grid computes them: below :data:`SEARCH_FROM_ROWS` the search's many small
    steps cost more than the entries they save."""
    e.compute_all()
    table = torch.full((ego.shape[0], e.cands.shape[1], e.I), float("inf"), dtype=e.dtype, device=g_s.device)
    table[e.rows, e.cols] = e.values.reshape(e.P, e.I)
    grid = MinimaxGrid(table=table.transpose(1, 2), ego_candidates=ego, opponent_candidates=e.cands,
                       opponent_mask=e.mask)
    y = (1.0 - gamma) * g_s + gamma * torch.minimum(g_s, grid.maxmin)
    task = grid.worst_case[:, task_index] if task_index is not None else None
    return PrunedTargets(y=y, best=grid.best_ego_index, task_worst=task, entries=e, grid=grid,
                         evaluations=e.evaluations)


def _ruled_out(upper: torch.Tensor, floor: torch.Tensor) -> torch.Tensor:
    """Candidates that cannot be the first maximum: an upper bound of their worst case below the floor."""
    return upper < floor


def pruned_targets(scenario, value, bound, states, ego, g_s, gamma: float, chunk_rows: int, separable, *,
                   need_best=None, task_index: int | None = None, rounds: int = 2) -> PrunedTargets:
    """The Bellman targets of the full grid from a few of its entries (the module's search), bit for bit.

    Args:
        scenario: the system.
        value: V (see :func:`supports_pruning`).
        bound: the opponent candidates.
        states: (B, n).
        ego: (B, I, m_e) ego candidates.
        g_s: (B,) the shaped margin.
        gamma: γ.
        chunk_rows: the full grid's ``chunk_rows``.
        separable: V's separable features.
        need_best: the rows that need the full grid's ``best_ego_index``: a (B,) bool tensor, a callable of
            the task candidate's worst case returning one, or None (none: the search stops at L ≥ g_s).
        task_index: a candidate whose worst case is computed exactly (``task_worst``), or None.
        rounds: repetitions of step 2.

    Returns:
        The targets, and what was asked for.
    """
    e = GridEntries(scenario, value, bound, states, ego, chunk_rows, separable)
    if e.P * e.I <= SEARCH_FROM_ROWS:
        return _from_every_entry(e, ego, g_s, gamma, task_index)
    if not e.finite():
        return full_targets(scenario, value, bound, states, ego, g_s, gamma, chunk_rows, separable, task_index)
    B, I = ego.shape[:2]
    device = states.device
    inf = float("inf")
    worst = torch.full((B, I), -inf, dtype=states.dtype, device=device)  # exact where done, -inf ruled out
    done = torch.zeros(B, I, dtype=torch.bool, device=device)
    floor = torch.full((B,), -inf, dtype=states.dtype, device=device)
    live = (e.counts > 0).nonzero(as_tuple=True)[0]
    worst[e.counts == 0] = inf  # the full grid's all-inf rows
    task = None
    if task_index is not None:
        task = torch.full((B,), inf, dtype=states.dtype, device=device)
        if live.numel():
            task[live] = e.full_rows(live, torch.full_like(live, task_index)).amin(dim=1)
            worst[live, task_index], done[live, task_index], floor[live] = task[live], True, task[live]
    need = torch.zeros(B, dtype=torch.bool, device=device) if need_best is None else \
        (need_best(task) if callable(need_best) else need_best)
    upper = torch.full((B, I), inf, dtype=states.dtype, device=device)
    if live.numel():
        n = live.numel()
        upper[live] = e.at(live.repeat_interleave(I), torch.arange(I, device=device).repeat(n),
                           torch.zeros(n * I, dtype=torch.long, device=device)).reshape(n, I)
    is_live = e.counts > 0

    def open_() -> torch.Tensor:
        finished = ~need & (floor >= g_s)  # min(g_s, max_i w_i) = g_s already
        return ~done & ~_ruled_out(upper, floor[:, None]) & (is_live & ~finished)[:, None]

    for _ in range(rounds):
        r = open_().any(dim=1).nonzero(as_tuple=True)[0]
        if not r.numel():
            break
        score = torch.where(open_()[r], upper[r], torch.full_like(upper[r], -inf))
        lead = score.argmax(dim=1)
        table = e.full_rows(r, lead)
        worst[r, lead], done[r, lead] = table.amin(dim=1), True
        floor[r] = torch.maximum(floor[r], worst[r, lead])
        k = table.argmin(dim=1)
        rr, ii = open_()[r].nonzero(as_tuple=True)
        if rr.numel():
            upper[r[rr], ii] = torch.minimum(upper[r[rr], ii], e.at(r[rr], ii, k[rr]))
    rr, ii = open_().nonzero(as_tuple=True)
    if rr.numel():
        worst[rr, ii], done[rr, ii] = e.full_rows(rr, ii).amin(dim=1), True
    y = (1.0 - gamma) * g_s + gamma * torch.minimum(g_s, worst.amax(dim=1))
    return PrunedTargets(y=y, best=worst.argmax(dim=1), task_worst=task, entries=e, grid=None,
                         evaluations=e.evaluations)


def batch_targets(scenario, value, bound, states, gamma: float, chunk_rows: int, separable=None,
                  margin_cap: float = 1.0, *, fast: bool = True) -> torch.Tensor:
    """(B,) the targets of :func:`~toolbox.synthesis.value_iteration.bellman_targets`, bit for bit; ``fast``:
    by :func:`pruned_targets` where it applies (:func:`supports_pruning`), else by the full grid."""
    from toolbox.filters.maxmin import ego_candidates
    from toolbox.synthesis.value_iteration import shaped_margin

    ego = ego_candidates(scenario, states)
    g_s = shaped_margin(scenario.margin(states, check=False), margin_cap)
    if fast and supports_pruning(value, separable):
        return pruned_targets(scenario, value, bound, states, ego, g_s, gamma, chunk_rows, separable).y
    return full_targets(scenario, value, bound, states, ego, g_s, gamma, chunk_rows, separable).y


def rollout_step(scenario, value, bound, states, ego, g_s, gamma: float, chunk_rows: int, separable,
                 modes: tuple[torch.Tensor, torch.Tensor, torch.Tensor], *, fast: bool = True):
    """One step of :func:`~toolbox.synthesis.value_iteration.collect_rollouts` on its live rows: the targets,
    the ego action played and the greedy opponent candidate against it, as the full grid gives them.

    Args:
        scenario: the system.
        value: the target network.
        bound: the opponent candidates.
        states: (m, n) the live rows.
        ego: (m, I, m_e) their ego candidates.
        g_s: (m,) their shaped margin.
        gamma: γ.
        chunk_rows: the full grid's ``chunk_rows``.
        separable: V's separable features, or None.
        modes: (ego mode, opponent mode, random ego index), each (m,): ego mode 0 the filter (task action if its
            worst case is ≥ 0, else the greedy one), 1 the greedy one, 2 the random index; opponent mode 0 the
            greedy opponent candidate (the other modes do not read it).
        fast: by :func:`pruned_targets` where it applies, else by the full grid.

    Returns:
        (y (m,), u_e (m, m_e), greedy u_o (m, m_o); the rows of other opponent modes hold zeros).
    """
    from toolbox.filters.maxmin import task_candidate_index

    ego_mode, opp_mode, rand = modes
    task_index = task_candidate_index(scenario, ego.shape[1])
    if fast and supports_pruning(value, separable):
        found = pruned_targets(scenario, value, bound, states, ego, g_s, gamma, chunk_rows, separable,
                               need_best=lambda task: (ego_mode == 1) | ((ego_mode == 0) & ~(task >= 0)),
                               task_index=task_index)
    else:
        found = full_targets(scenario, value, bound, states, ego, g_s, gamma, chunk_rows, separable, task_index)
    assert found.task_worst is not None
    keep_task = found.task_worst >= 0
    filt = torch.where(keep_task, torch.full_like(found.best, task_index), found.best)
    ego_index = torch.where(ego_mode == 0, filt, torch.where(ego_mode == 1, found.best, rand))
    rows = torch.arange(states.shape[0], device=states.device)
    greedy = (opp_mode == 0).nonzero(as_tuple=True)[0]
    cands = found.entries.cands if found.entries is not None else found.grid.opponent_candidates  # type: ignore
    greedy_u = torch.zeros(states.shape[0], cands.shape[-1], dtype=cands.dtype, device=cands.device)
    if greedy.numel():
        greedy_u[greedy] = found.worst_opponent(ego_index, greedy)
    return found.y, ego[rows, ego_index], greedy_u
