"""Model-based minimax fitted value iteration for the discounted Isaacs equation (paper eq. 4).

    V(z) ← (1 − γ) g_s(z) + γ min{ g_s(z), max_{u_e ∈ E(z)} min_{u_o ∈ Û(z)} V_target(F(z, u_e, u_o)) }

over finite candidates: E(z) from the scenario (a grid, the task action, braking), Û(z) the
vertices and centres of the plausible type boxes (or of D for the physical baseline). States come
from P_0, a wider training box, and closed-loop rollouts of the current filter against a mix of
opponents. γ is annealed toward 1 by iteration (never by wall-clock time, so one seed gives one γ sequence
on any machine); the target network is copied every ``target_sync_steps``.

No constant assumes the example's units: g_s saturates at ±``margin_cap`` (in units of g), collection stops
once g < −``margin_cap`` (where g_s has saturated), the boundary band is a fraction of ``margin_cap``, and lead
pursuit joins the league only where the layout supports it
(:func:`~toolbox.synthesis.scripted_opponents.lead_pursuit_applies`).
"""

from __future__ import annotations

import copy
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from toolbox.checks import check_nonnegative_int, check_positive_int
from toolbox.streams import generator, torch_seed
from toolbox.filters.maxmin import ego_candidates, minimax_grid
from toolbox.networks.modules import NetworkSpec, ValueNetwork
from toolbox.scenarios.base import InteractionScenario, box_vertices_and_centre
from toolbox.scenarios.capabilities import Trainable, require
from toolbox.synthesis.scripted_opponents import LEAD_PURSUIT_MODES, scripted_opponents, use_lead_pursuit
from toolbox.synthesis.targets import batch_targets, rollout_step
from toolbox.synthesis.conservative import (ConservativeValue, bellman_inconsistent, build_value, horizon_targets,
                                            needs_conservative_network, refine_targets, value_loss)

__all__ = ["ValueIterationSettings", "ValueIterationResult", "train_value", "shaped_margin", "bellman_targets",
           "evaluate_deployed", "collect_rollouts", "sample_replay"]


