"""The best-response adversary: the opponent league's per-state best responses distilled into one network (DAgger).

Each iteration (Ross et al., "A reduction of imitation learning ...", 2011):

1. roll the *current* adversary out against the deployed filter from starts in Ω_0 = {V ≥ 0};
2. pick visited states (z_t, θ*) on those trajectories (before any failure);
3. label each with the first action of its best-response member: every league member (and the
   model-predictive search) is rolled out from z_t for ``label_horizon`` steps against the filter, and
   the member with the lowest safety score J gives the label (ties: the earlier member; greedy comes
   first, so a state where nothing matters is labelled with the greedy attack);
4. aggregate the labels with those of earlier iterations and refit the network on all of them.

Every iterate is scored on held-out starts in Ω_0 (safe rate against the filter, lower is stronger);
the strongest iterate is returned, so the result is never weaker on those starts than the warm start.
"""

from __future__ import annotations

import copy
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch

from toolbox.checks import check_nonnegative_int, check_positive_int
from toolbox.conformal.regions import SafeSetRegion, sample_region
from toolbox.networks.modules import OpponentPolicyNetwork
from toolbox.rollout.closed_loop import rollout
from toolbox.rollout.league import (ConstantPlan, DeceiveThenStrike, GreedyMember, League, LeadPursuit,
                                    ModelPredictiveSearch, NominalMember, default_constant_coordinates)
from toolbox.scenarios.base import InitialStates, InteractionScenario
from toolbox.synthesis.scripted_opponents import LEAD_PURSUIT_MODES, use_lead_pursuit

__all__ = ["BestResponseSettings", "train_best_response", "distillation_members"]


@dataclass(frozen=True)
class BestResponseSettings:
    """Settings of :func:`train_best_response`.

    Attributes:
        iterations: DAgger iterations.
        rollouts: starts rolled out with the current adversary per iteration.
        labels: visited states labelled per iteration.
        label_horizon: steps each member is rolled out from a visited state to score it.
        mpc_plans: plans of the search among the experts (0 leaves it out).
        mpc_pieces: pieces per plan.
        fit_steps: Adam steps per refit (on the aggregated data).
        batch_size: samples per step.
        learning_rate: Adam step size.
        heldout: held-out starts on which every iterate is scored.
        time_budget_s: wall-clock cap; no new iteration starts after it.
        seed: seeds every stream (numpy SeedSequence spawn keys).
        lead_pursuit: one of :data:`~toolbox.synthesis.scripted_opponents.LEAD_PURSUIT_MODES`: whether the two
            lead pursuits are among the experts ("auto": where the layout supports them,
            :func:`~toolbox.synthesis.scripted_opponents.lead_pursuit_applies`).
        score_cap: the held-out mean safety score J that breaks ties between iterates is of min(J, score_cap)
            (units of g: beyond it a trajectory is safe enough).
    """

    iterations: int = 4
    rollouts: int = 384
    labels: int = 1024
    label_horizon: int = 40
    mpc_plans: int = 16
    mpc_pieces: int = 4
    fit_steps: int = 1500
    batch_size: int = 1024
    learning_rate: float = 1e-3
    heldout: int = 512
    time_budget_s: float = 1000.0
    seed: int = 0
    lead_pursuit: str = "auto"
    score_cap: float = 1.0

    def __post_init__(self) -> None:
        for name in ("iterations", "rollouts", "labels", "label_horizon", "mpc_pieces", "fit_steps", "batch_size",
                     "heldout"):
            check_positive_int(getattr(self, name), name)
        check_nonnegative_int(self.mpc_plans, "mpc_plans")
        if not (self.learning_rate > 0 and self.time_budget_s > 0):
            raise ValueError("learning_rate and time_budget_s must be positive")
        if self.lead_pursuit not in LEAD_PURSUIT_MODES:
            raise ValueError(f"lead_pursuit must be one of {LEAD_PURSUIT_MODES}, got {self.lead_pursuit!r}")
        if not self.score_cap > 0:
            raise ValueError(f"score_cap must be positive (units of g), got {self.score_cap}")


