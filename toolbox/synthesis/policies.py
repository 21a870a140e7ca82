"""The fallback policy π^shield and the adversarial opponent, learned through the differentiable model.

* π^shield: an actor that maximises min_{u_o ∈ bound(z)} V(F(z, π(z), u_o)), warm-started by imitating
  the greedy minimax action of the candidate grid. One network pass per state, so verification at
  N = 20000 stays cheap.
* The adversary π_o(z, θ*): trained against the *filtered* ego by back-propagating a soft minimum of the
  shaped margin along short closed-loop rollouts (the output is projected into A*(x) = U_θ*(x)). It
  learns what a greedy opponent cannot: to steer the ego's belief (e.g. act like a pedestrian until
  the Segway hypothesis is pruned) before striking.

Values are in units of the shaped margin's cap c (``margin_cap``, units of g; see
:func:`~toolbox.synthesis.value_iteration.shaped_margin`): the fallback's state pool and loss clamp are
fractions of c, so no constant assumes the example's units.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch

from toolbox.checks import check_positive_int
from toolbox.streams import generator, torch_seed
from toolbox.filters.maxmin import ego_candidates, minimax_grid
from toolbox.networks.modules import NetworkSpec, OpponentPolicyNetwork, PolicyNetwork, ValueNetwork
from toolbox.scenarios.base import InteractionScenario, OpponentBound
from toolbox.scenarios.capabilities import Trainable, require
from toolbox.synthesis.value_iteration import shaped_margin

__all__ = ["FallbackSettings", "AdversarySettings", "train_fallback", "train_adversary"]


@dataclass(frozen=True)
class FallbackSettings:
    """Settings of :func:`train_fallback`.

    Attributes:
        width, depth: the actor's MLP.
        steps: Adam steps (the imitation warm start takes the first ``imitation_steps``).
        imitation_steps: steps regressing onto the greedy grid action.
        batch_size: states per step.
        learning_rate: Adam step size.
        time_budget_s: wall-clock cap.
        seed: seeds every generator.
        margin_cap: c of the value's shaped margin (units of g; the value stage's ``margin_cap``).
        pool_window: the actor trains on states with V in (low·c, high·c), near and inside the learned safe
            set, where it acts.
        min_pool_states: below this many states in the window, the whole draw is used instead.
        loss_clamp: after the warm start the loss is −min(min_{u_o} V(F(z, π(z), u_o)), loss_clamp·c): beyond
            it there is nothing to gain.
    """

    width: int = 128
    depth: int = 3
    steps: int = 3000
    imitation_steps: int = 600
    batch_size: int = 512
    learning_rate: float = 1e-3
    time_budget_s: float = 600.0
    seed: int = 0
    margin_cap: float = 1.0
    pool_window: tuple[float, float] = (-0.5, 0.9)
    min_pool_states: int = 256
    loss_clamp: float = 0.9

    def __post_init__(self) -> None:
        if not (math.isfinite(self.margin_cap) and self.margin_cap > 0):
            raise ValueError(f"margin_cap must be positive and finite (in units of g), got {self.margin_cap}")
        window = tuple(self.pool_window)
        if (len(window) != 2 or not all(isinstance(v, (int, float)) and math.isfinite(v) for v in window)
                or not window[0] < window[1]):
            raise ValueError(f"pool_window must be two finite numbers low < high (fractions of margin_cap), got "
                             f"{self.pool_window!r}")
        object.__setattr__(self, "pool_window", (float(window[0]), float(window[1])))  # e.g. a list from JSON
        check_positive_int(self.min_pool_states, "min_pool_states")
        if not math.isfinite(self.loss_clamp):
            raise ValueError(f"loss_clamp must be finite (a fraction of margin_cap), got {self.loss_clamp}")


def _state_pool(scenario, value, n: int, rng: np.random.Generator, settings: FallbackSettings) -> torch.Tensor:
    """States near and inside the learned safe set, where the fallback acts: V in the settings' window."""
    z = torch.cat([scenario.sample_initial_states(n, rng).states, scenario.draw_training_states(n, rng)])
    with torch.no_grad():
        v = value(z)
    low, high = (bound * settings.margin_cap for bound in settings.pool_window)
    inside = (v > low) & (v < high)
    return z[inside] if bool(inside.sum() > settings.min_pool_states) else z