@dataclass(frozen=True)
class ValueIterationSettings:
    """Settings of :func:`train_value`; every field has a unit or a count.

    Attributes:
        features: the scenario feature set V reads ("belief_features" or "physical_features").
        bound: "inferred" (BeliefSF: Û(z)) or "full" (physical baseline: all of D).
        width: hidden width of V.
        depth: hidden layers of V.
        time_budget_s: a wall-clock cap (s) that stops the run early (checkpoints let it resume); the run's
            length and γ are counted in iterations, so the cap changes nothing unless it is reached.
        max_iterations: iterations of the run (it stops earlier only at ``time_budget_s``).
        fresh_states: P_0 states per iteration.
        broad_states: wide-box states per iteration.
        replay_states: replay-buffer states per iteration.
        rollouts: closed-loop trajectories collected per iteration (their states join the buffer).
        rollout_horizon: steps per collected trajectory.
        fit_steps: Adam steps per iteration.
        batch_size: minibatch size.
        learning_rate: Adam step size.
        gamma_start, gamma_mid, gamma_end: γ of the first iteration, of iteration ``gamma_mid_iteration`` and of
            iteration ``gamma_end_iteration`` and after; linear in the iteration in between.
        gamma_mid_iteration: the (0-based) iteration at which γ reaches ``gamma_mid``.
        gamma_end_iteration: the iteration at which γ reaches ``gamma_end``.
        target_sync_steps: Adam steps between hard copies of the target network.
        warmup_steps: Adam steps fitting V = g_s before value iteration starts.
        replay_capacity: states kept in the replay buffer.
        chunk_rows: rows per network call.
        seed: seeds every generator.
        checkpoint_every_s: seconds between checkpoints.
        evaluate_every: iterations between held-out evaluations (for checkpoint selection).
        evaluation_trials: held-out P_0 starts per evaluation of the deployed filter.
        separable_features: evaluate the features that read only the opponent/belief part once per
            opponent candidate (``scenario.separable_features``; ignored where the scenario has none).
        league_fraction: share of collected trajectories whose opponent is a scripted league member
            (lead pursuit, constant plans at A*(x)'s corners) instead of the greedy/nominal/random mix.
        boundary_oversampling: replay states are drawn as this many times ``replay_states`` candidates,
            and those with |V_target| < ``boundary_band`` × ``margin_cap`` are kept first (1: uniform replay).
        boundary_band: the band around V = 0 that counts as the boundary, as a fraction of ``margin_cap``.
        margin_cap: c, in units of g: the shaped margin g_s is min(g, c) on the safe side and −c + max(g, −c)
            on the failure side (:func:`shaped_margin`); a collected trajectory stops once g < −c, where g_s
            has saturated at −2c.
        lead_pursuit: one of :data:`~toolbox.synthesis.scripted_opponents.LEAD_PURSUIT_MODES`: whether the
            league's lead pursuit is among the scripted opponents of the collected data.
        value_head: the conservative options of :mod:`toolbox.synthesis.conservative` (each off by default, which
            is the value iteration above, bit for bit): one of :data:`~toolbox.synthesis.conservative.VALUE_HEADS`,
            ``"free"`` (V = the network) or a head with V ≤ g_s by construction.
        value_heads: heads on one body; V is their minimum (1: one head).
        horizon_heads: T > 0: a time-to-go value with T heads, fitted to undiscounted k-step targets, V = the
            T-step head (γ is then unused); 0: off.
        undiscounted_from_iteration: from this (0-based) iteration on γ = 1; None: the schedule throughout.
        loss: one of :data:`~toolbox.synthesis.conservative.LOSSES`: ``"mse"`` or ``"asymmetric"``.
        over_weight: the asymmetric loss's weight on over-estimation (V above its target), ≥ 1.
        asymmetric_band: the asymmetry applies where |y| < this × ``margin_cap``; None: everywhere.
        counterexample_replay: Bellman-inconsistent states (V_target ≥ 0, target < 0) replayed first per
            iteration; 0: off.
        counterexample_capacity: states kept in the counterexample buffer.
        refine_steps: opponent refinement in the targets (:func:`~toolbox.synthesis.conservative.refine_targets`):
            sign-gradient steps per plausible box for the ``refine_top`` best ego candidates of each state whose
            target is within ``refine_band`` × ``margin_cap`` of 0; 0: off (the box vertices and centres only).
        refine_top: ego candidates refined per state (≥ 1).
        refine_band: where refinement runs, as a fraction of ``margin_cap``.
    """

    features: str = "belief_features"
    bound: str = "inferred"
    width: int = 128
    depth: int = 3
    time_budget_s: float = 3600.0
    max_iterations: int = 289
    fresh_states: int = 1024
    broad_states: int = 1024
    replay_states: int = 2048
    rollouts: int = 32
    rollout_horizon: int = 100
    fit_steps: int = 24
    batch_size: int = 1024
    learning_rate: float = 1e-3
    gamma_start: float = 0.8
    gamma_mid: float = 0.99
    gamma_end: float = 0.995
    gamma_mid_iteration: int = 145
    gamma_end_iteration: int = 289
    target_sync_steps: int = 200
    warmup_steps: int = 400
    replay_capacity: int = 300_000
    chunk_rows: int = 32768
    seed: int = 0
    checkpoint_every_s: float = 120.0
    evaluate_every: int = 25
    evaluation_trials: int = 512
    separable_features: bool = True
    league_fraction: float = 0.2
    boundary_oversampling: float = 2.0
    boundary_band: float = 0.25
    margin_cap: float = 1.0
    lead_pursuit: str = "auto"
    value_head: str = "free"
    value_heads: int = 1
    horizon_heads: int = 0
    undiscounted_from_iteration: int | None = None
    loss: str = "mse"
    over_weight: float = 1.0
    asymmetric_band: float | None = None
    counterexample_replay: int = 0
    counterexample_capacity: int = 50_000
    refine_steps: int = 0
    refine_top: int = 2
    refine_band: float = 0.25

    def __post_init__(self) -> None:
        if self.bound not in ("inferred", "full"):
            raise ValueError(f"bound must be 'inferred' or 'full', got {self.bound!r}")
        if not (0 < self.gamma_start <= self.gamma_mid <= self.gamma_end < 1):
            raise ValueError("need 0 < gamma_start <= gamma_mid <= gamma_end < 1")
        if self.time_budget_s <= 0:
            raise ValueError(f"time_budget_s must be positive, got {self.time_budget_s}")
        if not 0.0 <= self.league_fraction <= 1.0:
            raise ValueError(f"league_fraction must be in [0, 1], got {self.league_fraction}")
        if not self.boundary_oversampling >= 1.0:
            raise ValueError(f"boundary_oversampling must be ≥ 1, got {self.boundary_oversampling}")
        if not self.boundary_band > 0:
            raise ValueError(f"boundary_band must be positive, got {self.boundary_band}")
        if not (math.isfinite(self.margin_cap) and self.margin_cap > 0):
            raise ValueError(f"margin_cap must be positive and finite (in units of g), got {self.margin_cap}")
        check_positive_int(self.max_iterations, "max_iterations")
        check_nonnegative_int(self.gamma_mid_iteration, "gamma_mid_iteration")
        check_nonnegative_int(self.gamma_end_iteration, "gamma_end_iteration")
        if self.gamma_mid_iteration > self.gamma_end_iteration:
            raise ValueError(f"gamma_mid_iteration ({self.gamma_mid_iteration}) must be <= gamma_end_iteration "
                             f"({self.gamma_end_iteration})")
        if self.lead_pursuit not in LEAD_PURSUIT_MODES:
            raise ValueError(f"lead_pursuit must be one of {LEAD_PURSUIT_MODES}, got {self.lead_pursuit!r}")
        self._check_conservative()

    def _check_conservative(self) -> None:
        from toolbox.synthesis.conservative import LOSSES, VALUE_HEADS

        if self.value_head not in VALUE_HEADS:
            raise ValueError(f"value_head must be one of {VALUE_HEADS}, got {self.value_head!r}")
        check_positive_int(self.value_heads, "value_heads")
        check_nonnegative_int(self.horizon_heads, "horizon_heads")
        if self.horizon_heads > 0 and self.value_heads > 1:
            raise ValueError("horizon_heads and value_heads > 1 cannot be combined (each head is one horizon)")
        if self.undiscounted_from_iteration is not None:
            check_nonnegative_int(self.undiscounted_from_iteration, "undiscounted_from_iteration")
        if self.loss not in LOSSES:
            raise ValueError(f"loss must be one of {LOSSES}, got {self.loss!r}")
        if not (math.isfinite(self.over_weight) and self.over_weight >= 1.0):
            raise ValueError(f"over_weight must be finite and ≥ 1, got {self.over_weight}")
        if self.asymmetric_band is not None and not (math.isfinite(self.asymmetric_band) and self.asymmetric_band > 0):
            raise ValueError(f"asymmetric_band must be positive and finite or None, got {self.asymmetric_band}")
        check_nonnegative_int(self.counterexample_replay, "counterexample_replay")
        check_positive_int(self.counterexample_capacity, "counterexample_capacity")
        check_nonnegative_int(self.refine_steps, "refine_steps")
        check_positive_int(self.refine_top, "refine_top")
        if not (math.isfinite(self.refine_band) and self.refine_band > 0):
            raise ValueError(f"refine_band must be positive and finite, got {self.refine_band}")
        if self.refine_steps > 0 and self.horizon_heads > 0:
            raise ValueError("refine_steps > 0 refines the discounted target; it cannot be combined with horizon_heads")

    @property
    def conservative(self) -> bool:
        """Whether any option of :mod:`toolbox.synthesis.conservative` is on."""
        return (self.value_head != "free" or self.value_heads > 1 or self.horizon_heads > 0
                or self.undiscounted_from_iteration is not None or self.loss != "mse" or self.counterexample_replay > 0
                or self.refine_steps > 0)

    def gamma(self, iteration: int) -> float:
        """γ of the (0-based) iteration ``iteration``: start → mid at ``gamma_mid_iteration`` → end at
        ``gamma_end_iteration``, linear in between and constant after; 1 from ``undiscounted_from_iteration``."""
        if self.undiscounted_from_iteration is not None and iteration >= self.undiscounted_from_iteration:
            return 1.0
        if iteration < self.gamma_mid_iteration:
            return self.gamma_start + (self.gamma_mid - self.gamma_start) * iteration / self.gamma_mid_iteration
        ramp = self.gamma_end_iteration - self.gamma_mid_iteration
        rest = 1.0 if ramp == 0 else min(1.0, (iteration - self.gamma_mid_iteration) / ramp)
        return self.gamma_mid + (self.gamma_end - self.gamma_mid) * rest