def _stream(seed: int, *key: int) -> np.random.SeedSequence:
    return np.random.SeedSequence(int(seed), spawn_key=(0xB357, *key))


def distillation_members(scenario: InteractionScenario, safety_filter, settings: BestResponseSettings) -> list:
    """The experts, greedy first (it gets the ties): greedy, deceive-then-strike, the search, lead pursuits
    (where ``settings.lead_pursuit`` lets them play), constant plans, nominal.

    Raises:
        ValueError: ``lead_pursuit="always"`` on a scenario whose layout does not support it.
    """
    members = [GreedyMember(scenario, safety_filter), DeceiveThenStrike(scenario, safety_filter)]
    if settings.mpc_plans > 0:
        members.append(ModelPredictiveSearch(scenario, plans=max(settings.mpc_plans, 3 ** scenario.opponent_control_dim),
                                             pieces=settings.mpc_pieces, seed=_stream(settings.seed, 1)))
    if use_lead_pursuit(scenario, settings.lead_pursuit):
        members += [LeadPursuit(scenario), LeadPursuit(scenario, 1.0)]
    members += [ConstantPlan(scenario, c) for c in default_constant_coordinates(scenario.opponent_control_dim)]
    members.append(NominalMember(scenario))
    return members


@torch.no_grad()
def _visited(scenario, safety_filter, adversary, initial: InitialStates, n: int, rng: np.random.Generator
             ) -> InitialStates:
    """``n`` states visited by the adversary's filtered rollouts from ``initial``, before any failure."""
    r = rollout(scenario, safety_filter, adversary, initial, record=True)
    z = r.states  # (N, T+1, n)
    assert z is not None  # record=True
    N, T1, _ = z.shape
    g = scenario.margin(z.reshape(-1, z.shape[-1]), check=False).reshape(N, T1)
    alive = torch.cummin(g, dim=1).values >= 0  # no failure up to and including t
    alive[:, -1] = False  # the last state has no step left
    rows, cols = alive.nonzero(as_tuple=True)
    pick = torch.as_tensor(rng.choice(rows.numel(), size=min(n, rows.numel()), replace=False))
    return InitialStates(z[rows[pick], cols[pick]], initial.true_types[rows[pick]], initial.n_drawn)


@torch.no_grad()
def _heldout_score(scenario, safety_filter, module: OpponentPolicyNetwork, heldout: InitialStates,
                   score_cap: float) -> tuple[float, float]:
    """(safe rate, mean J clamped at ``score_cap``) of the filter against ``module`` from the held-out starts:
    lower is stronger."""
    module.eval()
    r = rollout(scenario, safety_filter, module, heldout)
    module.train()
    return r.safe_rate, float(r.safety_score.clamp(max=score_cap).mean())