def _policy_spec(scenario: InteractionScenario, features: str, feature_map, settings, *, kind: str, low, high,
                 extra_inputs: int = 0, **spec) -> NetworkSpec:
    """The spec of an MLP policy reading ``feature_map`` (plus ``extra_inputs``), squashed into [low, high]."""
    in_dim = int(feature_map(torch.zeros(1, scenario.state_dim, dtype=scenario.dtype)).shape[-1]) + extra_inputs
    return NetworkSpec(kind=kind, features=features, input_dim=in_dim, output_dim=len(low), width=settings.width,
                       depth=settings.depth, action_low=tuple(float(v) for v in low),
                       action_high=tuple(float(v) for v in high), **spec)


def _fallback_loss(scenario, value, bound: OpponentBound, actor, z: torch.Tensor, *, imitation: bool,
                   separable, clamp: float) -> torch.Tensor:
    """The warm start's loss (the squared distance to the greedy grid action, per unit of the control box), or
    after it minus the worst-case successor value, clamped at ``clamp`` (beyond it there is nothing to gain)."""
    if imitation:
        with torch.no_grad():
            target = minimax_grid(scenario, value, bound, z, ego_candidates(scenario, z),
                                  separable=separable).best_ego_action
        span = (scenario.ego_control_high - scenario.ego_control_low).to(z.dtype)
        return (((actor(z) - target) / span) ** 2).mean()
    with torch.no_grad():
        cands, mask = bound.candidates(z)
    succ = scenario.successors(z, actor(z), cands, check=False)  # (B, K, n), differentiable in u
    v = value(succ.reshape(-1, z.shape[1])).reshape(z.shape[0], -1)
    v = torch.where(mask, v, torch.full_like(v, 1e3))
    return -v.amin(dim=1).clamp(max=clamp).mean()


@torch.no_grad()
def _fallback_quality(scenario, value, bound: OpponentBound, actor, rng: np.random.Generator,
                      settings: FallbackSettings) -> dict:
    """How often the actor's worst-case successor value is at least the grid's max–min, on fresh states."""
    z = _state_pool(scenario, value, 2048, rng, settings)[:2048]
    grid = minimax_grid(scenario, value, bound, z, ego_candidates(scenario, z))
    cands, mask = bound.candidates(z)
    v = value(scenario.successors(z, actor(z), cands, check=False).reshape(-1, z.shape[1])).reshape(z.shape[0], -1)
    v_actor = torch.where(mask, v, torch.full_like(v, float("inf"))).amin(1)
    return {"actor_minus_grid_mean": float((v_actor - grid.maxmin).mean()),
            "actor_at_least_grid_rate": float((v_actor >= grid.maxmin - 1e-3).float().mean())}


def train_fallback(scenario: InteractionScenario, value, bound: OpponentBound, features: str,
                   settings: FallbackSettings = FallbackSettings(), *, progress: bool = True,
                   log: Callable[[str], None] = print) -> tuple[PolicyNetwork, dict]:
    """Learn π^shield(z) ≈ argmax_{u_e} min_{u_o ∈ bound(z)} V(F(z, u_e, u_o))."""
    from tqdm.auto import tqdm

    torch.manual_seed(torch_seed(settings.seed, "fallback_init"))
    rng = generator(settings.seed, "fallback_data")
    feat = require(scenario, Trainable, purpose="train_fallback").feature_function(features)
    actor = PolicyNetwork(_policy_spec(scenario, features, feat, settings, kind="policy",
                                       low=scenario.ego_control_low, high=scenario.ego_control_high), feat)
    opt = torch.optim.Adam(actor.parameters(), lr=settings.learning_rate)
    pool = _state_pool(scenario, value, 8192, rng, settings)
    value = value.requires_grad_(False)
    separable = scenario.separable_features(value.spec.features) if isinstance(value, ValueNetwork) else None
    start = time.perf_counter()
    bar = tqdm(total=settings.steps, desc=f"fallback ({features})", disable=not progress)
    history = []
    for step in range(settings.steps):
        if time.perf_counter() - start > settings.time_budget_s:
            break
        if step % 200 == 0:
            pool = _state_pool(scenario, value, 4096, rng, settings)
        z = pool[torch.as_tensor(rng.integers(0, pool.shape[0], settings.batch_size))]
        loss = _fallback_loss(scenario, value, bound, actor, z, imitation=step < settings.imitation_steps,
                              separable=separable, clamp=settings.loss_clamp * settings.margin_cap)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        bar.update(1)
        if step % 100 == 0:
            bar.set_postfix(loss=f"{float(loss.detach()):.4f}", refresh=False)
            history.append({"step": step, "loss": float(loss.detach())})
    bar.close()
    actor.eval().requires_grad_(False)
    metrics = {**_fallback_quality(scenario, value, bound, actor, rng, settings), "steps": step + 1}
    log(f"fallback ({features}): {metrics}")
    return actor, {"metrics": metrics, "history": history}