@dataclass
class ValueIterationResult:
    """The trained value, its best held-out score, and the history of the run.

    Attributes:
        value: V, the weights with the best held-out score.
        best_score: that score.
        iterations: iterations run (over every resumed part of the run).
        targets: Bellman targets fitted.
        history: the held-out evaluations (each with its iteration and γ).
        stopped_by: ``"iterations"`` (``max_iterations`` reached) or ``"time_budget"`` (the cap stopped it
            earlier: another machine may have run more iterations).
    """

    value: ValueNetwork
    best_score: float
    iterations: int
    targets: int
    history: list = field(default_factory=list)
    stopped_by: str = "iterations"


def shaped_margin(g: torch.Tensor, cap: float = 1.0) -> torch.Tensor:
    """g_s: capped at c = ``cap`` (units of g) on the safe side, offset into [−2c, −c) on the failure side.

    The offset lets a discounted value at γ ≈ 0.99 see a shallow failure a few steps ahead; g_s < 0 iff g < 0.
    """
    return torch.where(g >= 0, g.clamp(max=cap), -cap + g.clamp(min=-cap))


def bellman_targets(scenario, value_target, bound, states, gamma: float, chunk_rows: int, separable=None,
                    margin_cap: float = 1.0):
    """y = (1 − γ) g_s + γ min{g_s, max min V_target(F)}, and the grid (for the fallback action).

    ``separable``: the split features of V (:meth:`InteractionScenario.separable_features`), or None;
    ``margin_cap``: c of g_s (:func:`shaped_margin`)."""
    grid = minimax_grid(scenario, value_target, bound, states, ego_candidates(scenario, states),
                        chunk_rows=chunk_rows, separable=separable)
    g_s = shaped_margin(scenario.margin(states, check=False), margin_cap)
    y = (1.0 - gamma) * g_s + gamma * torch.minimum(g_s, grid.maxmin)
    return y, grid


