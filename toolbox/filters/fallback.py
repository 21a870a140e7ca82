"""The exact fallback π^shield: the max–min over the ego candidate set, with the fallback network as one candidate.

    π^shield(z) = argmax_{u_e ∈ E(z) ∪ {π_net(z)}}  min_{u_o ∈ bound(z)}  V(F(z, u_e, u_o))

E(z) is the scenario's ego candidate set (``ego_action_candidates``; the one value iteration maximises
over, :func:`toolbox.filters.maxmin.ego_candidates`), bound(z) the filter's opponent candidates (Û(z) for
BeliefSF, the vertices and centre of D for the physical baseline) and π_net the learned fallback
network, appended as the last candidate. By construction the exact fallback's worst-case successor
value is at least the network's (on the same candidates), so it can only do better at the one-step
max–min the network was trained to approximate.

Fail-closed rules (per row, recorded in :attr:`MaxMinDecision.status`):

* a candidate whose worst value is NaN (V was NaN at one of its successors) is never chosen;
* if every candidate's worst value is NaN, the network's action is applied (status ``ALL_NAN``);
* if the bound has no valid opponent candidate at z, there is nothing to rank the candidates against:
  the network's action is applied (status ``EMPTY_BOUND``) and the value is NaN.

Ties go to the first candidate in E(z)'s order (the network's action is last).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Callable

import torch

from toolbox.filters.maxmin import ego_candidates, maxmin_choice, minimax_grid
from toolbox.filters.protocol import Policy
from toolbox.scenarios.base import InteractionScenario, OpponentBound
from toolbox.scenarios.validation import check_batch

__all__ = ["MaxMinFallback", "MaxMinDecision", "FallbackChoice"]


class FallbackChoice(enum.IntEnum):
    """Per-row outcome of :meth:`MaxMinFallback.decide`."""

    GRID = 0         # a candidate of E(z) had the best worst-case value
    NETWORK = 1      # the network's action had the best worst-case value
    EMPTY_BOUND = 2  # no valid opponent candidate at z: the network's action (fail closed)
    ALL_NAN = 3      # every candidate's worst-case value was NaN: the network's action (fail closed)


@dataclass(frozen=True)
class MaxMinDecision:
    """What the exact fallback chose on a batch.

    Attributes:
        actions: (B, m_e) the chosen ego actions.
        value: (B,) the chosen action's worst-case successor value min_k V(F(z, u_e, u_o^k)); NaN on
            ``EMPTY_BOUND`` and ``ALL_NAN`` rows.
        index: (B,) the chosen candidate's column (I = the number of E(z) candidates means the network).
        opponent_actions: (B, m_o) the opponent candidate attaining that minimum (NaN where none does).
        network_value: (B,) the network action's worst-case successor value (NaN as above).
        status: (B,) int8, one :class:`FallbackChoice` per row.
    """

    actions: torch.Tensor
    value: torch.Tensor
    index: torch.Tensor
    opponent_actions: torch.Tensor
    network_value: torch.Tensor
    status: torch.Tensor


class MaxMinFallback(Policy):
    """π^shield(z) = the best of E(z) ∪ {π_net(z)} at the worst case over the bound's candidates.

    Args:
        scenario: the system whose F and ego candidates E(z) are used.
        value: V, a callable (P, n) -> (P,).
        bound: the opponent candidates the max–min is taken against (the filter's own bound).
        network: π_net, the learned fallback, a callable (B, n) -> (B, m_e); appended as a candidate and
            applied on fail-closed rows.
        chunk_rows: at most this many network rows per V call.

    A single state (n,) gives one action (m_e,). The same batched torch kernel serves one row and many,
    so a one-state call returns exactly the action of that row in a batch.

    Example:
        >>> shield = MaxMinFallback(sc, sc.value, sc.inferred_bound(), sc.fallback)   # doctest: +SKIP
        >>> u = shield(states)                                                      # doctest: +SKIP
    """

    def __init__(self, scenario: InteractionScenario, value: Callable[[torch.Tensor], torch.Tensor],
                 bound: OpponentBound, network: Callable[[torch.Tensor], torch.Tensor], *,
                 chunk_rows: int = 32768) -> None:
        if not callable(value) or not callable(network):
            raise ValueError("value and network must be callables on (B, n) states")
        if not callable(getattr(bound, "candidates", None)):
            raise ValueError(f"bound must be an OpponentBound (with candidates(states)), got {type(bound).__name__}")
        if isinstance(chunk_rows, bool) or not isinstance(chunk_rows, int) or chunk_rows <= 0:
            raise ValueError(f"chunk_rows must be a positive integer, got {chunk_rows!r}")
        self.scenario = scenario
        self.value = value
        self.bound = bound
        self.network = network
        self.chunk_rows = chunk_rows

    def describe(self) -> str:
        net = getattr(self.network, "describe", lambda: type(self.network).__name__)()
        return f"exact max–min over E(z) ∪ {{network: {net}}} against {self.bound.describe()}"

    def __call__(self, states: torch.Tensor) -> torch.Tensor:
        """π^shield(z): the action of :meth:`decide`, bit for bit, found with a fraction of its V evaluations
        (:func:`~toolbox.filters.maxmin.maxmin_choice`: the choice alone, without the other fields)."""
        check_batch("states", states, self.scenario.state_dim)
        if states.ndim == 1:
            return self(states[None])[0]
        if states.shape[0] == 0:
            return states.new_zeros(0, self.scenario.ego_control_dim)
        candidates = self._candidates(states)
        with torch.no_grad():
            choice = maxmin_choice(self.scenario, self.value, self.bound, states.detach(), candidates.detach(),
                                   chunk_rows=self.chunk_rows)
        n_ego = candidates.shape[1] - 1
        index = torch.where(choice.empty | choice.all_nan, torch.full_like(choice.best, n_ego), choice.best)
        return candidates[torch.arange(states.shape[0], device=states.device), index]

    def _candidates(self, states: torch.Tensor) -> torch.Tensor:
        """E(z) with the network's action appended, (B, I + 1, m_e), in the states' dtype."""
        network_action = self.network(states).to(states.dtype)
        return torch.cat([ego_candidates(self.scenario, states).to(states.dtype), network_action[:, None]], 1)

    def decide(self, states: torch.Tensor) -> MaxMinDecision:
        """The max–min choice at each state, with its value, the attaining opponent and a status per row.

        Args:
            states: (B, n) information states, or one state (n,) (the result's fields are then squeezed).

        The choice is not differentiated: ``actions`` carries the gradient of the chosen candidate only
        (the network's, or E(z)'s dependence on z).
        """
        check_batch("states", states, self.scenario.state_dim)
        if states.ndim == 1:
            d = self.decide(states[None])
            return MaxMinDecision(*(getattr(d, f)[0] for f in ("actions", "value", "index", "opponent_actions",
                                                                "network_value", "status")))
        B, m_e, m_o = states.shape[0], self.scenario.ego_control_dim, self.scenario.opponent_control_dim
        if B == 0:
            empty = states.new_zeros(0)
            return MaxMinDecision(actions=states.new_zeros(0, m_e), value=empty,
                                  index=torch.zeros(0, dtype=torch.long, device=states.device),
                                  opponent_actions=states.new_zeros(0, m_o), network_value=empty,
                                  status=torch.zeros(0, dtype=torch.int8, device=states.device))
        candidates = self._candidates(states)
        with torch.no_grad():  # the choice is not differentiated; the chosen action keeps its own graph
            grid = minimax_grid(self.scenario, self.value, self.bound, states.detach(), candidates.detach(),
                                chunk_rows=self.chunk_rows)
        n_ego = candidates.shape[1] - 1
        table = grid.table  # (B, I + 1, K), +inf at invalid opponent candidates
        worst = grid.worst_case  # (B, I + 1), NaN where one successor value is NaN
        nan = torch.isnan(worst)
        ranked = torch.where(nan, torch.full_like(worst, -float("inf")), worst)
        best = ranked.argmax(dim=1)  # the first maximum; a NaN candidate only when all are NaN
        empty_bound = ~grid.opponent_mask.any(dim=1)
        all_nan = nan.all(dim=1) & ~empty_bound
        fail_closed = empty_bound | all_nan
        index = torch.where(fail_closed, torch.full_like(best, n_ego), best)
        rows = torch.arange(B, device=states.device)
        actions = candidates[rows, index]
        value = torch.where(fail_closed, torch.full_like(worst[:, 0], float("nan")), worst[rows, index])
        network_value = torch.where(empty_bound, torch.full_like(value, float("nan")), worst[:, n_ego])
        chosen = table[rows, index]  # (B, K)
        k = torch.where(torch.isnan(chosen), torch.full_like(chosen, -float("inf")), chosen).argmin(dim=1)
        opponent = grid.opponent_candidates[rows, k].to(states.dtype).clone()
        opponent[fail_closed] = float("nan")
        status = torch.where(index == n_ego, int(FallbackChoice.NETWORK), int(FallbackChoice.GRID)).to(torch.int8)
        status[all_nan] = FallbackChoice.ALL_NAN
        status[empty_bound] = FallbackChoice.EMPTY_BOUND
        return MaxMinDecision(actions=actions, value=value, index=index, opponent_actions=opponent,
                              network_value=network_value, status=status)
