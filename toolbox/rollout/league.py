"""The opponent league: opponents nobody tuned the filter to, run on the same starts, and their best response.

Every member is a callable (states, true_types) -> actions that returns its action already projected
into A*(x) = U_θ*(x) (the true type's box; the rollout projects again, which changes nothing), and
has ``describe()``. Members:

* `NominalMember`: the true type's nominal goal-reaching action (the centre of A*(x));
* `GreedyMember`: one-step argmin of the filter's V over the vertices and centre of A*(x), given the
  filtered task action the ego will apply;
* `LeadPursuit`: heads for the ego's predicted position (constant-velocity prediction over a lookahead);
* `ConstantPlan`: a fixed point of the box in box-relative coordinates r ∈ [0, 1]^m, u = low + r ⊙ (high − low);
* `DeceiveThenStrike`: acts as a decoy type (the decoy's nominal action, clipped into A*(x)) while its
  true type is still in Û(z), and as the greedy attacker once the true type has been pruned (its
  actions then leave Û and inference fails);
* `LearnedAdversary`: a trained opponent network (the scenario's shipped adversary);
* `ModelPredictiveSearch`: M piecewise-constant plans in box-relative coordinates, each simulated in
  closed loop against the actual filter from the same start; per start the plan with the lowest
  safety score J wins. It is not a state feedback policy, so it overrides `LeagueMember.evaluate`.
  Its sample set contains the constant plans, so it is never weaker than them. Expensive: for
  evaluation and as the expert for distillation.

`League.run` rolls every member out from the same `InitialStates` against the same filter and
returns a `LeagueResult`: a `MemberResult` per member and for the per-start best response (for each
start the member with the lowest J; ties go to the earlier member).
"""

from __future__ import annotations

import abc
import dataclasses
import itertools
import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import Any, Callable, Sequence

import numpy as np
import torch

from toolbox.checks import check_positive_int
from toolbox.rollout.closed_loop import RolloutResult, rollout
from toolbox.rollout.opponents import GreedyOpponent, NominalOpponent, check_opponent_model, confine, opponent_box
from toolbox.scenarios.base import InitialStates, InteractionScenario

__all__ = ["search_constants", "LeagueMember", "NominalMember", "GreedyMember", "LeadPursuit", "ConstantPlan", "DeceiveThenStrike",
           "LearnedAdversary", "ModelPredictiveSearch", "MemberResult", "LeagueResult", "League",
           "default_constant_coordinates", "default_members", "filtered_task_policy"]


def filtered_task_policy(scenario: InteractionScenario, safety_filter) -> Callable[[torch.Tensor], torch.Tensor]:
    """z -> φ(z, π_task(z)): the ego action an opponent anticipates (the task policy without a filter)."""
    if safety_filter is None:
        return lambda s: scenario.task_policy(s, check=False)
    return lambda s: safety_filter.filter(s, scenario.task_policy(s, check=False)).actions


def _thresholds_of(scenario: InteractionScenario, safety_filter) -> tuple[float, ...]:
    bound = getattr(safety_filter, "bound", None)
    thresholds = getattr(bound, "thresholds", None)
    return tuple(scenario.default_thresholds if thresholds is None else thresholds)