@torch.no_grad()
def collect_rollouts(scenario, value_target, bound, settings, rng: np.random.Generator, gamma: float,
                      torch_gen: torch.Generator, separable=None, *, fast: bool = True):
    """Closed-loop states of the current switch filter (δ = 0, greedy minimax fallback) and variants.

    Ego modes per trajectory: filter 50 %, fallback only 25 %, task with random grid actions 25 %.
    Opponents: a scripted league member (share ``league_fraction``: lead pursuit or a constant plan),
    else greedy on Û (then projected into A*), greedy on A*, nominal, random vertex.
    Only the trajectories still alive (g ≥ −``margin_cap``: not where g_s has saturated; not complete) are
    stepped and get Bellman targets. Returns the visited states and their Bellman targets. ``fast``: each step by
    :func:`~toolbox.synthesis.targets.rollout_step`'s pruned search (the same numbers as the full grid, bit for
    bit), else by the full grid.
    """
    n = settings.rollouts
    init = scenario.sample_initial_states(n, rng)
    z, theta = init.states, init.true_types
    ego_mode = torch.as_tensor(rng.choice(3, size=n, p=[0.5, 0.25, 0.25]), device=z.device)
    opp_mode = torch.as_tensor(rng.choice(4, size=n, p=[0.35, 0.35, 0.15, 0.15]), device=z.device)
    members = scripted_opponents(scenario, settings.lead_pursuit) if settings.league_fraction > 0 else []
    league = torch.as_tensor(rng.random(n) < settings.league_fraction, device=z.device) if members else \
        torch.zeros(n, dtype=torch.bool, device=z.device)
    member_of = torch.as_tensor(rng.integers(0, max(len(members), 1), size=n), device=z.device)
    visited, targets = [], []
    alive = torch.ones(n, dtype=torch.bool, device=z.device)
    for t in range(settings.rollout_horizon):
        live = alive.nonzero(as_tuple=True)[0]
        zl, tl = z[live], theta[live]
        m = live.shape[0]
        ego = ego_candidates(scenario, zl)
        rand = torch.randint(0, ego.shape[1], (n,), generator=torch_gen, device=z.device)[live]
        y, u_e, greedy_u = rollout_step(scenario, value_target, bound, zl, ego,
                                        shaped_margin(scenario.margin(zl, check=False), settings.margin_cap), gamma,
                                        settings.chunk_rows, separable, (ego_mode[live], opp_mode[live], rand),
                                        fast=fast)
        visited.append(zl)
        targets.append(y)
        rows = torch.arange(m, device=z.device)
        low, high = scenario.true_type_box(zl, tl)
        corners = box_vertices_and_centre(low, high)
        succ = scenario.successors(zl, u_e, corners, check=False)
        v_star = value_target(succ.reshape(-1, z.shape[1])).reshape(m, -1)
        greedy_star = corners[rows, v_star.argmin(dim=1)]
        pick = torch.rand((n,) + tuple(low.shape[1:]), generator=torch_gen, dtype=low.dtype,
                          device=low.device)[live] < 0.5
        random_vertex = torch.where(pick, high, low)
        om = opp_mode[live]
        u_o = torch.where((om == 0)[:, None], greedy_u,
                          torch.where((om == 1)[:, None], greedy_star,
                                      torch.where((om == 2)[:, None], corners[:, -1], random_vertex)))
        for j, member in enumerate(members):
            use = (league[live] & (member_of[live] == j)).nonzero(as_tuple=True)[0]
            if use.numel():
                u_o[use] = member(zl[use], tl[use]).to(u_o.dtype)
        u_o = scenario.project_to_true_type(zl, tl, u_o)
        z = z.clone()
        z[live] = scenario.step(zl, u_e, u_o, check=False)
        alive[live] &= scenario.margin(z[live], check=False) >= -settings.margin_cap  # g_s saturated below
        alive[live] &= ~scenario.task_completed(z[live])
        if not bool(alive.any()):
            break
    return torch.cat(visited), torch.cat(targets)