def _refit(net: OpponentPolicyNetwork, opt: torch.optim.Optimizer, X: torch.Tensor, U: torch.Tensor,
           span: torch.Tensor, rng: np.random.Generator, settings: BestResponseSettings) -> float:
    """``fit_steps`` Adam steps of the squared error to the labels (per unit of the control box), on the
    features X (one-hot type appended); returns the last minibatch loss."""
    loss = torch.tensor(float("nan"))
    for _ in range(settings.fit_steps):
        idx = torch.as_tensor(rng.integers(0, X.shape[0], settings.batch_size))
        loss = (((net.squash(net.body(X[idx])) - U[idx].to(X.dtype)) / span) ** 2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    return float(loss.detach())


def train_best_response(scenario: InteractionScenario, safety_filter, warm_start: torch.nn.Module,
                        settings: BestResponseSettings = BestResponseSettings(), *, progress: bool = True,
                        log: Callable[[str], None] = print) -> tuple[OpponentPolicyNetwork, dict]:
    """Distil the league's best responses against ``safety_filter`` into a copy of ``warm_start`` (DAgger).

    Args:
        scenario: the system.
        safety_filter: the deployed filter φ the adversary attacks (and the experts are scored against).
        warm_start: an `OpponentPolicyNetwork` (e.g. the shipped adversary); it is copied, not modified.
        settings: the budget.
        progress: log one line per iteration.
        log: where the lines go.

    Returns:
        The strongest iterate on the held-out starts, and metrics (per-iteration held-out safe rate,
        labels, which experts gave the labels).
    """
    torch.manual_seed(settings.seed)
    start = time.perf_counter()
    if not isinstance(warm_start, OpponentPolicyNetwork):
        raise ValueError(f"warm_start must be an OpponentPolicyNetwork, got {type(warm_start).__name__}")
    net = OpponentPolicyNetwork(warm_start.spec, warm_start.feature_map)  # build_network of its spec
    net.load_state_dict(warm_start.state_dict())
    net.train().requires_grad_(True)
    value = getattr(safety_filter, "value", None)
    if value is None:
        raise ValueError("safety_filter must have a value function (attribute `value`) to sample Ω_0")
    region = SafeSetRegion(value, 0.0)
    heldout = sample_region(scenario, region, settings.heldout, _stream(settings.seed, 2), progress=False).initial
    members = distillation_members(scenario, safety_filter, settings)
    league = League(scenario, safety_filter, members, horizon=settings.label_horizon)
    span = (scenario.opponent_control_high - scenario.opponent_control_low).to(scenario.dtype)
    opt = torch.optim.Adam(net.parameters(), lr=settings.learning_rate)
    fit_rng = np.random.default_rng(_stream(settings.seed, 3))
    best_rate, best_j = _heldout_score(scenario, safety_filter, net, heldout, settings.score_cap)
    best_state = copy.deepcopy(net.state_dict())
    history = [{"iteration": 0, "heldout_safe_rate": best_rate, "heldout_mean_J": best_j, "labels": 0}]
    log(f"best response: warm start, held-out safe rate {best_rate:.4f}")
    xs, us = [], []  # the fit reads features (and the one-hot type), computed once per label
    label_wins = {m.name: 0 for m in members}
    for it in range(1, settings.iterations + 1):
        if time.perf_counter() - start > settings.time_budget_s:
            break
        initial = sample_region(scenario, region, settings.rollouts, _stream(settings.seed, 5, it),
                                progress=False).initial
        net.eval()
        visited = _visited(scenario, safety_filter, net, initial, settings.labels,
                           np.random.default_rng(_stream(settings.seed, 4, it)))
        net.train()
        result = league.run(visited)
        us.append(result.best_response_actions())
        for name, c in result.wins:
            label_wins[name] += c
        features = net.feature_map(visited.states).to(net.low.dtype)
        xs.append(torch.cat([features, scenario.true_type_onehot(visited.true_types).to(features.dtype)], dim=-1))
        X, U = torch.cat(xs), torch.cat(us)
        loss = _refit(net, opt, X, U, span, fit_rng, settings)
        rate, mean_j = _heldout_score(scenario, safety_filter, net, heldout, settings.score_cap)
        history.append({"iteration": it, "heldout_safe_rate": rate, "heldout_mean_J": mean_j, "labels": int(X.shape[0]),
                        "fit_loss": loss, "label_safe_rate": result.best_response.safe_rate,
                        "wall_time_s": round(time.perf_counter() - start)})
        if progress:
            log(f"best response: iteration {it}, {X.shape[0]} labels, fit loss {loss:.4f}, "
                f"held-out safe rate {rate:.4f} (best {best_rate:.4f})")
        if (rate, mean_j) < (best_rate, best_j):
            best_rate, best_j, best_state = rate, mean_j, copy.deepcopy(net.state_dict())
    net.load_state_dict(best_state)
    net.eval().requires_grad_(False)
    chosen = min(history, key=lambda h: (h["heldout_safe_rate"], h["heldout_mean_J"]))["iteration"]
    return net, {"history": history, "chosen_iteration": chosen, "heldout_safe_rate": best_rate,
                 "label_wins": label_wins, "experts": [m.name for m in members]}
