"""Value iteration that is conservative by construction (issue 21 §3): the options of
:class:`~toolbox.synthesis.value_iteration.ValueIterationSettings` that bias V toward V ≤ the true value.

Each option is off by default (today's value iteration, bit for bit) and switched on by a settings field:

* ``value_head="min_margin"`` or ``"softplus_margin"``: V = min(raw, g_s) or V = g_s − softplus(raw), so V ≤ g_s
  holds by construction at every state (:class:`ConservativeValue`); the Bellman target is ≤ g_s too.
* ``undiscounted_from_iteration=k``: γ = 1 from iteration k (the target min{g_s, max min V_target(F)}), since
  V_γ ≥ V_1 (discounting is optimistic).
* ``horizon_heads=T``: a time-to-go value, one head per number of steps to go k = 1..T, each fitted to the
  undiscounted target min{g_s, max min V_{k−1}(F)} with V_0 = g_s (:func:`horizon_targets`); V is the last head
  (T steps to go), the value the oracle games are measured against.
* ``value_heads=H``: H heads on one body, each fitted to the same target, and V their minimum.
* ``loss="asymmetric"``: the squared error weighted ``over_weight`` where V > y (over-estimation), within
  ``asymmetric_band`` × ``margin_cap`` of V = 0 (:func:`value_loss`); an expectile loss with
  τ = over_weight / (1 + over_weight).
* ``counterexample_replay=n``: states whose V_target ≥ 0 while their Bellman target is < 0 (Bellman-inconsistent,
  the optimistic kind) are kept in a buffer and n of them enter each iteration's data first
  (:func:`bellman_inconsistent`).
* ``refine_steps=s``: opponent refinement in the targets near the boundary (:func:`refine_targets`): the minimum
  over each plausible box is searched by ``s`` sign-gradient steps (:func:`~toolbox.filters.refinement.refine_worst`,
  the filters' refinement) for the best ego candidates, so a worst case inside a box, below every vertex,
  lowers the target.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Callable

import torch

from toolbox.filters.maxmin import ego_candidates, minimax_grid
from toolbox.filters.refinement import refine_worst
from toolbox.networks.modules import NetworkSpec, ValueNetwork

if TYPE_CHECKING:
    from toolbox.synthesis.value_iteration import ValueIterationSettings

__all__ = ["VALUE_HEADS", "LOSSES", "ConservativeValue", "needs_conservative_network", "build_value",
           "value_loss", "horizon_targets", "bellman_inconsistent", "refine_targets"]

VALUE_HEADS = ("free", "min_margin", "softplus_margin")
"""The value heads: ``free`` (V = raw, today's), ``min_margin`` (min(raw, g_s)), ``softplus_margin``
(g_s − softplus(raw))."""

LOSSES = ("mse", "asymmetric")
"""The fitting losses: ``mse`` (today's) and ``asymmetric`` (over-estimation weighted more near V = 0)."""


def _shaped(g: torch.Tensor, cap: float) -> torch.Tensor:
    from toolbox.synthesis.value_iteration import shaped_margin

    return shaped_margin(g, cap)


class ConservativeValue(ValueNetwork):
    """V(z) from H heads on one body: each head is bounded by g_s (``head``) and V is their minimum
    (``combine="min"``, an ensemble) or the last head (``combine="last"``, a time-to-go value whose last head has
    the most steps to go).

    Args:
        spec: the network's spec (``output_dim`` = the number of heads).
        features: φ, the feature map.
        margin: g, a callable (…, n) states -> (…) (the scenario's ``margin``).
        head: one of :data:`VALUE_HEADS`.
        margin_cap: c of the shaped margin g_s.
        combine: ``"min"`` or ``"last"``.

    Raises:
        ValueError: an unknown head or combine rule.
    """

    def __init__(self, spec: NetworkSpec, features: Callable[[torch.Tensor], torch.Tensor],
                 margin: Callable[[torch.Tensor], torch.Tensor], *, head: str = "free", margin_cap: float = 1.0,
                 combine: str = "min"):
        if head not in VALUE_HEADS:
            raise ValueError(f"head must be one of {VALUE_HEADS}, got {head!r}")
        if combine not in ("min", "last"):
            raise ValueError(f"combine must be 'min' or 'last', got {combine!r}")
        super().__init__(spec, features)
        self._margin = margin
        self.head_kind = head
        self.margin_cap = float(margin_cap)
        self.combine = combine

    def bounded(self, raw: torch.Tensor, states: torch.Tensor) -> torch.Tensor:
        """The heads from the body's raw outputs (…, H) at ``states`` (…, n): bounded by g_s(states) unless the head
        is ``free``."""
        if self.head_kind == "free":
            return raw
        g_s = _shaped(self._margin(states), self.margin_cap).to(raw.dtype)[..., None]
        if self.head_kind == "min_margin":
            return torch.minimum(raw, g_s)
        return g_s - torch.nn.functional.softplus(raw)

    def all_heads(self, states: torch.Tensor) -> torch.Tensor:
        """(…, n) -> (…, H): every head, in the network's dtype."""
        raw = self.body(self._features(states).to(self.body.dtype))
        return self.bounded(raw, states)

    def fitted_heads(self, states: torch.Tensor) -> torch.Tensor:
        """(…, n) -> (…, H): what the loss compares with the targets. The ``min_margin`` head fits its raw
        outputs (min(raw, g_s) has no gradient where raw > g_s, so a raw output above g_s would never come down;
        the targets are ≤ g_s, so fitting raw is fitting V); the others fit :meth:`all_heads`."""
        if self.head_kind == "min_margin":
            return self.body(self._features(states).to(self.body.dtype))
        return self.all_heads(states)

    def forward(self, states: torch.Tensor) -> torch.Tensor:
        heads = self.all_heads(states)
        v = heads.amin(dim=-1) if self.combine == "min" else heads[..., -1]
        return v.to(states.dtype)

    def head(self, features: torch.Tensor) -> torch.Tensor:
        """Not available: a bounded head reads g_s at the state, not the features alone.

        Raises:
            NotImplementedError: always (value iteration evaluates this network without the separable split).
        """
        raise NotImplementedError("a ConservativeValue reads the state (g_s), so it has no head from features")

    def head_from_parts(self, pair, opponent, separable):  # noqa: D102 - see head()
        raise NotImplementedError("a ConservativeValue reads the state (g_s), so it has no head from features")

    def describe(self) -> str:
        s = self.spec
        return (f"value MLP {s.depth}×{s.width} {s.activation} on {s.features}, {s.output_dim} head(s) "
                f"({self.head_kind}, {self.combine})")


def needs_conservative_network(settings: "ValueIterationSettings") -> bool:
    """Whether the settings ask for a :class:`ConservativeValue` (a bounded head, several heads or a time-to-go
    value) instead of today's :class:`~toolbox.networks.modules.ValueNetwork`."""
    return settings.value_head != "free" or settings.value_heads > 1 or settings.horizon_heads > 0


def build_value(spec: NetworkSpec, features, margin, settings: "ValueIterationSettings") -> ConservativeValue:
    """The :class:`ConservativeValue` the settings ask for (``spec.output_dim`` is replaced by the head count)."""
    import dataclasses

    heads = settings.horizon_heads if settings.horizon_heads > 0 else settings.value_heads
    spec = dataclasses.replace(spec, output_dim=int(heads))
    return ConservativeValue(spec, features, margin, head=settings.value_head, margin_cap=settings.margin_cap,
                             combine="last" if settings.horizon_heads > 0 else "min")


def value_loss(prediction: torch.Tensor, y: torch.Tensor, settings: "ValueIterationSettings") -> torch.Tensor:
    """The fitting loss of ``prediction`` (B,) or (B, H) against the target ``y`` (B,) or (B, H).

    ``mse``: the mean squared error. ``asymmetric``: each squared error is weighted ``over_weight`` where the
    prediction is above the target (over-estimation) and the target is within ``asymmetric_band`` × ``margin_cap``
    of 0 (everywhere if the band is None), else 1; the mean of the weighted errors.
    """
    if y.ndim < prediction.ndim:
        y = y[..., None].expand_as(prediction)
    if settings.loss == "mse":
        return torch.nn.functional.mse_loss(prediction, y)
    err = prediction - y
    over = err > 0
    if settings.asymmetric_band is not None:
        over = over & (y.abs() < settings.asymmetric_band * settings.margin_cap)
    weight = torch.where(over, torch.full_like(err, settings.over_weight), torch.ones_like(err))
    return (weight * err.square()).mean()


@torch.no_grad()
def horizon_targets(scenario, value_target: ConservativeValue, bound, states: torch.Tensor, chunk_rows: int,
                    margin_cap: float) -> torch.Tensor:
    """The time-to-go targets (B, T): y_k = min{g_s, max_{u_e} min_{u_o} V_{k−1}(F(z, u_e, u_o))} for k = 1..T,
    with V_0 = g_s and V_{k−1} the target network's head k − 1 (undiscounted, the finite-horizon value).

    The candidates are those of :func:`~toolbox.filters.maxmin.minimax_grid` (E(z) and the bound's).
    """
    ego = ego_candidates(scenario, states)
    B, I = ego.shape[:2]
    cands, mask = bound.candidates(states)
    K = mask.shape[1]
    ego_next = scenario.ego_successors(states[:, None, :], ego)
    rows, cols = mask.nonzero(as_tuple=True)
    opp_next = scenario.opponent_successors(states[rows], cands[rows, cols])
    P = rows.shape[0]
    T = value_target.spec.output_dim
    values = torch.empty(P, I, T, dtype=states.dtype, device=states.device)
    step = max(1, chunk_rows // max(I, 1))
    n = states.shape[1]
    for start in range(0, P, step):
        r = rows[start:start + step]
        succ = torch.cat([ego_next[r], opp_next[start:start + step, None, :].expand(-1, I, -1)], dim=-1).reshape(-1, n)
        heads = value_target.all_heads(succ).to(states.dtype)  # (p I, T)
        g_next = _shaped(scenario.margin(succ, check=False), margin_cap).to(states.dtype)[:, None]
        values[start:start + step] = torch.cat([g_next, heads[:, :-1]], dim=1).reshape(-1, I, T)
    table = torch.full((B, K, I, T), float("inf"), dtype=states.dtype, device=states.device)
    table[rows, cols] = values
    maxmin = table.amin(dim=1).amax(dim=1)  # (B, T)
    g_s = _shaped(scenario.margin(states, check=False), margin_cap)[:, None]
    return torch.minimum(g_s, maxmin)


def bellman_inconsistent(value_at: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """(B,) bool: V ≥ 0 while its Bellman target is < 0 (the optimistic inconsistency), from (B,) values and
    targets (a (B, T) time-to-go target is read at its last head)."""
    if target.ndim == 2:
        target = target[:, -1]
    return (value_at >= 0) & (target < 0)


@torch.no_grad()
def refine_targets(scenario, value_target, bound, states: torch.Tensor, y: torch.Tensor, gamma: float,
                   settings: "ValueIterationSettings") -> torch.Tensor:
    """The targets ``y`` (B,) lowered where opponent refinement finds a lower worst case, near the boundary.

    At the states with |y| < ``refine_band`` × ``margin_cap``, the ``refine_top`` ego candidates with the highest
    worst case over the bound's finite candidates are refined: each plausible box's minimum of
    V_target(F(z, u_e, ·)) is searched by ``refine_steps`` sign-gradient steps from its worst vertex. The max–min
    is then the max of the refined worst cases and the best worst case of the other candidates (still a value
    attained in the bound), and the target is recomputed from it; a target is only ever lowered (the minimum of
    the old and the refined one). A row where V was NaN at a refined point keeps its target.

    Returns:
        The refined targets (B,) (``y`` itself where nothing is near the boundary).
    """
    from toolbox.synthesis.value_iteration import shaped_margin

    near = (y.abs() < settings.refine_band * settings.margin_cap).nonzero(as_tuple=True)[0]
    if near.numel() == 0:
        return y
    z = states[near]
    ego = ego_candidates(scenario, z)
    worst = minimax_grid(scenario, value_target, bound, z, ego, chunk_rows=settings.chunk_rows).worst_case  # (R, I)
    top = worst.topk(min(settings.refine_top, worst.shape[1]), dim=1)
    arange = torch.arange(z.shape[0], device=z.device)
    refined = []
    for j in range(top.indices.shape[1]):
        r = refine_worst(scenario, value_target, bound, z, ego[arange, top.indices[:, j]], steps=settings.refine_steps)
        refined.append(torch.where(r.nan, top.values[:, j], torch.minimum(r.value, top.values[:, j])))
    rest = worst.scatter(1, top.indices, float("-inf")).amax(dim=1)
    maxmin = torch.maximum(torch.stack(refined, dim=1).amax(dim=1), rest)
    g_s = shaped_margin(scenario.margin(z, check=False), settings.margin_cap)
    y_near = (1.0 - gamma) * g_s + gamma * torch.minimum(g_s, maxmin.to(g_s.dtype))
    out = y.clone()
    out[near] = torch.minimum(y[near], y_near.to(y.dtype))
    return out