@torch.no_grad()
def evaluate_deployed(scenario, value, bound, initial) -> dict:
    """Held-out score of V as it is deployed: the δ = 0 switch filter of :func:`~toolbox.filters.make_filter`
    (:class:`~toolbox.filters.switch.SwitchFilter`, early exit on) with the exact max–min fallback
    (:class:`~toolbox.filters.fallback.MaxMinFallback`) over ``bound``, against the league's one-step greedy
    member, from the held-out starts with V(z_0) ≥ 0.
    The rates are over those starts (in Ω_0); ``score`` = safe rate + 0.1 × completion rate.

    The fallback network is trained after V, so its extra candidate is the task action here (already in E(z)).
    """
    from toolbox.filters import make_filter
    from toolbox.rollout.closed_loop import rollout
    from toolbox.rollout.league import GreedyMember
    from toolbox.rollout.opponents import TaskActionPolicy

    was_training = value.training
    value.eval()
    try:
        inside = value(initial.states) >= 0
        starts = initial.subset(inside.nonzero(as_tuple=True)[0])
        # a ConservativeValue has no single MLP output for the interval bounds of the early exit and the
        # one-state path; both only speed the same decisions up
        options: dict[str, Any] = {"early_exit": False, "online": False} if isinstance(value, ConservativeValue) \
            else {}
        flt = make_filter(scenario, "switch", level=0.0, value=value, fallback_network=TaskActionPolicy(scenario),
                          bound=bound, **options)
        result = rollout(scenario, flt, GreedyMember(scenario, flt), starts, horizon=scenario.horizon)
    finally:
        value.train(was_training)
    safe = result.safety_score >= 0
    held = ~result.inference_failed
    if not safe.numel():
        return {"coverage_of_p0": 0.0, "safe_rate": float("nan"), "completion_rate": float("nan"),
                "inference_failure_rate": float("nan"), "safe_rate_inference_held": float("nan"),
                "score": -math.inf, "trials": 0}
    safe_rate, completion = float(safe.float().mean()), float(result.completed.float().mean())
    return {
        "coverage_of_p0": float(inside.float().mean()),
        "safe_rate": safe_rate,
        "completion_rate": completion,
        "inference_failure_rate": float(result.inference_failed.float().mean()),
        "safe_rate_inference_held": float(safe[held].float().mean()) if bool(held.any()) else float("nan"),
        "score": safe_rate + 0.1 * completion,
        "trials": int(safe.numel()),
    }


def sample_replay(replay: torch.Tensor, target, settings: ValueIterationSettings,
                  rng: np.random.Generator) -> torch.Tensor:
    """``replay_states`` rows of the buffer, boundary first: draw ``boundary_oversampling`` × as many
    candidates uniformly, keep those with |V_target| < ``boundary_band`` × ``margin_cap`` (in draw order), fill up
    with the rest."""
    n = settings.replay_states
    draws = int(math.ceil(n * settings.boundary_oversampling))
    pick = torch.as_tensor(rng.integers(0, replay.shape[0], draws))
    if draws == n:
        return replay[pick]
    near = target(replay[pick]).abs() < settings.boundary_band * settings.margin_cap
    order = torch.cat([near.nonzero(as_tuple=True)[0], (~near).nonzero(as_tuple=True)[0]])[:n]
    return replay[pick[order]]