@dataclass(frozen=True)
class AdversarySettings:
    """Settings of :func:`train_adversary`.

    Attributes:
        width, depth: the opponent's MLP.
        steps: Adam steps.
        batch_size: trajectories per step.
        horizon: steps back-propagated through.
        softmin_temperature: τ of the soft minimum −τ log Σ exp(−g_s/τ) over the trajectory.
        learning_rate: Adam step size.
        time_budget_s: wall-clock cap (for the back-propagation phase).
        seed: seeds every generator.
        imitation_trajectories: closed-loop trajectories of the filtered ego against the greedy
            minimiser of V (the opponent's side of the learned game) whose states and greedy actions
            warm-start the network; 0 skips the warm start.
        imitation_steps: Adam steps regressing onto those greedy actions.
        features: the scenario feature set the opponent reads (the one-hot true type is appended).
        margin_cap: c of the shaped margin g_s whose soft minimum the opponent drives down (units of g).
    """

    width: int = 128
    depth: int = 2
    steps: int = 400
    batch_size: int = 256
    horizon: int = 40
    softmin_temperature: float = 0.1
    learning_rate: float = 1e-3
    time_budget_s: float = 600.0
    seed: int = 0
    imitation_trajectories: int = 0
    imitation_steps: int = 1500
    features: str = "belief_features"
    margin_cap: float = 1.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.margin_cap) and self.margin_cap > 0):
            raise ValueError(f"margin_cap must be positive and finite (in units of g), got {self.margin_cap}")


@torch.no_grad()
def _greedy_dataset(scenario, safety_filter, n: int, rng: np.random.Generator) -> tuple[torch.Tensor, ...]:
    """States, true types and greedy opponent actions along filtered rollouts against the greedy opponent."""
    from toolbox.rollout.opponents import GreedyOpponent

    greedy = GreedyOpponent(scenario, safety_filter.value,
                            lambda s: safety_filter.filter(s, scenario.task_policy(s, check=False)).actions)
    init = scenario.sample_initial_states(n, rng)
    z, theta = init.states, init.true_types
    states, types, actions = [], [], []
    for _ in range(scenario.horizon):
        u_e = safety_filter.filter(z, scenario.task_policy(z, check=False)).actions
        u_o = greedy(z, theta)
        states.append(z)
        types.append(theta)
        actions.append(u_o)
        z = scenario.step(z, u_e, scenario.project_to_true_type(z, theta, u_o), check=False)
    return torch.cat(states), torch.cat(types), torch.cat(actions)


