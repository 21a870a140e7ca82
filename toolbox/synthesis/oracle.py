"""An exact dynamic programme of the toolbox's own Bellman operator, for small declared games.

Value iteration (:mod:`toolbox.synthesis.value_iteration`) fits a network to the targets

    y(z) = (1 − γ) g_s(z) + γ min{ g_s(z), max_{u_e ∈ E(z)} min_{u_o ∈ Û(z)} V(F(z, u_e, u_o)) }

with g_s the shaped margin (:func:`~toolbox.synthesis.value_iteration.shaped_margin`), E(z) the ego candidates
(:func:`~toolbox.filters.maxmin.ego_candidates`) and Û(z) the vertices and centres of the plausible type boxes
(the ε_θ plausibility rule of the scenario's :meth:`~toolbox.scenarios.base.InteractionScenario.inferred_bound`,
with the belief update f_L inside F). Here the same operator is iterated on a grid instead of a network:

* the grid (:class:`OracleGrid`) has one axis per physical coordinate of z and one per binary hypothesis family
  (the belief of the family's second member; the first is one minus it), so a game with a 1-D ego, a 1-D
  opponent and two types is a 3-D grid;
* between the nodes V is multilinear, so V(F(z, u_e, u_o)) at a successor is the interpolation of the node
  values (successors outside the grid's box are clamped onto it, or see ``outside``);
* the successors, the candidates, their mask and g_s come from the scenario's lowered numerics, once, at the
  nodes (:meth:`~toolbox.scenarios.base.InteractionScenario.ego_successors`,
  :meth:`~toolbox.scenarios.base.InteractionScenario.opponent_successors`, the bound's ``candidates``), so the
  oracle reads the declaration and nothing else;
* :func:`solve_oracle` iterates to a fixed point for γ < 1, or, at γ = 1, for a finite number of steps to go:
  V_0 = g_s, V_k = y[V_{k−1}], so V_T is the value of the T-step game (the undiscounted value the filter's
  horizon asks for; γ < 1 is optimistic, V_γ ≥ V_1, because y is a convex combination).

Where the successors fall on nodes (a lattice game such as the corridor with its spacing) the interpolation is
exact and so is the oracle, up to the grid's edge; :meth:`OracleValue.edge_depth` tells, per state, for how many
iterations the edge did not enter its value.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from toolbox.filters.maxmin import ego_candidates
from toolbox.scenarios.base import InteractionScenario, OpponentBound
from toolbox.symbolic.boxes import box_vertices_and_centre
from toolbox.synthesis.value_iteration import shaped_margin

__all__ = ["OracleGrid", "OracleValue", "FixedTypeBound", "solve_oracle", "SHAPED_RANGE", "OUTSIDE", "SNAP"]

SNAP = 1e-9
"""A coordinate within this fraction of its cell from a node is on the node (float rounding of a lattice step)."""

SHAPED_RANGE = (-2.0, 1.0)
"""The range of the shaped margin g_s, and so of every value of the operator."""

OUTSIDE = ("clamp", "fail", "margin")
"""What a successor outside the grid's box is worth: its clamp onto the box (the default), the lowest value
(−2, a lower bound of the game's value) or its own g_s (an upper bound: every value is ≤ g_s)."""


def _axis(nodes, name: str) -> torch.Tensor:
    values = torch.as_tensor(np.asarray(nodes, dtype=np.float64))
    if values.ndim != 1 or values.numel() < 2 or not bool(torch.isfinite(values).all()):
        raise ValueError(f"{name} must be a 1-D array of at least 2 finite nodes, got shape {tuple(values.shape)}")
    if not bool((values[1:] > values[:-1]).all()):
        raise ValueError(f"{name} must be strictly increasing")
    return values


class OracleGrid:
    """A tensor-product grid over the physical state × the belief simplex of a scenario.

    Args:
        scenario: the game; its hypothesis families must have two members each when ``belief`` is given.
        physical: one 1-D array of nodes (strictly increasing, at least 2) per physical coordinate of z
            (``scenario.physical_dim`` of them, in the order of z).
        belief: one 1-D array of nodes in [0, 1] per hypothesis family: the belief of the family's second
            member (the first holds the rest). ``None``: the belief is not an axis; every node carries
            ``fixed_belief`` and successor beliefs are ignored, which is exact only where the value does not
            depend on the belief (a :class:`FixedTypeBound` and a margin that does not read b: the physical
            subgame of one type).
        fixed_belief: the belief part of z at every node when ``belief`` is None (default: uniform per family).

    Raises:
        ValueError: a wrong number of axes, an axis that is not strictly increasing, belief nodes outside
            [0, 1], a family that does not have two members, or a ``fixed_belief`` of the wrong size.
    """

    def __init__(self, scenario: InteractionScenario, physical: Sequence, belief: Sequence | None = None, *,
                 fixed_belief: Sequence[float] | None = None) -> None:
        hyp = scenario.system.hypotheses
        n_x, n_z = int(scenario.physical_dim), int(scenario.state_dim)
        if len(physical) != n_x:
            raise ValueError(f"physical must give one axis per physical coordinate ({n_x}), got {len(physical)}")
        axes = [_axis(nodes, f"physical[{i}]") for i, nodes in enumerate(physical)]
        coords = list(range(n_x))
        slices = hyp.family_slices()
        if belief is not None:
            if len(belief) != len(slices):
                raise ValueError(f"belief must give one axis per hypothesis family ({len(slices)}), got {len(belief)}")
            for f, (nodes, part) in enumerate(zip(belief, slices)):
                if part.stop - part.start != 2:
                    raise ValueError(f"belief axes need binary hypothesis families; family {hyp.family_names[f]!r} "
                                     f"has {part.stop - part.start} members")
                a = _axis(nodes, f"belief[{f}]")
                if float(a[0]) < 0.0 or float(a[-1]) > 1.0:
                    raise ValueError(f"belief[{f}] nodes must lie in [0, 1], got [{float(a[0])}, {float(a[-1])}]")
                axes.append(a)
                coords.append(n_x + part.start + 1)
            self.fixed_belief = None
        else:
            if fixed_belief is None:
                fixed = np.concatenate([np.full(s.stop - s.start, 1.0 / (s.stop - s.start)) for s in slices])
            else:
                fixed = np.asarray(fixed_belief, dtype=np.float64).reshape(-1)
            if fixed.shape != (hyp.belief_dim,):
                raise ValueError(f"fixed_belief must have {hyp.belief_dim} entries, got {fixed.shape}")
            self.fixed_belief = torch.as_tensor(fixed)
        self.scenario = scenario
        self.axes: list[torch.Tensor] = axes
        self.coordinates: tuple[int, ...] = tuple(coords)
        self.ego_dim = int(scenario.system.ego.state_dim)
        self.state_dim = n_z
        self.shape = tuple(int(a.numel()) for a in axes)
        strides = [1] * len(axes)
        for j in range(len(axes) - 2, -1, -1):
            strides[j] = strides[j + 1] * self.shape[j + 1]
        self.strides = tuple(strides)
        self.spacing = tuple(float((a[1:] - a[:-1]).max()) for a in axes)

    @property
    def size(self) -> int:
        """The number of nodes."""
        return int(np.prod(self.shape))

    @property
    def ndim(self) -> int:
        """The number of axes."""
        return len(self.axes)

    def states(self) -> torch.Tensor:
        """(size, n_z) float64: the node states, the last axis fastest (a family's first member is 1 − the axis)."""
        mesh = torch.meshgrid(*self.axes, indexing="ij")
        flat = [m.reshape(-1) for m in mesh]
        z = torch.zeros(self.size, self.state_dim, dtype=torch.float64)
        if self.fixed_belief is not None:
            z[:, self.scenario.physical_dim:] = self.fixed_belief
        for c, values in zip(self.coordinates, flat):
            z[:, c] = values
            if c >= self.scenario.physical_dim:  # a belief axis: the family's first member holds the rest
                z[:, c - 1] = 1.0 - values
        return z

    def locate(self, coordinate: torch.Tensor, axis: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The cell of ``coordinate`` (any shape) on ``axis``: its lower node's index, the fraction in [0, 1]
        towards the upper one (after clamping onto the axis; within :data:`SNAP` of 0 or 1 it is 0 or 1), and
        whether the coordinate lay outside."""
        nodes = self.axes[axis]
        c = coordinate.to(torch.float64)
        outside = (c < nodes[0]) | (c > nodes[-1])
        c = c.clamp(float(nodes[0]), float(nodes[-1]))
        lo = (torch.searchsorted(nodes, c.contiguous(), right=True) - 1).clamp(0, nodes.numel() - 2)
        frac = ((c - nodes[lo]) / (nodes[lo + 1] - nodes[lo])).clamp(0.0, 1.0)
        # within SNAP of a node (relative to the cell) is on it, as the lower corner of its cell where it can be:
        # a lattice game's float successors stay exact and read one corner
        up = frac > 1.0 - SNAP
        shift = up & (lo < nodes.numel() - 2)
        lo = torch.where(shift, lo + 1, lo)
        frac = torch.where(shift | (frac < SNAP), torch.zeros_like(frac), torch.where(up, torch.ones_like(frac), frac))
        return lo, frac, outside

    def corners(self, located: Sequence[tuple[torch.Tensor, torch.Tensor]], axes: Sequence[int]
                ) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """The 2^len(axes) cell corners of located points: (flat-index offset, weight) per corner pattern."""
        out = []
        for bits in itertools.product((0, 1), repeat=len(axes)):
            offset = torch.zeros_like(located[0][0]) if located else torch.zeros((), dtype=torch.long)
            weight = torch.ones_like(located[0][1]) if located else torch.ones((), dtype=torch.float64)
            for bit, (lo, frac), a in zip(bits, located, axes):
                offset = offset + (lo + bit) * self.strides[a]
                weight = weight * (frac if bit else 1.0 - frac)
            out.append((offset, weight))
        return out

    def interpolate(self, values: torch.Tensor, states: torch.Tensor) -> torch.Tensor:
        """The multilinear interpolant of node ``values`` (size,) at ``states`` (…, n_z), float64; states outside
        the box are clamped onto it (see :meth:`contains`)."""
        if values.shape != (self.size,):
            raise ValueError(f"values must have shape ({self.size},), got {tuple(values.shape)}")
        if states.shape[-1] != self.state_dim:
            raise ValueError(f"states must be (…, {self.state_dim}), got {tuple(states.shape)}")
        located = [self.locate(states[..., c], a)[:2] for a, c in enumerate(self.coordinates)]
        v = values.to(torch.float64)
        return sum((w * v[o] for o, w in self.corners(located, range(self.ndim)) if bool((w != 0).any())),
                   torch.zeros(states.shape[:-1], dtype=torch.float64))

    def contains(self, states: torch.Tensor) -> torch.Tensor:
        """(…,) bool: every grid coordinate of the state lies inside the box."""
        inside = torch.ones(states.shape[:-1], dtype=torch.bool)
        for a, c in enumerate(self.coordinates):
            inside &= ~self.locate(states[..., c], a)[2]
        return inside


class FixedTypeBound(OpponentBound):
    """The opponent's candidates of one fixed type θ: the vertices and centre of U_θ(x), whatever the belief.

    The physical subgame of the belief game (the type known), e.g. for a cross-check against a continuous-time
    HJI solver.

    Args:
        scenario: the game.
        type_index: the joint type θ, in [0, n_types).
    """

    def __init__(self, scenario: InteractionScenario, type_index: int) -> None:
        if isinstance(type_index, bool) or not isinstance(type_index, int) or not 0 <= type_index < scenario.n_types:
            raise ValueError(f"type_index must be an integer in [0, {scenario.n_types}), got {type_index!r}")
        self.scenario = scenario
        self.type_index = type_index

    def _box(self, states: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        types = torch.full((states.shape[0],), self.type_index, dtype=torch.long, device=states.device)
        return self.scenario.true_type_box(states, types)

    def candidates(self, states):
        low, high = self._box(states)
        points = box_vertices_and_centre(low, high)
        return points, torch.ones(points.shape[:2], dtype=torch.bool, device=states.device)

    def contains(self, states, actions):
        low, high = self._box(states)
        return ((actions >= low) & (actions <= high)).all(dim=-1)

    def boxes(self, states):
        low, high = self._box(states)
        return low[:, None], high[:, None], torch.ones(states.shape[0], 1, dtype=torch.bool, device=states.device)

    def describe(self) -> str:
        return f"the type box of joint type {self.type_index}"


@dataclass
class _Successors:
    """What the iteration reads, computed once at the nodes: the located successors, split into the ego axes
    (which depend on u_e only) and the others (u_o only), the opponent mask and g_s."""

    ego_located: list[tuple[torch.Tensor, torch.Tensor]]     # per ego axis: (size, I) index and fraction
    opp_located: list[tuple[torch.Tensor, torch.Tensor]]     # per other axis: (size, K)
    ego_axes: list[int]
    opp_axes: list[int]
    ego_outside: torch.Tensor                                # (size, I) bool
    opp_outside: torch.Tensor                                # (size, K) bool
    mask: torch.Tensor                                       # (size, K) bool: valid opponent candidates
    g_s: torch.Tensor                                        # (size,) float64
    pair_margin: torch.Tensor | None                         # (size, I, K) g_s of the successors ("margin")
    n_ego: int
    n_opponent: int
    corners: dict = field(default_factory=dict)                # per block of nodes: the corners its pairs read


def _successors(grid: OracleGrid, bound: OpponentBound, outside: str, chunk_nodes: int) -> _Successors:
    sc = grid.scenario
    nodes = grid.states().to(sc.dtype)
    ne = grid.ego_dim
    with torch.no_grad():
        cands, mask = bound.candidates(nodes)                      # (N, K, m_o), (N, K)
        E = ego_candidates(sc, nodes)                              # (N, I, m_e)
        N, I, K = nodes.shape[0], E.shape[1], cands.shape[1]
        ego_next = sc.ego_successors(nodes[:, None, :].expand(N, I, -1).reshape(N * I, -1),
                                     E.reshape(N * I, -1)).reshape(N, I, ne)
        opp_next = sc.opponent_successors(nodes[:, None, :].expand(N, K, -1).reshape(N * K, -1),
                                          cands.reshape(N * K, -1)).reshape(N, K, -1)
        g_s = shaped_margin(sc.margin(nodes, check=False)).to(torch.float64)
    for name, t in (("ego successors", ego_next), ("opponent successors", opp_next), ("the margin", g_s)):
        bad = ~torch.isfinite(t)
        if t is opp_next:
            bad = bad & mask[..., None]
        if bool(bad.any()):
            raise ValueError(f"the oracle's {name} are not finite at {int(bad.reshape(bad.shape[0], -1).any(1).sum())} "
                             "nodes; check the scenario's numerics on the grid's box")
    ego_axes = [a for a, c in enumerate(grid.coordinates) if c < ne]
    opp_axes = [a for a, c in enumerate(grid.coordinates) if c >= ne]
    ego_loc, opp_loc = [], []
    ego_out = torch.zeros(N, I, dtype=torch.bool)
    opp_out = torch.zeros(N, K, dtype=torch.bool)
    for a in ego_axes:
        lo, frac, out = grid.locate(ego_next[..., grid.coordinates[a]], a)
        ego_loc.append((lo, frac))
        ego_out |= out
    for a in opp_axes:
        lo, frac, out = grid.locate(opp_next[..., grid.coordinates[a] - ne], a)
        opp_loc.append((lo, frac))
        opp_out |= out
    opp_out &= mask
    pair_margin = None
    if outside == "margin":
        pair_margin = torch.empty(N, I, K, dtype=torch.float64)
        for s in range(0, N, chunk_nodes):
            e, o = ego_next[s:s + chunk_nodes], opp_next[s:s + chunk_nodes]
            n = e.shape[0]
            pairs = torch.cat([e[:, :, None, :].expand(n, I, K, -1), o[:, None, :, :].expand(n, I, K, -1)], -1)
            with torch.no_grad():
                pair_margin[s:s + n] = shaped_margin(sc.margin(pairs.reshape(n * I * K, -1), check=False)
                                                     ).reshape(n, I, K).to(torch.float64)
    return _Successors(ego_loc, opp_loc, ego_axes, opp_axes, ego_out, opp_out, mask, g_s, pair_margin, I, K)


def _table(grid: OracleGrid, succ: _Successors, values: torch.Tensor, rows: slice, outside: str) -> torch.Tensor:
    """V(F(z, u_e^i, u_o^k)) interpolated, (n, I, K) for the nodes ``rows``; +inf at invalid candidates."""
    key = (rows.start, rows.stop)
    if key not in succ.corners:  # the cell corners the pairs read, computed once per block of nodes
        ego = grid.corners([(lo[rows], fr[rows]) for lo, fr in succ.ego_located], succ.ego_axes)
        opp = grid.corners([(lo[rows], fr[rows]) for lo, fr in succ.opp_located], succ.opp_axes)
        # a corner no pair reads (a lattice game's upper ones) is left out
        succ.corners[key] = ([(o, w) for o, w in ego if bool((w != 0).any())],
                             [(o, w) for o, w in opp if bool((w != 0).any())])
    ego, opp = succ.corners[key]
    mask = succ.mask[rows]
    n = mask.shape[0]
    table = torch.zeros(n, succ.n_ego, succ.n_opponent, dtype=torch.float64)
    for oe, we in ego:
        oe, we = oe.expand(n, succ.n_ego), we.expand(n, succ.n_ego)
        for oo, wo in opp:
            oo, wo = oo.expand(n, succ.n_opponent), wo.expand(n, succ.n_opponent)
            table += we[:, :, None] * wo[:, None, :] * values[oe[:, :, None] + oo[:, None, :]]
    if outside != "clamp":
        out = succ.ego_outside[rows][:, :, None] | succ.opp_outside[rows][:, None, :]
        if outside == "fail":
            table = torch.where(out, torch.full_like(table, SHAPED_RANGE[0]), table)
        else:
            assert succ.pair_margin is not None
            table = torch.where(out, succ.pair_margin[rows], table)
    return torch.where(mask[:, None, :], table, torch.full_like(table, math.inf))


@dataclass
class OracleValue:
    """The oracle's value on its grid, and the multilinear interpolant of it.

    Attributes:
        grid: the grid.
        values: (size,) float64 node values.
        gamma: γ of the operator.
        iterations: how many times the operator was applied (the steps to go, at γ = 1 with a horizon).
        residual: the sup-norm change of the last iteration (0 at a finite horizon's exact count, if unchanged).
        converged: the change fell to the tolerance (always True at γ = 1 with a horizon: V_T is the answer).
        outside: what successors outside the box were worth (:data:`OUTSIDE`).
        history: the sup-norm change of every iteration.
        stages: with ``keep_stages``, V_0 = g_s, …, V_iterations at the nodes, (iterations + 1, size); else None.
    """

    grid: OracleGrid
    values: torch.Tensor
    gamma: float
    iterations: int
    residual: float
    converged: bool
    outside: str
    history: list[float] = field(default_factory=list)
    stages: torch.Tensor | None = None
    _successors: _Successors | None = field(default=None, repr=False)
    _depth: torch.Tensor | None = field(default=None, repr=False)
    _chunk_nodes: int = 32768

    def __call__(self, states: torch.Tensor) -> torch.Tensor:
        """V(z) at ``states`` (…, n_z), in the states' dtype (interpolated; clamped onto the box)."""
        return self.grid.interpolate(self.values, states.detach().cpu()).to(states.dtype).to(states.device)

    def stage(self, steps: int) -> Callable[[torch.Tensor], torch.Tensor]:
        """The interpolant of V_steps (the value with ``steps`` to go), if the stages were kept."""
        if self.stages is None:
            raise ValueError("stage() needs solve_oracle(..., keep_stages=True)")
        if not 0 <= steps <= self.iterations:
            raise ValueError(f"steps must lie in [0, {self.iterations}], got {steps}")
        values = self.stages[steps]
        return lambda states: self.grid.interpolate(values, states.detach().cpu()).to(states.dtype)

    def apply(self, values: torch.Tensor | None = None) -> torch.Tensor:
        """One application of the operator to node ``values`` (default: the oracle's), (size,) float64."""
        assert self._successors is not None
        return _apply(self.grid, self._successors, self.values if values is None else values, self.gamma,
                      self.outside, self._chunk_nodes)

    def node_depth(self) -> torch.Tensor:
        """(size,) int: per node, the number of iterations for which the grid's edge did not enter its value
        (a successor of it, or of a node it read, left the box; ``iterations + 1`` where the edge never did)."""
        if self._depth is None:
            assert self._successors is not None
            succ, grid = self._successors, self.grid
            touched = ((succ.ego_outside.any(1)) | (succ.opp_outside.any(1))).to(torch.float64)
            depth = torch.full((grid.size,), self.iterations + 1, dtype=torch.long)
            depth[touched > 0] = 0
            for j in range(1, self.iterations + 1):
                reads = torch.zeros(grid.size, dtype=torch.float64)
                for s in range(0, grid.size, self._chunk_nodes):
                    rows = slice(s, min(s + self._chunk_nodes, grid.size))
                    t = _table(grid, succ, touched, rows, "clamp")
                    t = torch.where(torch.isinf(t), torch.zeros_like(t), t)
                    reads[rows] = t.amax(dim=(1, 2))
                new = (reads > 0) & (touched == 0)
                depth[new] = j
                touched = torch.where(new, torch.ones_like(touched), touched)
                if not bool(new.any()):
                    break
            self._depth = depth
        return self._depth

    def edge_depth(self, states: torch.Tensor) -> torch.Tensor:
        """(…,) int: for how many iterations the grid's edge did not enter V at ``states`` (the least
        :meth:`node_depth` of the cell corners it reads; 0 outside the box)."""
        depth = self.node_depth().to(torch.float64)
        grid = self.grid
        located = [grid.locate(states[..., c].detach().cpu(), a) for a, c in enumerate(grid.coordinates)]
        least = torch.full(states.shape[:-1], math.inf, dtype=torch.float64)
        for offset, weight in grid.corners([(lo, fr) for lo, fr, _ in located], range(grid.ndim)):
            least = torch.where(weight > 0, torch.minimum(least, depth[offset]), least)
        outside = torch.zeros(states.shape[:-1], dtype=torch.bool)
        for _, _, out in located:
            outside |= out
        return torch.where(outside, torch.zeros_like(least), least).to(torch.long)

    def straddles(self, states: torch.Tensor) -> torch.Tensor:
        """(…,) bool: the cell corners V at ``states`` reads disagree in sign, so the interpolated sign is not the
        grid's to decide (e.g. within one cell of the jump of g_s at g = 0). Pass them as undecided to
        :func:`~toolbox.synthesis.sign_errors.sign_errors` (``tolerance=torch.where(straddles, inf, 0)``)."""
        grid = self.grid
        located = [grid.locate(states[..., c].detach().cpu(), a)[:2] for a, c in enumerate(grid.coordinates)]
        low = torch.full(states.shape[:-1], math.inf, dtype=torch.float64)
        high = torch.full(states.shape[:-1], -math.inf, dtype=torch.float64)
        for offset, weight in grid.corners(located, range(grid.ndim)):
            v = self.values[offset]
            low = torch.where(weight > 0, torch.minimum(low, v), low)
            high = torch.where(weight > 0, torch.maximum(high, v), high)
        return (low < 0) & (high >= 0)

    def edge_error_bound(self, states: torch.Tensor) -> torch.Tensor:
        """(…,) float64: a bound on how far the grid's edge moved V at ``states``: 0 where it never entered,
        3 γ^depth at γ < 1 (the operator is a γ-contraction and values lie in [−2, 1]), else 3.
        It does not bound the interpolation error between nodes (compare two resolutions for that)."""
        depth = self.edge_depth(states).to(torch.float64)
        width = SHAPED_RANGE[1] - SHAPED_RANGE[0]
        never = depth >= self.iterations
        if self.gamma < 1.0:
            bound = width * torch.pow(torch.tensor(self.gamma, dtype=torch.float64), depth)
        else:
            bound = torch.full_like(depth, width)
        return torch.where(never, torch.zeros_like(bound), bound)


def _apply(grid: OracleGrid, succ: _Successors, values: torch.Tensor, gamma: float, outside: str,
           chunk_nodes: int) -> torch.Tensor:
    out = torch.empty(grid.size, dtype=torch.float64)
    for s in range(0, grid.size, chunk_nodes):
        rows = slice(s, min(s + chunk_nodes, grid.size))
        maxmin = _table(grid, succ, values, rows, outside).amin(dim=2).amax(dim=1)
        g_s = succ.g_s[rows]
        out[rows] = (1.0 - gamma) * g_s + gamma * torch.minimum(g_s, maxmin)
    return out


def _resolve_bound(scenario: InteractionScenario, bound, thresholds) -> OpponentBound:
    if isinstance(bound, OpponentBound):
        if thresholds is not None:
            raise ValueError("thresholds apply to bound='inferred' only; the given OpponentBound has its own")
        return bound
    if bound == "inferred":
        return scenario.inferred_bound(thresholds)
    if bound == "full":
        if thresholds is not None:
            raise ValueError("thresholds apply to bound='inferred' only, not 'full'")
        return scenario.full_bound()
    raise ValueError(f"bound must be 'inferred', 'full' or an OpponentBound, got {bound!r}")


def solve_oracle(
    scenario: InteractionScenario,
    grid: OracleGrid,
    *,
    gamma: float = 1.0,
    horizon: int | None = None,
    bound: str | OpponentBound = "inferred",
    thresholds=None,
    outside: str = "clamp",
    tolerance: float = 1e-9,
    max_iterations: int = 10_000,
    keep_stages: bool = False,
    chunk_nodes: int = 32768,
    progress: bool = True,
) -> OracleValue:
    """Iterate the toolbox's Bellman operator on ``grid``: V_0 = g_s, V_k = (1−γ) g_s + γ min(g_s, maxmin V_{k−1}).

    Args:
        scenario: the game (its lowered numerics give the successors, E(z), Û(z) and g).
        grid: an :class:`OracleGrid` of ``scenario``.
        gamma: γ ∈ (0, 1]. At γ = 1 with a ``horizon`` the result is the value of the ``horizon``-step game.
        horizon: apply the operator exactly this many times (the steps to go); None: to the fixed point (the
            sup-norm change at most ``tolerance``; at γ = 1 the undiscounted infinite-horizon value).
        bound: "inferred" (Û(z), as BeliefSF's value iteration), "full" (D, the physical baseline's) or any
            :class:`~toolbox.scenarios.base.OpponentBound` (e.g. a :class:`FixedTypeBound`).
        thresholds: the plausibility thresholds ε_θ of "inferred" (default: the scenario's).
        outside: what a successor outside the box is worth, one of :data:`OUTSIDE`.
        tolerance: the fixed point's stopping rule (sup-norm change of one iteration).
        max_iterations: a cap when ``horizon`` is None (the result then says ``converged=False``).
        keep_stages: keep every V_k (for time-to-go studies).
        chunk_nodes: nodes per block of the interpolation.
        progress: show a progress bar.

    Returns:
        The :class:`OracleValue`.

    Raises:
        ValueError: a bad γ, horizon, bound, outside, tolerance or grid; successors that are not finite.
    """
    from tqdm.auto import tqdm

    if not isinstance(grid, OracleGrid) or grid.scenario is not scenario:
        raise ValueError("grid must be an OracleGrid built on the same scenario")
    if isinstance(gamma, bool) or not isinstance(gamma, (int, float)) or not 0.0 < float(gamma) <= 1.0:
        raise ValueError(f"gamma must lie in (0, 1], got {gamma!r}")
    if horizon is not None and (isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer))
                                or horizon < 0):
        raise ValueError(f"horizon must be a non-negative integer or None, got {horizon!r}")
    if outside not in OUTSIDE:
        raise ValueError(f"outside must be one of {OUTSIDE}, got {outside!r}")
    if not (tolerance >= 0 and math.isfinite(tolerance)):
        raise ValueError(f"tolerance must be non-negative and finite, got {tolerance!r}")
    if isinstance(max_iterations, bool) or not isinstance(max_iterations, int) or max_iterations < 1:
        raise ValueError(f"max_iterations must be a positive integer, got {max_iterations!r}")
    if isinstance(chunk_nodes, bool) or not isinstance(chunk_nodes, int) or chunk_nodes < 1:
        raise ValueError(f"chunk_nodes must be a positive integer, got {chunk_nodes!r}")
    gamma = float(gamma)
    succ = _successors(grid, _resolve_bound(scenario, bound, thresholds), outside, chunk_nodes)
    values = succ.g_s.clone()
    stages = [values] if keep_stages else None
    history: list[float] = []
    total = int(horizon) if horizon is not None else max_iterations
    bar = tqdm(total=total, desc=f"oracle γ={gamma:g} ({grid.size} nodes)", unit="it", disable=not progress)
    converged = horizon is not None
    for _ in range(total):
        new = _apply(grid, succ, values, gamma, outside, chunk_nodes)
        change = float((new - values).abs().max())
        values = new
        history.append(change)
        if stages is not None:
            stages.append(values)
        bar.update(1)
        bar.set_postfix(change=f"{change:.2e}", refresh=False)
        if horizon is None and change <= tolerance:
            converged = True
            break
    bar.close()
    return OracleValue(grid=grid, values=values, gamma=gamma, iterations=len(history),
                       residual=history[-1] if history else 0.0, converged=converged, outside=outside,
                       history=history, stages=torch.stack(stages) if stages is not None else None,
                       _successors=succ, _chunk_nodes=chunk_nodes)