# ---- one run of value iteration -------------------------------------------------------------------------------
@dataclass
class _Learner:
    """What one run of :func:`train_value` updates: V, the target network, Adam, the replay buffer, the best
    weights so far, the counters (JSON in the checkpoint) and the two data generators."""

    value: ValueNetwork
    target: ValueNetwork
    optimizer: torch.optim.Optimizer
    replay: torch.Tensor
    data_rng: np.random.Generator
    torch_gen: torch.Generator
    best_weights: dict | None = None
    counterexamples: torch.Tensor | None = None
    counters: dict[str, Any] = field(default_factory=lambda: {
        "iteration": 0, "elapsed_s": 0.0, "adam_steps": 0, "targets": 0, "best_score": -math.inf, "history": []})

    def fit(self, states: torch.Tensor, y: torch.Tensor, steps: int, settings: ValueIterationSettings) -> float:
        """``steps`` Adam steps of the squared error on minibatches; the target is copied every
        ``target_sync_steps``. Returns the last minibatch loss (NaN without a step)."""
        loss = torch.tensor(math.nan)
        for _ in range(steps):
            idx = torch.randint(0, states.shape[0], (min(settings.batch_size, states.shape[0]),),
                                generator=self.torch_gen)
            if settings.conservative:
                loss = _conservative_loss(self.value, states[idx], y[idx], settings)
            else:
                loss = torch.nn.functional.mse_loss(self.value(states[idx]), y[idx])
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            self.optimizer.step()
            self.counters["adam_steps"] += 1
            if self.counters["adam_steps"] % settings.target_sync_steps == 0:
                self.target.load_state_dict(self.value.state_dict())
        return float(loss.detach())

    def keep_best(self) -> None:
        self.best_weights = {k: v.clone() for k, v in self.value.state_dict().items()}

    def save(self, path: Path) -> None:
        """Write the checkpoint atomically (a temporary file, then a rename)."""
        tmp = path.with_suffix(".tmp")
        saved = {"value": self.value.state_dict(), "target": self.target.state_dict(),
                 "optimizer": self.optimizer.state_dict(), "replay": self.replay, "best_value": self.best_weights,
                 "state_json": json.dumps(self.counters)}
        if self.counterexamples is not None:
            saved["counterexamples"] = self.counterexamples
        torch.save(saved, tmp)
        tmp.replace(path)

    def resume(self, path: Path, settings: ValueIterationSettings) -> None:
        """Load the checkpoint at ``path``; the generators are reseeded from (seed, iteration)."""
        saved = torch.load(path, weights_only=True)
        self.value.load_state_dict(saved["value"])
        self.target.load_state_dict(saved["target"])
        self.optimizer.load_state_dict(saved["optimizer"])
        self.replay = saved["replay"]
        self.best_weights = saved.get("best_value")
        self.counterexamples = saved.get("counterexamples")
        self.counters = json.loads(saved["state_json"])
        self.data_rng = generator(settings.seed, "value_resume", self.counters["iteration"], 0)
        self.torch_gen.manual_seed(torch_seed(settings.seed, "value_resume", self.counters["iteration"], 1))


def _new_learner(scenario: InteractionScenario, trainable: Trainable, settings: ValueIterationSettings) -> _Learner:
    """A fresh V (seeded), its target copy, Adam, an empty buffer and the data generators."""
    torch.manual_seed(torch_seed(settings.seed, "value_init"))
    features = trainable.feature_function(settings.features)
    in_dim = int(features(torch.zeros(1, scenario.state_dim, dtype=scenario.dtype)).shape[-1])
    spec = NetworkSpec(kind="value", features=settings.features, input_dim=in_dim, output_dim=1,
                       width=settings.width, depth=settings.depth, activation="relu")
    if needs_conservative_network(settings):
        value: ValueNetwork = build_value(spec, features, lambda s: scenario.margin(s, check=False), settings)
    else:
        value = ValueNetwork(spec, features)
    return _Learner(value=value, target=copy.deepcopy(value).requires_grad_(False),
                    optimizer=torch.optim.Adam(value.parameters(), lr=settings.learning_rate),
                    replay=torch.empty(0, scenario.state_dim, dtype=scenario.dtype),
                    data_rng=generator(settings.seed, "value_data"),
                    torch_gen=torch.Generator().manual_seed(torch_seed(settings.seed, "value_torch")))