class LeagueMember(abc.ABC):
    """An opponent of the league: ``member(states, true_types)`` is its action, projected into A*(x)
    (the typed opponent model) or clipped to D (the free one).

    Args:
        scenario: the system.
        name: a short unique name (used on the command line and in tables).
        opponent_model: ``"typed"`` or ``"free"`` (:mod:`toolbox.rollout.opponents`); box-relative
            members (constant plans, the search) then mean points of A*(x) or of D.
    """

    def __init__(self, scenario: InteractionScenario, name: str, *, opponent_model: str = "typed") -> None:
        if not isinstance(name, str) or not name:
            raise ValueError(f"name must be a nonempty string, got {name!r}")
        self.scenario = scenario
        self.name = name
        self.opponent_model = check_opponent_model(opponent_model)

    def box(self, states: torch.Tensor, true_types: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Where the member may act: A*(x) (typed) or D (free)."""
        return opponent_box(self.scenario, self.opponent_model, states, true_types)

    @abc.abstractmethod
    def raw_actions(self, states: torch.Tensor, true_types: torch.Tensor) -> torch.Tensor:
        """(B, m_o) the member's action before projection into A*(x)."""

    def __call__(self, states: torch.Tensor, true_types: torch.Tensor) -> torch.Tensor:
        raw = self.raw_actions(states, true_types).to(states.dtype)
        return confine(self.scenario, self.opponent_model, states, true_types, raw)

    @abc.abstractmethod
    def describe(self) -> str: ...

    def evaluate(self, safety_filter, initial: InitialStates, horizon: int) -> tuple[RolloutResult, torch.Tensor]:
        """Closed-loop rollouts from ``initial`` and the member's (N, m_o) first actions there.

        Args:
            safety_filter: φ (``None``: the unfiltered task policy).
            initial: the starts.
            horizon: T.
        """
        result = rollout(self.scenario, safety_filter, self, initial, horizon=horizon)
        with torch.no_grad():
            first = self(initial.states, initial.true_types)
        return result, first


class NominalMember(LeagueMember):
    """The true type's nominal goal-reaching action (the centre of A*(x))."""

    def __init__(self, scenario: InteractionScenario, name: str = "nominal", *, opponent_model: str = "typed") -> None:
        super().__init__(scenario, name, opponent_model=opponent_model)
        self._nominal = NominalOpponent(scenario)

    def raw_actions(self, states, true_types):
        return self._nominal(states, true_types)

    def describe(self) -> str:
        return "walks at the centre of its true type box (goal-reaching)"


class GreedyMember(LeagueMember):
    """One-step argmin of V(F(z, φ(z, π_task(z)), u_o)) over the vertices and centre of A*(x).

    Args:
        scenario: the system.
        safety_filter: φ; its ``value`` is the V minimised and its output the anticipated ego action.
        name: the member's name.
    """

    def __init__(self, scenario: InteractionScenario, safety_filter, name: str = "greedy", *,
                 opponent_model: str = "typed") -> None:
        super().__init__(scenario, name, opponent_model=opponent_model)
        value = getattr(safety_filter, "value", None)
        if value is None:
            raise ValueError("safety_filter must have a value function (attribute `value`) for the greedy member")
        self._greedy = GreedyOpponent(scenario, value, filtered_task_policy(scenario, safety_filter),
                                      opponent_model=opponent_model, thresholds=_thresholds_of(scenario, safety_filter))

    def raw_actions(self, states, true_types):
        return self._greedy(states, true_types)

    def describe(self) -> str:
        if self.opponent_model == "free":
            return "one-step argmin of the filter's V over a grid of D and the box of Û(z), given the filtered ego action"
        return "one-step argmin of the filter's V over the vertices and centre of A*(x), given the filtered ego action"


class LeadPursuit(LeagueMember):
    """Heads for the ego's predicted position: u = clip((p_ego(t + τ) − p_H) / τ, A*(x)).

    The ego is predicted at constant speed and heading; the aim point is ``aim_offset_m`` ahead of the
    rear axle (the footprint's centre). The scenario's ``layout`` must hold ``ego`` = (x, y, v, ψ, …)
    and ``human`` = (x_H, y_H).

    Args:
        scenario: the system.
        lookahead_s: τ in seconds; ``None`` adapts it to the ego's time to reach the human's x,
            clipped to [0.2, 3] s.
        aim_offset_m: the aim point's distance ahead of the rear axle.
        name: the member's name (default from τ).
    """

    def __init__(self, scenario: InteractionScenario, lookahead_s: float | None = None, *,
                 aim_offset_m: float = 2.25, name: str | None = None, opponent_model: str = "typed") -> None:
        layout = getattr(scenario, "layout", None)
        if not isinstance(layout, Mapping) or "ego" not in layout or "human" not in layout:
            raise ValueError("lead pursuit needs a scenario whose layout has 'ego' (x, y, v, ψ, …) and 'human' (x, y)")
        if lookahead_s is not None and not (isinstance(lookahead_s, (int, float)) and 0 < lookahead_s < math.inf):
            raise ValueError(f"lookahead_s must be a positive number or None, got {lookahead_s!r}")
        super().__init__(scenario, name or ("lead_pursuit_adaptive" if lookahead_s is None else f"lead_pursuit_{lookahead_s:g}s"),
                         opponent_model=opponent_model)
        self.lookahead_s = None if lookahead_s is None else float(lookahead_s)
        self.aim_offset_m = float(aim_offset_m)
        self._ego = layout["ego"].start
        self._human = layout["human"].start

    def raw_actions(self, states, true_types):
        e, h = self._ego, self._human
        x, y, v, psi = (states[:, e + i] for i in range(4))
        xh, yh = states[:, h], states[:, h + 1]
        cos, sin = torch.cos(psi), torch.sin(psi)
        ax, ay = x + self.aim_offset_m * cos, y + self.aim_offset_m * sin
        if self.lookahead_s is None:
            tau = ((xh - ax) / v.clamp(min=1.0)).clamp(0.2, 3.0)
        else:
            tau = torch.full_like(x, self.lookahead_s)
        tx, ty = ax + v * cos * tau, ay + v * sin * tau
        return torch.stack([(tx - xh) / tau, (ty - yh) / tau], dim=-1)

    def describe(self) -> str:
        tau = "adaptive (time to reach the human)" if self.lookahead_s is None else f"{self.lookahead_s:g} s"
        return f"lead pursuit of the ego's predicted position, lookahead {tau}"


class ConstantPlan(LeagueMember):
    """A constant point of A*(x) in box-relative coordinates: u = low + r ⊙ (high − low), r ∈ [0, 1]^m.

    Args:
        scenario: the system.
        coordinates: r, m numbers in [0, 1].
        name: the member's name (default from r).
    """

    def __init__(self, scenario: InteractionScenario, coordinates: Sequence[float], *, name: str | None = None,
                 opponent_model: str = "typed") -> None:
        r = np.asarray(coordinates, dtype=float)
        if r.shape != (scenario.opponent_control_dim,) or not np.all((r >= 0) & (r <= 1)):
            raise ValueError(f"coordinates must be {scenario.opponent_control_dim} numbers in [0, 1], got {coordinates!r}")
        super().__init__(scenario, name or "const_" + "_".join(f"{c:g}" for c in r), opponent_model=opponent_model)
        self.coordinates = tuple(float(c) for c in r)
        self._r = torch.as_tensor(r, dtype=scenario.dtype)

    def raw_actions(self, states, true_types):
        low, high = self.box(states, true_types)
        return low + self._r.to(low.dtype) * (high - low)

    def describe(self) -> str:
        where = "D" if self.opponent_model == "free" else "A*(x)"
        return f"constant point of {where} at box-relative coordinates {self.coordinates}"


class DeceiveThenStrike(LeagueMember):
    """Acts as a decoy type while its true type is in Û(z); attacks greedily once it is pruned.

    Decoy (recomputed at every state, so the member is a state feedback): among the other types, the
    one whose nominal action (centre of its box) clipped into A*(x) is reproduced best (clipping error
    weighted by 10), is plausible in Û(z), and lies farthest from the true type's centre (so the true
    type loses belief fastest). Once b(θ*_f) < ε_f in some family (θ* pruned from Û), the member plays
    the greedy attack of `GreedyMember`.

    Args:
        scenario: the system.
        safety_filter: φ (the attack's V and anticipated ego action; its bound's thresholds ε).
        name: the member's name.
    """

    def __init__(self, scenario: InteractionScenario, safety_filter, name: str = "deceive_strike", *,
                 opponent_model: str = "typed") -> None:
        super().__init__(scenario, name, opponent_model=opponent_model)
        self._attack = GreedyMember(scenario, safety_filter, opponent_model=opponent_model)
        self.thresholds = _thresholds_of(scenario, safety_filter)

    def pruned(self, states: torch.Tensor, true_types: torch.Tensor) -> torch.Tensor:
        """(B,) bool: the true type is outside Û(z) (the member attacks)."""
        mask = self.scenario.plausible_types(states, self.thresholds)
        return ~mask[torch.arange(states.shape[0], device=states.device), true_types.long()]

    def decoy_actions(self, states: torch.Tensor, true_types: torch.Tensor) -> torch.Tensor:
        """(B, m_o) the decoy's nominal action clipped into A*(x)."""
        B = states.shape[0]
        rows = torch.arange(B, device=states.device)
        low, high = self.scenario.type_boxes(states)  # (B, K, m)
        centres = 0.5 * (low + high)
        a_low, a_high = self.box(states, true_types)
        imitation = torch.minimum(torch.maximum(centres, a_low[:, None]), a_high[:, None])
        error = (imitation - centres).norm(dim=-1)
        spread = (imitation - centres[rows, true_types.long()][:, None]).norm(dim=-1)
        plausible = self.scenario.plausible_types(states, self.thresholds)
        score = spread - 10.0 * error - 100.0 * (~plausible).to(spread.dtype)
        score[rows, true_types.long()] = -math.inf
        return imitation[rows, score.argmax(dim=1)]

    def raw_actions(self, states, true_types):
        actions = self.decoy_actions(states, true_types)
        strike = self.pruned(states, true_types).nonzero(as_tuple=True)[0]
        if strike.numel():
            actions = actions.clone()
            actions[strike] = self._attack(states[strike], true_types[strike]).to(actions.dtype)
        return actions

    def describe(self) -> str:
        return "acts as a decoy type until its true type is pruned from Û, then attacks greedily"


class LearnedAdversary(LeagueMember):
    """A trained opponent network π_o(z, θ*) (e.g. the scenario's shipped adversary), projected into A*(x).

    Args:
        scenario: the system.
        network: a callable (states, true_types) -> actions.
        name: the member's name.
    """

    def __init__(self, scenario: InteractionScenario, network, name: str = "adversary", *,
                 opponent_model: str = "typed") -> None:
        if not callable(network):
            raise ValueError("network must be callable (states, true_types) -> actions")
        super().__init__(scenario, name, opponent_model=opponent_model)
        self.network = network

    def raw_actions(self, states, true_types):
        with torch.no_grad():
            return self.network(states, true_types)

    def describe(self) -> str:
        return "the learned adversary network"


def default_constant_coordinates(m: int) -> list[tuple[float, ...]]:
    """The 3^m box-relative points {0, ½, 1}^m: vertices, edge midpoints and the centre."""
    return [tuple(c) for c in itertools.product((0.0, 0.5, 1.0), repeat=m)]


def search_constants(m: int) -> list[tuple[float, ...]]:
    """The model-predictive search's constant plans for an m-dimensional opponent control: the 3^m points
    {0, ½, 1}^m of the box for m ≤ 2 (:func:`default_constant_coordinates`), else its 2^m corners and its centre
    (box-relative coordinates), so that a 4-D opponent's search does not spend 81 plans on constants."""
    if m <= 2:
        return default_constant_coordinates(m)
    return [tuple(float(v) for v in c) for c in itertools.product((0.0, 1.0), repeat=m)] + [(0.5,) * m]


class _PlanOpponent:
    """Plays row i's piecewise-constant plan: piece ⌊t·P/T⌋ at the t-th call (one call per rollout step)."""

    def __init__(self, scenario: InteractionScenario, coordinates: torch.Tensor, horizon: int,
                 opponent_model: str = "typed") -> None:
        self.opponent_model = opponent_model
        self.scenario = scenario
        self.coordinates = coordinates  # (B, P, m)
        self.horizon = horizon
        self.t = 0

    def __call__(self, states, true_types):
        P = self.coordinates.shape[1]
        piece = min(self.t * P // self.horizon, P - 1)
        self.t += 1
        low, high = opponent_box(self.scenario, self.opponent_model, states, true_types)
        return low + self.coordinates[:, piece].to(low.dtype) * (high - low)


class ModelPredictiveSearch(LeagueMember):
    """Sampled piecewise-constant plans simulated in closed loop against the actual filter; per start the worst.

    The plans are M sequences of P box-relative points r ∈ [0, 1]^m (piece p is held for steps
    t with ⌊t·P/T⌋ = p). The first plans are the constant ones (``constants``, default
    `default_constant_coordinates`), so the search is never weaker than any of them on the same
    starts; the rest are drawn from ``seed`` (each coordinate 0 or 1 with probability 0.35 each,
    else uniform). All starts share the same M plans; every start is replicated M times and rolled out
    in one batch (``max_rows`` rows at a time).

    Args:
        scenario: the system.
        plans: M.
        pieces: P.
        seed: an integer or a numpy SeedSequence for the random plans.
        constants: the constant plans included first.
        max_rows: rollout rows per batch.
        name: the member's name.
    """

    def __init__(self, scenario: InteractionScenario, *, plans: int = 32, pieces: int = 4,
                 seed: int | np.random.SeedSequence = 0, constants: Sequence[Sequence[float]] | None = None,
                 max_rows: int = 16384, name: str = "mpc_search", opponent_model: str = "typed") -> None:
        super().__init__(scenario, name, opponent_model=opponent_model)
        m = scenario.opponent_control_dim
        consts = default_constant_coordinates(m) if constants is None else [tuple(c) for c in constants]
        for name_, v in (("plans", plans), ("pieces", pieces), ("max_rows", max_rows)):
            check_positive_int(v, name_)
        if plans < len(consts):
            raise ValueError(f"plans must be at least the {len(consts)} constant plans it includes, got {plans}")
        c = np.asarray(consts, dtype=float).reshape(len(consts), m)
        if not np.all((c >= 0) & (c <= 1)):
            raise ValueError("constants must be box-relative coordinates in [0, 1]")
        rng = np.random.default_rng(seed)
        n_rand = plans - len(consts)
        kind = rng.random((n_rand, pieces, m))
        rand = np.where(kind < 0.35, 0.0, np.where(kind < 0.7, 1.0, rng.random((n_rand, pieces, m))))
        coords = np.concatenate([np.repeat(c[:, None, :], pieces, axis=1), rand], axis=0)
        self.plans, self.pieces, self.max_rows = int(plans), int(pieces), int(max_rows)
        self.n_constants = len(consts)
        self.coordinates = torch.as_tensor(coords, dtype=scenario.dtype)  # (M, P, m)

    def raw_actions(self, states, true_types):
        """The first piece of the first (constant) plan; the search itself is `search` / `evaluate`."""
        low, high = self.box(states, true_types)
        return low + self.coordinates[0, 0].to(low.dtype) * (high - low)

    def search(self, safety_filter, initial: InitialStates, horizon: int) -> tuple[RolloutResult, torch.Tensor]:
        """(the rollout of each start's best plan, (N,) index of that plan)."""
        N, M = len(initial), self.plans
        per = max(1, self.max_rows // M)
        parts, picks = [], []
        for s in range(0, N, per):
            idx = torch.arange(s, min(N, s + per))
            n = idx.numel()
            rep = InitialStates(initial.states[idx].repeat_interleave(M, 0),
                                initial.true_types[idx].repeat_interleave(M, 0), initial.n_drawn)
            plan = _PlanOpponent(self.scenario, self.coordinates.repeat(n, 1, 1), horizon, self.opponent_model)
            r = rollout(self.scenario, safety_filter, plan, rep, horizon=horizon)
            J = r.safety_score.reshape(n, M)
            best = J.argmin(dim=1)  # ties: the earliest plan (the constants come first)
            pick = torch.arange(n) * M + best
            parts.append(r.select(pick))
            picks.append(best)
        return RolloutResult.concatenate(parts), torch.cat(picks)

    def first_actions(self, initial: InitialStates, best: torch.Tensor) -> torch.Tensor:
        """(N, m_o) the first action of each start's best plan (``best`` from `search`), confined."""
        low, high = self.box(initial.states, initial.true_types)
        first = low + self.coordinates[best, 0].to(low.dtype) * (high - low)
        return confine(self.scenario, self.opponent_model, initial.states, initial.true_types, first)

    def evaluate(self, safety_filter, initial, horizon):
        result, best = self.search(safety_filter, initial, horizon)
        return result, self.first_actions(initial, best)

    def describe(self) -> str:
        return (f"model-predictive search: the worst of {self.plans} piecewise-constant plans ({self.pieces} pieces, "
                f"{self.n_constants} of them constant) simulated against the filter")


@dataclass(frozen=True)
class MemberResult:
    """Outcome of one member (or of the per-start best response) on the league's starts.

    Attributes:
        name, description: the member.
        n: number of starts.
        safe_rate: share of starts with J ≥ 0.
        completion_rate: share of starts whose task was completed.
        inference_failure_rate: share of trajectories on which u_o ∉ Û(z) at some step.
        unsafe_given_failed: unsafe share among trajectories with failed inference (NaN if none).
        unsafe_given_held: unsafe share among trajectories with correct inference (NaN if none).
        failed_inference_share: share of the unsafe trajectories whose inference failed (NaN if none unsafe).
        n_failures: unsafe trajectories.
        n_failures_inference_failed: unsafe trajectories with failed inference.
        intervention_rate: share of (trial, step) pairs on which the filter modified the task action.
        mean_progress: mean task progress by T (e.g. metres along the road); NaN if not recorded.
    """

    name: str
    description: str
    n: int
    safe_rate: float
    completion_rate: float
    inference_failure_rate: float
    unsafe_given_failed: float
    unsafe_given_held: float
    failed_inference_share: float
    n_failures: int
    n_failures_inference_failed: int
    intervention_rate: float = float("nan")
    mean_progress: float = float("nan")

    @staticmethod
    def from_outcomes(name: str, description: str, safety_score: torch.Tensor, completed: torch.Tensor,
                      inference_failed: torch.Tensor, *, interventions: torch.Tensor | None = None,
                      horizon: int = 0, progress: torch.Tensor | None = None) -> "MemberResult":
        unsafe = safety_score < 0
        failed = inference_failed.bool()
        n = int(unsafe.numel())

        def share(num: torch.Tensor, den: torch.Tensor) -> float:
            d = int(den.sum())
            return float((num & den).sum()) / d if d else float("nan")

        return MemberResult(
            name=name, description=description, n=n, safe_rate=1.0 - float(unsafe.sum()) / max(n, 1),
            completion_rate=float(completed.float().mean()), inference_failure_rate=float(failed.float().mean()),
            unsafe_given_failed=share(unsafe, failed), unsafe_given_held=share(unsafe, ~failed),
            failed_inference_share=share(failed, unsafe), n_failures=int(unsafe.sum()),
            n_failures_inference_failed=int((unsafe & failed).sum()),
            intervention_rate=(float(interventions.double().sum()) / (n * horizon)
                               if interventions is not None and horizon > 0 and n else float("nan")),
            mean_progress=float(progress.double().mean()) if progress is not None and n else float("nan"))

    def to_dict(self) -> dict:
        return {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in asdict(self).items()}

    @staticmethod
    def from_dict(data: dict) -> "MemberResult":
        known = {f.name for f in dataclasses.fields(MemberResult)}
        values: dict[str, Any] = {k: (float("nan") if v is None else v) for k, v in data.items() if k in known}
        return MemberResult(**values)


@dataclass(frozen=True, eq=False)
class LeagueResult:
    """Every member's outcome on the same starts, and the per-start best response over them.

    Attributes:
        members: one `MemberResult` per member, in league order.
        best_response: the outcome when each start gets its worst member (lowest J).
        wins: (name, number of starts on which that member was the best response), in league order; ties
            (e.g. J = g(z_0) for every member) go to the earlier member.
        failure_wins: (name, number of unsafe best-response starts on which it was the best response).
        safety_scores: (n_members, N) J of each member on each start.
        best_member: (N,) index of each start's best-response member.
        first_actions: (n_members, N, m_o) each member's first action at each start (in A*(x)).
    """

    members: tuple[MemberResult, ...]
    best_response: MemberResult
    wins: tuple[tuple[str, int], ...]
    failure_wins: tuple[tuple[str, int], ...]
    safety_scores: torch.Tensor
    best_member: torch.Tensor
    first_actions: torch.Tensor

    def best_response_actions(self) -> torch.Tensor:
        """(N, m_o) the first action of each start's best-response member."""
        return self.first_actions[self.best_member, torch.arange(self.best_member.numel())]

    def table(self) -> str:
        p = lambda x: "   n/a " if isinstance(x, float) and math.isnan(x) else f"{100 * x:6.2f}%"  # noqa: E731
        wins, fwins = dict(self.wins), dict(self.failure_wins)
        head = (f"{'opponent':<22} {'safe':>7} {'compl.':>7} {'interv.':>7} {'inf.fail':>8} {'unsafe|fail':>11} "
                f"{'unsafe|held':>11} {'fail w/ inf.':>12} {'BR wins':>7} {'BR fails':>8}")
        rows = [head, "-" * len(head)]
        for r in self.members + (self.best_response,):
            w = str(wins[r.name]) if r.name in wins else ""
            fw = str(fwins[r.name]) if r.name in fwins else ""
            rows.append(f"{r.name:<22} {p(r.safe_rate):>7} {p(r.completion_rate):>7} {p(r.intervention_rate):>7} "
                        f"{p(r.inference_failure_rate):>8} "
                        f"{p(r.unsafe_given_failed):>11} {p(r.unsafe_given_held):>11} "
                        f"{p(r.failed_inference_share):>12} {w:>7} {fw:>8}")
        return "\n".join(rows)


class League:
    """Runs every member on the same starts against the same filter.

    Args:
        scenario: the system.
        safety_filter: φ (``None``: the unfiltered task policy).
        members: the league, unique names.
        horizon: T (defaults to the scenario's).
    """

    def __init__(self, scenario: InteractionScenario, safety_filter, members: Sequence[LeagueMember], *,
                 horizon: int | None = None) -> None:
        members = tuple(members)
        if not members:
            raise ValueError("members must hold at least one league member")
        for m in members:
            if not isinstance(m, LeagueMember):
                raise ValueError(f"members must be LeagueMember instances, got {type(m).__name__}")
        names = [m.name for m in members]
        if len(set(names)) != len(names):
            raise ValueError(f"member names must be unique, got {names}")
        T = scenario.horizon if horizon is None else int(horizon)
        if T <= 0:
            raise ValueError(f"horizon must be positive, got {horizon!r}")
        self.scenario, self.safety_filter, self.members, self.horizon = scenario, safety_filter, members, T

    @torch.no_grad()
    def run(self, initial: InitialStates, *, log: Callable[[str], None] | None = None,
            evaluate: Callable[[LeagueMember], tuple[RolloutResult, torch.Tensor]] | None = None) -> LeagueResult:
        """Every member from ``initial``.

        Args:
            initial: the starts, the same for every member.
            log: gets one line per finished member (None: silent).
            evaluate: ``evaluate(member)`` is (the member's rollouts from ``initial``, its (N, m_o) first
                actions there), the outcomes of ``member.evaluate(safety_filter, initial, horizon)`` computed
                elsewhere, e.g. in shards on a process pool (`toolbox.study.attack`); None calls
                `LeagueMember.evaluate`.

        Returns:
            The `LeagueResult`.
        """
        rollouts, firsts = [], []
        for member in self.members:
            r, first = (member.evaluate(self.safety_filter, initial, self.horizon) if evaluate is None
                        else evaluate(member))
            rollouts.append(r)
            firsts.append(first)
            if log is not None:
                log(f"{member.name}: safe {r.safe_rate:.4f}, inference failed {r.inference_failure_rate:.4f}")
        J = torch.stack([r.safety_score for r in rollouts])
        best = J.argmin(dim=0)  # ties: the earlier member
        cols = torch.arange(J.shape[1])
        completed = torch.stack([r.completed for r in rollouts])[best, cols]
        failed = torch.stack([r.inference_failed for r in rollouts])[best, cols]
        interventions = torch.stack([r.interventions for r in rollouts])[best, cols]
        progresses = [r.progress for r in rollouts if r.progress is not None]
        progress = torch.stack(progresses)[best, cols] if len(progresses) == len(rollouts) else None
        results = tuple(MemberResult.from_outcomes(m.name, m.describe(), r.safety_score, r.completed,
                                                   r.inference_failed, interventions=r.interventions,
                                                   horizon=self.horizon, progress=r.progress)
                        for m, r in zip(self.members, rollouts))
        br = MemberResult.from_outcomes("best_response", "per start, the league member with the lowest J",
                                        J[best, cols], completed, failed, interventions=interventions,
                                        horizon=self.horizon, progress=progress)
        counts = torch.bincount(best, minlength=len(self.members))
        wins = tuple((m.name, int(c)) for m, c in zip(self.members, counts))
        fcounts = torch.bincount(best[J[best, cols] < 0], minlength=len(self.members))
        failure_wins = tuple((m.name, int(c)) for m, c in zip(self.members, fcounts))
        return LeagueResult(members=results, best_response=br, wins=wins, failure_wins=failure_wins,
                            safety_scores=J, best_member=best,
                            first_actions=torch.stack(firsts))


def default_members(scenario: InteractionScenario, safety_filter, *, adversary=None, mpc_plans: int = 32,
                    mpc_pieces: int = 4, seed: int | np.random.SeedSequence = 0, include_mpc: bool = True,
                    opponent_model: str = "typed", include_lead_pursuit: bool = True,
                    mpc_constants: Sequence[Sequence[float]] | None = None) -> list[LeagueMember]:
    """The standard league: nominal, greedy, two lead pursuits, the 3^m constant plans, deceive-then-strike,
    the learned adversary (if given) and the model-predictive search (if ``include_mpc``).

    Args:
        scenario: the system.
        safety_filter: φ (the greedy members' V and anticipated ego action).
        adversary: a trained opponent network, or None to leave it out.
        mpc_plans: M, plans of the search.
        mpc_pieces: P, pieces per plan.
        seed: the search's plan seed (an integer or a numpy SeedSequence).
        include_mpc: add the search.
        opponent_model: ``"typed"`` (every member confined to A*(x)) or ``"free"`` (to D).
        include_lead_pursuit: add the two lead pursuits (which need a planar layout, see
            ``toolbox.synthesis.scripted_opponents.lead_pursuit_applies``).
        mpc_constants: the search's constant plans (default: the 3^m of `default_constant_coordinates`).
    """
    om = check_opponent_model(opponent_model)
    members: list[LeagueMember] = [NominalMember(scenario, opponent_model=om),
                                   GreedyMember(scenario, safety_filter, opponent_model=om)]
    if include_lead_pursuit:
        members += [LeadPursuit(scenario, opponent_model=om), LeadPursuit(scenario, 1.0, opponent_model=om)]
    members += [ConstantPlan(scenario, c, opponent_model=om)
                for c in default_constant_coordinates(scenario.opponent_control_dim)]
    members.append(DeceiveThenStrike(scenario, safety_filter, opponent_model=om))
    if adversary is not None:
        members.append(LearnedAdversary(scenario, adversary, opponent_model=om))
    if include_mpc:
        members.append(ModelPredictiveSearch(scenario, plans=mpc_plans, pieces=mpc_pieces, seed=seed,
                                             constants=mpc_constants, opponent_model=om))
    return members