def _imitate_greedy(adversary, opt, scenario, safety_filter, settings: AdversarySettings, rng: np.random.Generator,
                    history: list, *, progress: bool, log: Callable[[str], None]) -> None:
    """The warm start: regress onto the opponent's side of the learned game,
    argmin_{u_o ∈ vertices of A*} V(F(z, φ(z), u_o)), along filtered rollouts against that greedy opponent."""
    from tqdm.auto import tqdm

    zs, ts, us = _greedy_dataset(scenario, safety_filter, settings.imitation_trajectories, rng)
    span = (scenario.opponent_control_high - scenario.opponent_control_low).to(zs.dtype)
    loss = torch.tensor(float("nan"))
    for step in tqdm(range(settings.imitation_steps), desc="adversary warm start", disable=not progress):
        idx = torch.as_tensor(rng.integers(0, zs.shape[0], 1024))
        loss = (((adversary(zs[idx], ts[idx]) - us[idx]) / span) ** 2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if step % 250 == 0:
            history.append({"imitation_step": step, "loss": float(loss.detach())})
    log(f"adversary warm start: {len(zs)} greedy samples, final imitation loss {float(loss.detach()):.4f}")


def _closed_loop_margins(adversary, scenario, safety_filter, settings: AdversarySettings,
                         rng: np.random.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """g_s along ``horizon`` steps of the filtered closed loop with gradient, (B, horizon + 1), from a random
    time of an unperturbed rollout (so late phases are trained too); and the summed squared clip into A*."""
    init = scenario.sample_initial_states(settings.batch_size, rng)
    z, theta = init.states, init.true_types
    warm = int(rng.integers(0, max(1, scenario.horizon - settings.horizon)))
    with torch.no_grad():
        for _ in range(warm):
            u_e = safety_filter.filter(z, scenario.task_policy(z, check=False)).actions
            z = scenario.step(z, u_e, scenario.project_to_true_type(z, theta, adversary(z, theta)), check=False)
    margins = [shaped_margin(scenario.margin(z, check=False), settings.margin_cap)]
    outside = torch.zeros((), dtype=z.dtype)
    for _ in range(settings.horizon):
        u_task = scenario.task_policy(z, check=False)
        with torch.no_grad():  # the switch decision is taken without gradient
            keep = ~safety_filter.filter(z.detach(), u_task.detach()).intervened
        u_e = torch.where(keep[:, None], u_task, safety_filter.fallback(z))
        raw = adversary(z, theta)
        u_o = scenario.project_to_true_type(z, theta, raw)
        outside = outside + ((raw - u_o) ** 2).sum(-1).mean()  # keeps a gradient where the clip is active
        z = scenario.step(z, u_e, u_o, check=False)
        margins.append(shaped_margin(scenario.margin(z, check=False), settings.margin_cap))
    return torch.stack(margins, 1), outside


def train_adversary(scenario: InteractionScenario, safety_filter, settings: AdversarySettings = AdversarySettings(),
                    *, progress: bool = True, log: Callable[[str], None] = print
                    ) -> tuple[OpponentPolicyNetwork, dict]:
    """Learn π_o(z, θ*) that drives the filtered ego into failure (BPTT through F, soft-min of g_s).

    The filter's switch decisions are taken without gradient; the applied ego action (task or
    fallback) and everything downstream are differentiable, so the opponent sees how its motion
    moves the belief, the ego's reaction and the margin.
    """
    from tqdm.auto import tqdm

    torch.manual_seed(torch_seed(settings.seed, "adversary_init"))
    rng = generator(settings.seed, "adversary_data")
    feat = require(scenario, Trainable, purpose="train_adversary").feature_function(settings.features)
    adversary = OpponentPolicyNetwork(_policy_spec(scenario, settings.features, feat, settings, kind="opponent_policy",
                                                   low=scenario.opponent_control_low,
                                                   high=scenario.opponent_control_high,
                                                   extra_inputs=scenario.n_types, n_types=scenario.n_types), feat)
    opt = torch.optim.Adam(adversary.parameters(), lr=settings.learning_rate)
    history: list = []
    if settings.imitation_trajectories > 0:
        _imitate_greedy(adversary, opt, scenario, safety_filter, settings, rng, history, progress=progress, log=log)
    start = time.perf_counter()
    bar = tqdm(total=settings.steps, desc="adversary", disable=not progress)
    tau = settings.softmin_temperature
    step = -1
    for step in range(settings.steps):
        if time.perf_counter() - start > settings.time_budget_s:
            break
        g, outside = _closed_loop_margins(adversary, scenario, safety_filter, settings, rng)
        soft_min = -tau * torch.logsumexp(-g / tau, dim=1)
        loss = soft_min.mean() + 0.01 * outside / settings.horizon
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(adversary.parameters(), 1.0)
        opt.step()
        failure = float((g.amin(1) < 0).float().mean())  # g_s < 0 iff g < 0
        bar.update(1)
        bar.set_postfix(loss=f"{float(loss.detach()):.3f}", failures=f"{failure:.3f}", refresh=False)
        if step % 20 == 0:
            history.append({"step": step, "loss": float(loss.detach()), "failure_rate_window": failure})
    bar.close()
    adversary.eval().requires_grad_(False)
    log(f"adversary: last {history[-1] if history else None}")  # steps = 0: the warm start alone
    return adversary, {"history": history, "steps": step + 1}