@torch.no_grad()
def _iteration_data(learner: _Learner, scenario, trainable: Trainable, bound, separable,
                    settings: ValueIterationSettings, gamma: float) -> tuple[torch.Tensor, torch.Tensor]:
    """One iteration's states and Bellman targets: collected rollouts, fresh P_0 and wide-box states, and
    replayed states (boundary first); the rollout states join the replay buffer."""
    rng, target = learner.data_rng, learner.target
    roll_z, roll_y = collect_rollouts(scenario, target, bound, settings, rng, gamma, learner.torch_gen, separable)
    fresh = torch.cat([scenario.sample_initial_states(settings.fresh_states, rng).states,
                       trainable.draw_training_states(settings.broad_states, rng)])
    if learner.replay.shape[0]:
        fresh = torch.cat([fresh, sample_replay(learner.replay, target, settings, rng)])
    if settings.counterexample_replay > 0 and learner.counterexamples is not None and learner.counterexamples.shape[0]:
        bank = learner.counterexamples
        pick = torch.as_tensor(rng.integers(0, bank.shape[0], min(settings.counterexample_replay, bank.shape[0])))
        fresh = torch.cat([bank[pick], fresh])  # counterexamples first
    if settings.horizon_heads > 0:  # the time-to-go targets replace the discounted ones
        assert isinstance(target, ConservativeValue)
        roll_y = horizon_targets(scenario, target, bound, roll_z, settings.chunk_rows, settings.margin_cap)
        fresh_y = horizon_targets(scenario, target, bound, fresh, settings.chunk_rows, settings.margin_cap)
    else:
        fresh_y = batch_targets(scenario, target, bound, fresh, gamma, settings.chunk_rows, separable,
                                settings.margin_cap)  # bellman_targets' numbers, by the pruned search
    learner.replay = torch.cat([learner.replay, roll_z])[-settings.replay_capacity:]
    states, y = torch.cat([roll_z, fresh]), torch.cat([roll_y, fresh_y])
    if settings.refine_steps > 0:
        y = refine_targets(scenario, target, bound, states, y, gamma, settings)
    if settings.counterexample_replay > 0:
        bad = states[bellman_inconsistent(target(states), y)]
        old = learner.counterexamples if learner.counterexamples is not None else bad[:0]
        learner.counterexamples = torch.cat([old, bad])[-settings.counterexample_capacity:]
    return states, y


def _conservative_loss(value: ValueNetwork, states: torch.Tensor, y: torch.Tensor,
                       settings: ValueIterationSettings) -> torch.Tensor:
    """The loss of :func:`~toolbox.synthesis.conservative.value_loss` on every head of V."""
    prediction = value.fitted_heads(states) if isinstance(value, ConservativeValue) else value(states)
    return value_loss(prediction, y, settings)


def _evaluate(learner: _Learner, scenario, bound, held_out, log: Callable[[str], None],
              candidates: Path | None = None, **fields) -> None:
    """Score V on the held-out starts, log it into the history, and keep V's weights if they score best
    (at the ``final`` evaluation also if nothing was kept yet). With ``candidates``, V's weights are also
    written there as ``iteration_NNNNN.safetensors`` (with the held-out metrics), for a later selection."""
    counters = learner.counters
    metrics = evaluate_deployed(scenario, learner.value, bound, held_out)
    metrics.update(iteration=counters["iteration"], elapsed_s=round(counters["elapsed_s"], 1), **fields)
    counters["history"].append(metrics)
    log(json.dumps(metrics))
    if candidates is not None:
        from safetensors.torch import save_file

        candidates.mkdir(parents=True, exist_ok=True)
        weights = {k: v.detach().contiguous() for k, v in learner.value.state_dict().items()}
        save_file(weights, str(candidates / f"iteration_{counters['iteration']:05d}.safetensors"),
                  metadata={"toolbox": json.dumps(metrics)})
    if metrics["score"] > counters["best_score"] or (fields.get("final") and learner.best_weights is None):
        counters["best_score"] = metrics["score"]
        learner.keep_best()


