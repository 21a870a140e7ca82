"""The 18-D vehicle–pedestrian scenario, symbolically (shared/scenario-vehicle-pedestrian.md §1–§6).

Everything the scenario *is* lives here as CasADi expressions: dynamics, hypotheses, margin and
task policy. :mod:`toolbox.scenarios.vehicle_pedestrian` wraps it with batched numerics.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca

from toolbox.belief.hypotheses import BoxTypeHypotheses
from toolbox.dynamics.bicycle import kinematic_bicycle
from toolbox.dynamics.joint import InteractionSystem
from toolbox.dynamics.particle import velocity_particle
from toolbox.scenarios.presentation import Presentation
from toolbox.symbolic.blocks import clip

__all__ = ["VehiclePedestrianParameters", "PriorBox", "NARROW_PARAMETERS", "build_system", "build_margin",
           "build_task_policy", "build_value_features", "build_presentation", "left_road_edge", "GOALS_M"]

GOALS_M = ((65.0, 0.0), (75.0, 0.0), (85.0, 0.0), (95.0, 0.0), (105.0, 0.0),
           (60.0, 11.5), (75.0, 17.0), (90.0, 22.5), (105.0, 22.5))


@dataclass(frozen=True)
class PriorBox:
    """Uniform ranges of P_0 before rejection on g (spec §6); logits ~ U[0, logit_max]."""

    x_m: tuple[float, float] = (0.0, 100.0)
    y_m: tuple[float, float] = (0.0, 10.0)
    v_mps: tuple[float, float] = (13.0, 18.0)
    psi_rad: tuple[float, float] = (-0.5, 0.5)
    delta_rad: tuple[float, float] = (-0.35, 0.35)
    x_h_m: tuple[float, float] = (75.0, 95.0)
    y_h_m: tuple[float, float] = (0.0, 22.5)
    logit_max: float = 5.0

    def __post_init__(self) -> None:
        for name in ("x_m", "y_m", "v_mps", "psi_rad", "delta_rad", "x_h_m", "y_h_m"):
            lo, hi = getattr(self, name)
            if not lo <= hi:
                raise ValueError(f"PriorBox.{name} must be an interval (low <= high), got {(lo, hi)}")
        if not self.logit_max >= 0.0:
            raise ValueError(f"PriorBox.logit_max must be >= 0, got {self.logit_max}")


@dataclass(frozen=True)
class VehiclePedestrianParameters:
    """Everything that defines a vehicle–pedestrian scenario, with units (spec §2–§6): the physical set D,
    the class boxes, goals and likelihood, the margin and road geometry, the task and its completion
    rule, and the prior box P_0. Frozen: a variant is ``dataclasses.replace(base, ...)``.

    The road is straight on the right (y = 0); its left edge is ``road_width_start_m`` up to
    ``road_widening_x_m[0]`` and widens linearly to ``road_width_end_m`` at ``road_widening_x_m[1]``
    (equal widths: a straight road). Completion: x ≥ ``goal_x_m`` within ``horizon_steps`` steps.
    """

    dt_s: float = 0.1
    wheelbase_m: float = 2.9
    opponent_velocity_low_mps: tuple[float, float] = (-0.75, -8.0)
    opponent_velocity_high_mps: tuple[float, float] = (0.75, 2.0)
    class_names: tuple[str, ...] = ("ped", "seg")
    class_velocity_low_mps: tuple[tuple[float, float], ...] = ((-0.75, -2.0), (-0.75, -8.0))
    class_velocity_high_mps: tuple[tuple[float, float], ...] = ((0.75, 2.0), (0.75, 0.0))
    goals_m: tuple[tuple[float, float], ...] = GOALS_M
    goal_gain_per_s: tuple[float, float] = (-0.4, -0.4)
    type_box_half_width_mps: tuple[float, float] = (0.2, 3.0)
    likelihood_sigma_mps: float = 16.0 / math.sqrt(2.0)
    class_threshold: float = 0.2
    goal_threshold: float = 0.05
    belief_floor: float = 1e-6
    footprint_length_m: float = 4.5
    footprint_half_width_m: float = 0.9
    collision_radius_m: float = 3.0
    yaw_limit_rad: float = 1.5707
    lane_y_ref_m: float = 4.0
    speed_ref_mps: float = 15.0
    goal_x_m: float = 110.0
    horizon_steps: int = 100
    road_width_start_m: float = 11.5
    road_width_end_m: float = 22.5
    road_widening_x_m: tuple[float, float] = (60.0, 90.0)
    prior: PriorBox = PriorBox()

    def __post_init__(self) -> None:
        for name in ("opponent_velocity_low_mps", "opponent_velocity_high_mps", "goal_gain_per_s",
                     "type_box_half_width_mps", "road_widening_x_m"):
            if len(getattr(self, name)) != 2:
                raise ValueError(f"{name} must have 2 entries, got {getattr(self, name)!r}")
        lo_d, hi_d = self.opponent_velocity_low_mps, self.opponent_velocity_high_mps
        if not all(lo_d[j] <= hi_d[j] for j in range(2)):
            raise ValueError(f"the physical set D must be a box, got low {lo_d} and high {hi_d}")
        if not (len(self.class_names) == len(self.class_velocity_low_mps) == len(self.class_velocity_high_mps)):
            raise ValueError("class_names, class_velocity_low_mps and class_velocity_high_mps must have one entry "
                             "per class")
        for name, lo, hi in zip(self.class_names, self.class_velocity_low_mps, self.class_velocity_high_mps):
            if not all(lo_d[j] <= lo[j] <= hi[j] <= hi_d[j] for j in range(2)):
                raise ValueError(f"class box {name!r} [{lo}, {hi}] must be a box inside D [{lo_d}, {hi_d}]")
        if not (self.road_width_start_m > 0.0 and self.road_width_end_m > 0.0):
            raise ValueError(f"road widths must be positive, got {self.road_width_start_m}, {self.road_width_end_m}")
        if not self.road_widening_x_m[0] < self.road_widening_x_m[1]:
            raise ValueError(f"road_widening_x_m must be increasing, got {self.road_widening_x_m}")
        if self.horizon_steps <= 0 or self.dt_s <= 0:
            raise ValueError(f"horizon_steps and dt_s must be positive, got {self.horizon_steps}, {self.dt_s}")

    @property
    def road_width_max_m(self) -> float:
        return max(self.road_width_start_m, self.road_width_end_m)


# The discriminating variant (docs/results.md, "Where belief-space reasoning pays"): a Segway class that is
# fast in both lateral directions, D its union with the pedestrian box, and a straight 11.5 m road with the
# humans starting on it. A worst-case physical filter can then neither pass above nor below the human.
NARROW_PARAMETERS = VehiclePedestrianParameters(
    opponent_velocity_low_mps=(-0.75, -8.0), opponent_velocity_high_mps=(0.75, 8.0),
    class_velocity_low_mps=((-0.75, -2.0), (-0.75, -8.0)), class_velocity_high_mps=((0.75, 2.0), (0.75, 8.0)),
    road_width_start_m=11.5, road_width_end_m=11.5,
    prior=PriorBox(y_h_m=(0.0, 11.5)),
)


def _type_box_function(p: VehiclePedestrianParameters) -> ca.Function:
    """U_ck(x) = [n_ck − ε, n_ck + ε] ∩ U_c, n_ck = clip(K ⊙ (p_H − g_k), U_c)  (spec §3)."""
    x = ca.SX.sym("x", 7)
    p_h = x[5:7]
    lows, highs = [], []
    for c_low, c_high in zip(p.class_velocity_low_mps, p.class_velocity_high_mps):
        for gx, gy in p.goals_m:
            nominal = [
                clip(p.goal_gain_per_s[j] * (p_h[j] - (gx, gy)[j]), c_low[j], c_high[j]) for j in range(2)
            ]
            lows.append(ca.horzcat(*[ca.fmax(nominal[j] - p.type_box_half_width_mps[j], c_low[j]) for j in range(2)]))
            highs.append(ca.horzcat(*[ca.fmin(nominal[j] + p.type_box_half_width_mps[j], c_high[j]) for j in range(2)]))
    return ca.Function("type_box", [x], [ca.vertcat(*lows), ca.vertcat(*highs)], ["x"], ["low", "high"])


def build_system(p: VehiclePedestrianParameters) -> InteractionSystem:
    """The 18-D joint system: bicycle (5) + particle (2) + belief over class (2) and goal (9)."""
    ego = kinematic_bicycle(wheelbase_m=p.wheelbase_m, dt_s=p.dt_s)
    opponent = velocity_particle(
        dt_s=p.dt_s, velocity_low_mps=p.opponent_velocity_low_mps, velocity_high_mps=p.opponent_velocity_high_mps
    )
    hypotheses = BoxTypeHypotheses(
        family_names=("class", "goal"),
        member_names=(p.class_names, tuple(f"g{k + 1}" for k in range(len(p.goals_m)))),
        type_box=_type_box_function(p),
        likelihood_sigma=p.likelihood_sigma_mps,
        thresholds=(p.class_threshold, p.goal_threshold),
        belief_floor=p.belief_floor,
    )
    return InteractionSystem(ego=ego, opponent=opponent, hypotheses=hypotheses)


def left_road_edge(x_m: ca.SX, p: VehiclePedestrianParameters | None = None) -> ca.SX:
    """The left road edge y_left(x): ``road_width_start_m`` up to ``road_widening_x_m[0]``, linear to
    ``road_width_end_m`` at ``road_widening_x_m[1]``. The paper's parameters give
    5 + clip(6.5 + 11 (x − 60)/30, 6.5, 17.5): 11.5 m up to x = 60, 22.5 m from x = 90."""
    p = p or VehiclePedestrianParameters()
    w0, w1 = p.road_width_start_m, p.road_width_end_m
    if w0 == w1:
        return ca.DM(w0) + 0.0 * x_m
    x0, x1 = p.road_widening_x_m
    # written as 5 + clip(…) so that the paper's road is evaluated exactly as before, bit for bit
    offset = 5.0
    return offset + clip((w0 - offset) + (w1 - w0) * (x_m - x0) / (x1 - x0), min(w0, w1) - offset,
                         max(w0, w1) - offset)


def build_margin(p: VehiclePedestrianParameters) -> ca.Function:
    """g(z) = min(g_road, g_col, g_yaw) and its three parts (spec §5); g ≥ 0 safe."""
    z = ca.SX.sym("z", 18)
    x, y, psi = z[0], z[1], z[3]
    c, s = ca.cos(psi), ca.sin(psi)
    corners = []
    for bx in (0.0, p.footprint_length_m):
        for by in (-p.footprint_half_width_m, p.footprint_half_width_m):
            corners.append((x + bx * c - by * s, y + bx * s + by * c))
    g_road = ca.mmin(ca.vertcat(*[ca.fmin(cy, left_road_edge(cx, p) - cy) for cx, cy in corners]))
    half = 0.5 * p.footprint_length_m
    centre_x, centre_y = x + half * c, y + half * s
    g_col = ca.sqrt((centre_x - z[5]) ** 2 + (centre_y - z[6]) ** 2) - p.collision_radius_m
    g_yaw = p.yaw_limit_rad - ca.fabs(psi)
    g = ca.fmin(g_road, ca.fmin(g_col, g_yaw))
    return ca.Function("margin", [z], [g, g_road, g_col, g_yaw], ["z"], ["g", "g_road", "g_col", "g_yaw"])


def build_presentation(p: VehiclePedestrianParameters) -> Presentation:
    """How the study draws the scenario: the ego's x–y slice at v = 15 m/s, ψ = δ = 0 with the human at
    (85, 10) m and uniform beliefs, the road's two edges (y = 0 and ``left_road_edge``: widening for the
    paper's parameters, straight for the narrow variant's), the human, and b(ped) over time."""
    z = ca.SX.sym("z", 18)
    edges = ca.Function("road_edges", [z], [z[1], left_road_edge(z[0], p) - z[1]], ["z"], ["right", "left"])
    reference = (0.0, 4.0, 15.0, 0.0, 0.0, 85.0, 10.0, 0.5, 0.5) + (1.0 / 9,) * 9
    return Presentation(
        reference_state=reference, axes=(0, 1), axis_labels=("ego x [m]", "ego y [m]"),
        extent=((0.0, 110.0), (-1.0, p.road_width_max_m + 0.5)), boundaries={"road edges": edges},
        path_boundaries=("road edges",), markers={"human": (5, 6)},
        paths={"ego (rear axle)": (0, 1), "human": (5, 6)}, path_axis_labels=("x [m]", "y [m]"),
        title=f"x–y slice (v={reference[2]:.0f} m/s, ψ={reference[3]:.2f})", belief_index=7)


def build_task_policy(p: VehiclePedestrianParameters) -> ca.Function:
    """π_task: the human-agnostic lane keeper of spec §6."""
    z = ca.SX.sym("z", 18)
    y, v, psi, delta = z[1], z[2], z[3], z[4]
    v_safe = ca.fmax(v, 1.0)
    psi_des = -ca.asin(clip((y - p.lane_y_ref_m) / v_safe, -0.5, 0.5))
    delta_des = clip(ca.atan(2.0 * p.wheelbase_m * (psi_des - psi) / v_safe), -0.35, 0.35)
    omega = clip(8.0 * (delta_des - delta), -2.5, 2.5)
    accel = clip(p.speed_ref_mps - v, -6.0, 4.0)
    return ca.Function("task_policy", [z], [ca.vertcat(accel, omega)], ["z"], ["u_e"])


def build_value_features(p: VehiclePedestrianParameters, *, physical_only: bool = False,
                         inference: bool = False) -> ca.Function:
    """φ(z): scaled state plus hand-picked geometric features for the value/policy networks.

    Features: scaled z; the margin and its parts; the human in the car's frame and its distance;
    the road edges at the car; and, unless ``physical_only``, the beliefs, the plausibility
    indicators b ≥ ε, and the bounding box of Û(z). The physical baseline sees z[0:7] only.
    """
    z = ca.SX.sym("z", 18)
    x, y, v, psi, delta, xh, yh = (z[i] for i in range(7))
    g, g_road, g_col, g_yaw = build_margin(p).call([z])
    c, s = ca.cos(psi), ca.sin(psi)
    dx, dy = xh - x, yh - y
    rel_x, rel_y = c * dx + s * dy, -s * dx + c * dy
    dist = ca.sqrt(dx**2 + dy**2)
    y_left = left_road_edge(x, p)
    feats = [
        (x - 55.0) / 30.0, (y - 5.0) / 4.0, (v - 12.0) / 5.0, psi * 2.0, delta * 4.0,
        (xh - 85.0) / 10.0, (yh - 11.0) / 7.0,
        ca.fmin(g, 5.0) / 2.0, ca.fmin(g_road, 5.0) / 2.0, ca.fmin(g_col, 30.0) / 10.0, g_yaw,
        rel_x / 20.0, rel_y / 10.0, ca.fmin(dist, 60.0) / 20.0, (y_left - y) / 10.0,
        ca.cos(psi), ca.sin(psi),
    ]
    if not physical_only:
        system = build_system(p)
        h = system.hypotheses
        b = z[7:18]
        feats += [b[i] for i in range(11)]
        feats += [ca.if_else(b[i] >= p.class_threshold, 1.0, 0.0) for i in range(2)]
        feats += [ca.if_else(b[2 + i] >= p.goal_threshold, 1.0, 0.0) for i in range(9)]
        low, high = h.type_box(z[:7])
        (mask,) = h.plausible().call([b, ca.DM([p.class_threshold, p.goal_threshold])])
        box = []
        for j in range(2):
            lo = ca.mmin(ca.vertcat(*[ca.if_else(mask[i], low[i, j], 100.0) for i in range(h.n_types)]))
            hi = ca.mmax(ca.vertcat(*[ca.if_else(mask[i], high[i, j], -100.0) for i in range(h.n_types)]))
            box += [lo, hi]
        feats += [box[0] / 0.75, box[1] / 0.75, box[2] / 4.0, box[3] / 4.0]
        if inference:
            # P(θ* plausible) under the calibrated prior b: the chance that inference can hold at t = 0
            # (summed from an SX zero, which CasADi folds away as it does the int 0 of a plain sum)
            class_mass = sum((ca.if_else(b[i] >= p.class_threshold, b[i], 0.0) for i in range(2)), ca.SX(0))
            goal_mass = sum((ca.if_else(b[2 + i] >= p.goal_threshold, b[2 + i], 0.0) for i in range(9)), ca.SX(0))
            feats += [class_mass, goal_mass, class_mass * goal_mass]
    name = "physical_features" if physical_only else ("inference_features" if inference else "belief_features")
    return ca.Function(name, [z], [ca.vertcat(*feats)], ["z"], ["features"])
