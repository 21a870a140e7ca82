"""Tune a task policy by gradient descent through the differentiable QP safety filter.

On the corridor (an ego and an opponent on a line; the ego must stay within 1 m of the opponent,
V = 1 − |x_e − x_o|), the ego's task is to reach a goal 2 m ahead while a calm opponent drifts
forward at 0.4 m/s. The goal is farther than the filter allows, so the filter projects the task
action onto {V(F(z, u, u_o*)) ≥ δ} whenever the ego runs ahead.

The task policy u_task = tanh(θ · φ(z)), φ = (1, x_goal − x_e, x_e − x_o), is tuned to minimise

    tracking (x_e,t − x_goal)²  +  w · (u_t − u_task,t)²     (mean over trials and steps)

where u_t is the *filtered* action: the gradient of both terms flows through the QP filter
(``QPFilter.differentiable``) and the closed loop z_{t+1} = F(z_t, u_t, u_o,t). The second term
penalises leaning on the filter: the tuned policy learns a negative gain on the gap x_e − x_o, i.e.
it slows down by itself as it approaches the edge of the safe set, while the filter keeps every
trial safe (min g ≥ 0 is asserted at every iteration).

Run: ``python examples/tune_task_policy_through_qp.py``.
"""

import time

import numpy as np
import torch

from toolbox.filters import FilterStatus, QPFilter
from toolbox.scenarios.corridor import CorridorScenario

F64 = torch.float64
LEVEL = 0.1                  # δ
OPPONENT_SPEED_MPS = 0.4     # the calm opponent's drift (inside U_calm = [−0.5, 0.5])
GOAL_AHEAD_M = 2.0           # x_goal = x_e(0) + this
INTERVENTION_WEIGHT = 0.5    # w
STEPS = 20                   # T (dt = 0.1 s)
TRIALS = 32
ITERATIONS = 15


def initial_states(rng: np.random.Generator, n: int) -> torch.Tensor:
    """Gaps r_0 ~ U[−0.5, 0.5], rogue implausible (b(rogue) < ε = 0.1): Û = U_calm."""
    x_o = rng.uniform(-3.0, 3.0, n)
    r = rng.uniform(-0.5, 0.5, n)
    b_rogue = rng.uniform(0.0, 0.05, n)
    return torch.tensor(np.column_stack([x_o + r, x_o, 1.0 - b_rogue, b_rogue]), dtype=F64)


def task_policy(theta: torch.Tensor, z: torch.Tensor, x_goal: torch.Tensor) -> torch.Tensor:
    """u_task = tanh(θ · (1, x_goal − x_e, x_e − x_o)), (B, 1)."""
    features = torch.stack([torch.ones_like(x_goal), x_goal - z[:, 0], z[:, 0] - z[:, 1]], dim=1)
    return torch.tanh(features @ theta)[:, None]


def closed_loop(scenario, qp, theta, z0):
    """Differentiable rollout of the filtered policy; returns (loss, min gap margin g, interventions)."""
    x_goal = z0[:, 0] + GOAL_AHEAD_M
    u_o = torch.full((z0.shape[0], 1), OPPONENT_SPEED_MPS, dtype=F64)
    z, tracking, intervention = z0, 0.0, 0.0
    g_min = scenario.margin(z0)
    n_interventions = 0
    for _ in range(STEPS):
        u_task = task_policy(theta, z, x_goal)
        out = qp.filter(z, u_task, differentiable=True)
        n_interventions += int(out.intervened.sum())
        assert not (out.status == FilterStatus.QP_REJECTED).any()
        intervention = intervention + ((out.actions - u_task) ** 2).mean()
        z = scenario.step(z, out.actions, u_o, check=False)
        tracking = tracking + ((z[:, 0] - x_goal) ** 2).mean()
        g_min = torch.minimum(g_min, scenario.margin(z.detach(), check=False))
    loss = (tracking + INTERVENTION_WEIGHT * intervention) / STEPS
    return loss, float(intervention.detach()) / STEPS, float(g_min.min()), n_interventions


def main() -> float:
    torch.set_num_threads(1)  # small batches: per-op overhead dominates, threads only add contention
    start = time.perf_counter()
    scenario = CorridorScenario(dtype=F64)
    qp = QPFilter(scenario, scenario.value, scenario.fallback, level=LEVEL)
    z0 = initial_states(np.random.default_rng(0), TRIALS)
    theta = torch.zeros(3, dtype=F64, requires_grad=True)
    optimiser = torch.optim.Adam([theta], lr=0.2)
    losses = []
    for iteration in range(ITERATIONS):
        optimiser.zero_grad()
        loss, mean_sq_intervention, g_min, n_interventions = closed_loop(scenario, qp, theta, z0)
        loss.backward()
        optimiser.step()
        losses.append(float(loss.detach()))
        assert g_min >= 0.0, "the QP filter must keep every trial safe"
        if iteration % 3 == 0 or iteration == ITERATIONS - 1:
            print(f"iteration {iteration:2d}: loss {losses[-1]:.4f}, interventions {n_interventions:3d}/"
                  f"{STEPS * TRIALS} (mean (u - u_task)² {mean_sq_intervention:.4f}), min g {g_min:.3f}, "
                  f"θ = {np.round(theta.detach().numpy(), 3).tolist()}")
    print(f"loss {losses[0]:.4f} -> {losses[-1]:.4f} in {time.perf_counter() - start:.1f} s")
    assert losses[-1] < 0.7 * losses[0], "gradient descent through the QP filter should reduce the task loss"
    return losses[-1]


if __name__ == "__main__":
    main()