def train_value(
    scenario: InteractionScenario,
    settings: ValueIterationSettings,
    *,
    checkpoint: str | Path | None = None,
    progress: bool = True,
    log: Callable[[str], None] = print,
    candidates_dir: str | Path | None = None,
) -> ValueIterationResult:
    """Learn V by minimax fitted value iteration; resumes from ``checkpoint`` if it exists.

    The run is ``max_iterations`` iterations with γ scheduled by iteration (:meth:`ValueIterationSettings.gamma`);
    ``time_budget_s`` only caps it (``stopped_by`` says which ended it).

    Args:
        scenario: a :class:`~toolbox.scenarios.capabilities.Trainable` scenario.
        settings: the run's settings.
        checkpoint: a file to resume from and save to, or None.
        progress: a progress bar.
        log: where the evaluation lines go.
        candidates_dir: a directory that receives V's weights at every held-out evaluation (the candidates of
            :func:`toolbox.synthesis.selection.select_value`), or None.

    Returns:
        The network with the best held-out score seen (evaluated every ``evaluate_every`` iterations on
        held-out P_0 starts drawn from a seed disjoint from every calibration seed).

    Raises:
        ValueError: a scenario without the training capability, or ``lead_pursuit="always"`` on a layout
            that does not support it.
    """
    from tqdm.auto import tqdm

    trainable: Trainable = require(scenario, Trainable, purpose="train_value")
    use_lead_pursuit(scenario, settings.lead_pursuit)  # "always" on a layout without it: refused before training
    learner = _new_learner(scenario, trainable, settings)
    bound = scenario.inferred_bound() if settings.bound == "inferred" else scenario.full_bound()
    separable = scenario.separable_features(settings.features) \
        if settings.separable_features and not needs_conservative_network(settings) else None
    held_out = scenario.sample_initial_states(settings.evaluation_trials, generator(settings.seed, "value_heldout"))
    ckpt = Path(checkpoint) if checkpoint else None
    cands = Path(candidates_dir) if candidates_dir else None
    if ckpt is not None and ckpt.exists():
        learner.resume(ckpt, settings)
        log(f"resumed from {ckpt} at iteration {learner.counters['iteration']} "
            f"({learner.counters['elapsed_s']:.0f} s)")
    counters = learner.counters
    start = time.perf_counter() - counters["elapsed_s"]
    last_ckpt = time.perf_counter()
    if counters["iteration"] == 0 and counters["adam_steps"] == 0:  # warm-up: fit V = g_s
        z = torch.cat([scenario.sample_initial_states(4096, learner.data_rng).states,
                       trainable.draw_training_states(4096, learner.data_rng)])
        learner.fit(z, shaped_margin(scenario.margin(z, check=False), settings.margin_cap), settings.warmup_steps,
                    settings)
        learner.target.load_state_dict(learner.value.state_dict())
    bar = tqdm(total=settings.max_iterations, desc=f"value iteration ({settings.features})", unit="it",
               disable=not progress, initial=min(counters["iteration"], settings.max_iterations))
    stopped_by = "iterations"
    while counters["iteration"] < settings.max_iterations:
        if time.perf_counter() - start >= settings.time_budget_s:
            stopped_by = "time_budget"
            break
        gamma = settings.gamma(counters["iteration"])  # by iteration: the same on every machine
        states, y = _iteration_data(learner, scenario, trainable, bound, separable, settings, gamma)
        loss = learner.fit(states, y, settings.fit_steps, settings)
        counters["iteration"] += 1
        counters["targets"] += int(states.shape[0])
        now = time.perf_counter()
        counters["elapsed_s"] = now - start
        bar.update(1)
        bar.set_postfix(loss=f"{loss:.4f}", gamma=f"{gamma:.3f}", s=f"{counters['elapsed_s']:.0f}", refresh=False)
        if counters["iteration"] % settings.evaluate_every == 0:
            _evaluate(learner, scenario, bound, held_out, log, cands, gamma=gamma, loss=loss)
        if ckpt is not None and now - last_ckpt > settings.checkpoint_every_s:
            learner.save(ckpt)
            last_ckpt = now
    if stopped_by == "time_budget":
        log(f"value iteration ({settings.features}): the time cap of {settings.time_budget_s:g} s stopped the run at "
            f"iteration {counters['iteration']} of {settings.max_iterations}")
    bar.close()
    _evaluate(learner, scenario, bound, held_out, log, cands, final=True)
    if ckpt is not None:
        learner.save(ckpt)
    assert learner.best_weights is not None  # kept by the final evaluation at the latest
    learner.value.load_state_dict(learner.best_weights)
    learner.value.eval().requires_grad_(False)
    return ValueIterationResult(value=learner.value, best_score=counters["best_score"],
                                iterations=counters["iteration"], targets=counters["targets"],
                                history=counters["history"], stopped_by=stopped_by)
