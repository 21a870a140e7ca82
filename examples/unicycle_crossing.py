"""A unicycle drives along a road that a pedestrian may cross; the pedestrian's hidden type is its intent.

The ego is a unicycle (x, y, heading ψ; controls: forward speed v ∈ [0, 2] m/s and turn rate ω ∈ [−1, 1]
rad/s) on a road |y| ≤ 2 m, driving to x ≥ 10 m. A pedestrian walks along the crossing line x = 6 m, a 1-D
opponent (position y_o, walking speed u_o ∈ D = [−1.5, 1.5] m/s). Its intent is hidden: "yield" (it waits,
|u_o| ≤ 0.2 m/s) or "cross" (it walks across, u_o ∈ [0.6, 1.5] m/s). The ego keeps 1 m from it.

State z = (x, y, ψ, y_o, b(yield), b(cross)), 6-D. From the repository root::

    toolbox train --scenario examples.unicycle_crossing:declaration --preset short
"""

import casadi as ca
import numpy as np
import torch

from toolbox.belief import BoxTypeHypotheses
from toolbox.dynamics import DiscreteSystem, InteractionSystem
from toolbox.scenarios import ScenarioDeclaration

DT_S = 0.1
SPEED_MPS = (0.0, 2.0)  # the ego's forward speed v
TURN_RADPS = (-1.0, 1.0)  # the ego's turn rate ω
CROSSING_X_M = 6.0  # the pedestrian walks along x = 6 m
WALK_MPS = (-1.5, 1.5)  # D: every speed the pedestrian can walk at
INTENTS = {"yield": (-0.2, 0.2), "cross": (0.6, 1.5)}  # U_θ for each intent (state-independent)
RADIUS_M = 1.0  # the ego keeps this far from the pedestrian
ROAD_HALF_WIDTH_M = 2.0
GOAL_X_M = 10.0
YIELD, CROSS = 0, 1


def clip(value, low, high):
    return ca.fmin(ca.fmax(value, low), high)


def unicycle() -> DiscreteSystem:
    """(x, y, ψ)' = (x + dt v cos ψ, y + dt v sin ψ, ψ + dt ω), with v and ω clipped to their boxes."""
    x, u = ca.SX.sym("x", 3), ca.SX.sym("u", 2)
    v, w = clip(u[0], *SPEED_MPS), clip(u[1], *TURN_RADPS)
    x_next = ca.vertcat(x[0] + DT_S * v * ca.cos(x[2]), x[1] + DT_S * v * ca.sin(x[2]), x[2] + DT_S * w)
    return DiscreteSystem(step=ca.Function("unicycle_step", [x, u], [x_next], ["x", "u"], ["x_next"]),
                          state_names=("x", "y", "psi"), control_names=("v", "omega"),
                          control_low=(SPEED_MPS[0], TURN_RADPS[0]), control_high=(SPEED_MPS[1], TURN_RADPS[1]),
                          dt_s=DT_S)


def walker() -> DiscreteSystem:
    """y_o' = y_o + dt u_o, u_o clipped to D: a pedestrian on the crossing line."""
    y, u = ca.SX.sym("y", 1), ca.SX.sym("u", 1)
    step = ca.Function("walker_step", [y, u], [y + DT_S * clip(u, *WALK_MPS)], ["x", "u"], ["x_next"])
    return DiscreteSystem(step=step, state_names=("y_o",), control_names=("u_o",), control_low=(WALK_MPS[0],),
                          control_high=(WALK_MPS[1],), dt_s=DT_S)


def intent_boxes() -> ca.Function:
    """U_yield and U_cross (rows), whatever the physical state."""
    x = ca.SX.sym("x", 4)
    low = ca.SX(ca.DM([[box[0]] for box in INTENTS.values()]))
    high = ca.SX(ca.DM([[box[1]] for box in INTENTS.values()]))
    return ca.Function("type_box", [x], [low, high], ["x"], ["low", "high"])


def margin() -> ca.Function:
    """g = min(distance to the pedestrian − 1 m, distance to the road's edge); g ≥ 0 is safe."""
    z = ca.SX.sym("z", 6)
    g_collision = ca.sqrt((z[0] - CROSSING_X_M) ** 2 + (z[1] - z[3]) ** 2) - RADIUS_M
    g_road = ROAD_HALF_WIDTH_M - ca.fabs(z[1])
    return ca.Function("margin", [z], [ca.fmin(g_collision, g_road), g_collision, g_road], ["z"],
                       ["g", "g_collision", "g_road"])


def task_policy() -> ca.Function:
    """Full speed ahead, steering back to the lane centre y = 0, ψ = 0."""
    z = ca.SX.sym("z", 6)
    return ca.Function("task_policy", [z], [ca.vertcat(SPEED_MPS[1], clip(-1.5 * z[1] - 2.5 * z[2], *TURN_RADPS))],
                       ["z"], ["u_e"])


def draw_prior(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """The ego 0-3 m before the road's start, the pedestrian 2.5-4.5 m below the lane; b(cross) ~ U[0.02, 0.98]."""
    b_cross = rng.uniform(0.02, 0.98, size=n)
    z = np.column_stack([rng.uniform(0.0, 3.0, n), rng.uniform(-1.0, 1.0, n), rng.uniform(-0.3, 0.3, n),
                         rng.uniform(-4.5, -2.5, n), 1.0 - b_cross, b_cross])
    return z, np.where(rng.uniform(size=n) < b_cross, CROSS, YIELD)  # θ* ~ b_0


def task_completed(states: torch.Tensor) -> torch.Tensor:
    return states[..., 0] >= GOAL_X_M


hypotheses = BoxTypeHypotheses(family_names=("intent",), member_names=(tuple(INTENTS),), type_box=intent_boxes(),
                               likelihood_sigma=0.5, thresholds=(0.1,))
declaration = ScenarioDeclaration(
    name="unicycle_crossing", system=InteractionSystem(ego=unicycle(), opponent=walker(), hypotheses=hypotheses),
    margin=margin(), task_policy=task_policy(), draw_prior=draw_prior, horizon=60, task_completed=task_completed,
    layout={"ego": slice(0, 3), "opponent": slice(3, 4), "belief": slice(4, 6)}, version="1")
