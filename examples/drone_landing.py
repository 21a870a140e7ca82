"""A ground robot crosses a yard where a drone is coming down; the drone's hidden type is its dynamics class.

The ego is a planar double integrator (position p, velocity v; control: acceleration a ∈ [−2, 2]² m/s²) in
the yard |x| ≤ 5 m, |y| ≤ 3 m, driving to the goal (4, 0). The opponent is a drone (x_d, y_d, altitude h)
with 3-D velocity control u_o ∈ D = [−1, 1]² × [−1.5, 0.5] m/s; once it touches the ground it stays. Its class is
hidden: "slow" (|u_xy| ≤ 0.3 m/s, descending at 0.2-0.5 m/s) or "agile" (|u_xy| ≤ 1 m/s, descending at
0.8-1.5 m/s). Below 1 m of altitude the drone is a hazard: the robot keeps 1 m from it.

State z = (p_x, p_y, v_x, v_y, x_d, y_d, h, b(slow), b(agile)), 9-D. From the repository root::

    toolbox train --scenario examples.drone_landing:declaration --preset short
"""

import casadi as ca
import numpy as np
import torch

from toolbox.belief import BoxTypeHypotheses
from toolbox.dynamics import DiscreteSystem, InteractionSystem
from toolbox.scenarios import ScenarioDeclaration

DT_S = 0.1
ACCELERATION_MPS2 = 2.0  # |a_x|, |a_y| ≤ this
DRONE_LOW, DRONE_HIGH = (-1.0, -1.0, -1.5), (1.0, 1.0, 0.5)  # D
CLASSES = {"slow": ((-0.3, -0.3, -0.5), (0.3, 0.3, -0.2)), "agile": ((-1.0, -1.0, -1.5), (1.0, 1.0, -0.8))}
HAZARD_ALTITUDE_M = 1.0
RADIUS_M = 1.0
YARD_M = (5.0, 3.0)  # |x| ≤ 5, |y| ≤ 3
GOAL_M = (4.0, 0.0)
SLOW, AGILE = 0, 1


def clip(value, low, high):
    return ca.fmin(ca.fmax(value, low), high)


def double_integrator() -> DiscreteSystem:
    """p' = p + dt v + dt²/2 a, v' = v + dt a (exact for constant a), a clipped to its box."""
    x, u = ca.SX.sym("x", 4), ca.SX.sym("u", 2)
    a = ca.vertcat(*[clip(u[i], -ACCELERATION_MPS2, ACCELERATION_MPS2) for i in range(2)])
    x_next = ca.vertcat(x[:2] + DT_S * x[2:] + 0.5 * DT_S**2 * a, x[2:] + DT_S * a)
    return DiscreteSystem(step=ca.Function("double_integrator_step", [x, u], [x_next], ["x", "u"], ["x_next"]),
                          state_names=("p_x", "p_y", "v_x", "v_y"), control_names=("a_x", "a_y"),
                          control_low=(-ACCELERATION_MPS2,) * 2, control_high=(ACCELERATION_MPS2,) * 2, dt_s=DT_S)


def drone() -> DiscreteSystem:
    """(x_d, y_d, h)' = (x_d, y_d, h) + dt u_o, u_o clipped to D, the altitude kept ≥ 0; landed (h = 0), it stays."""
    x, u = ca.SX.sym("x", 3), ca.SX.sym("u", 3)
    flying = ca.if_else(x[2] > 0.0, 1.0, 0.0)
    v = ca.vertcat(*[clip(u[i], DRONE_LOW[i], DRONE_HIGH[i]) for i in range(3)])
    x_next = ca.vertcat(x[:2] + DT_S * flying * v[:2], ca.fmax(x[2] + DT_S * v[2], 0.0))
    step = ca.Function("drone_step", [x, u], [x_next], ["x", "u"], ["x_next"])
    return DiscreteSystem(step=step, state_names=("x_d", "y_d", "h"), control_names=("u_x", "u_y", "u_h"),
                          control_low=DRONE_LOW, control_high=DRONE_HIGH, dt_s=DT_S)


def class_boxes() -> ca.Function:
    """U_slow and U_agile (rows), whatever the physical state."""
    x = ca.SX.sym("x", 7)
    low = ca.SX(ca.DM([list(box[0]) for box in CLASSES.values()]))
    high = ca.SX(ca.DM([list(box[1]) for box in CLASSES.values()]))
    return ca.Function("type_box", [x], [low, high], ["x"], ["low", "high"])


def margin() -> ca.Function:
    """g = min(max(h − 1 m, distance to the drone − 1 m), distance to the yard's edge); g ≥ 0 is safe."""
    z = ca.SX.sym("z", 9)
    g_drone = ca.fmax(z[6] - HAZARD_ALTITUDE_M, ca.sqrt((z[0] - z[4]) ** 2 + (z[1] - z[5]) ** 2) - RADIUS_M)
    g_yard = ca.fmin(YARD_M[0] - ca.fabs(z[0]), YARD_M[1] - ca.fabs(z[1]))
    return ca.Function("margin", [z], [ca.fmin(g_drone, g_yard), g_drone, g_yard], ["z"], ["g", "g_drone", "g_yard"])


def task_policy() -> ca.Function:
    """A PD controller to the goal: a = clip(1.5 (goal − p) − 2 v)."""
    z = ca.SX.sym("z", 9)
    a = [clip(1.5 * (GOAL_M[i] - z[i]) - 2.0 * z[2 + i], -ACCELERATION_MPS2, ACCELERATION_MPS2) for i in range(2)]
    return ca.Function("task_policy", [z], [ca.vertcat(*a)], ["z"], ["u_e"])


def draw_prior(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """The robot on the yard's left, nearly at rest; the drone 2-4 m up over the middle; b(agile) ~ U[0.02, 0.98]."""
    b_agile = rng.uniform(0.02, 0.98, size=n)
    z = np.column_stack([rng.uniform(-4.0, -2.0, n), rng.uniform(-1.0, 1.0, n), rng.uniform(-0.5, 0.5, (n, 2)),
                         rng.uniform(-1.0, 2.0, n), rng.uniform(-1.5, 1.5, n), rng.uniform(2.0, 4.0, n),
                         1.0 - b_agile, b_agile])
    return z, np.where(rng.uniform(size=n) < b_agile, AGILE, SLOW)  # θ* ~ b_0


def task_completed(states: torch.Tensor) -> torch.Tensor:
    return (states[..., 0] - GOAL_M[0]) ** 2 + (states[..., 1] - GOAL_M[1]) ** 2 <= 0.5**2


hypotheses = BoxTypeHypotheses(family_names=("class",), member_names=(tuple(CLASSES),), type_box=class_boxes(),
                               likelihood_sigma=0.5, thresholds=(0.1,))
declaration = ScenarioDeclaration(
    name="drone_landing", system=InteractionSystem(ego=double_integrator(), opponent=drone(), hypotheses=hypotheses),
    margin=margin(), task_policy=task_policy(), draw_prior=draw_prior, horizon=60, task_completed=task_completed,
    layout={"ego": slice(0, 4), "opponent": slice(4, 7), "belief": slice(7, 9)}, version="3")
