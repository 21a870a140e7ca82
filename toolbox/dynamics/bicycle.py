"""Kinematic bicycle about the rear axle, one RK4 step per sample (scenario spec §2)."""

from __future__ import annotations

import math

import casadi as ca

from toolbox.dynamics.system import DiscreteSystem
from toolbox.symbolic.blocks import clip, rk4_step, wrap_angle

__all__ = ["kinematic_bicycle"]


def kinematic_bicycle(
    *,
    wheelbase_m: float = 2.9,
    dt_s: float = 0.1,
    speed_limits_mps: tuple[float, float] = (0.0, 20.0),
    steering_limit_rad: float = 0.35,
    acceleration_limits_mps2: tuple[float, float] = (-6.0, 4.0),
    steering_rate_limit_radps: float = 2.5,
) -> DiscreteSystem:
    """State (x, y, v, ψ, δ), control (a, ω).

    ẋ = v cos ψ, ẏ = v sin ψ, v̇ = a, ψ̇ = v tan δ / L, δ̇ = ω; controls clipped to their box,
    one RK4 step, then v and δ clipped and ψ wrapped to [-π, π).
    """
    x = ca.SX.sym("x", 5)
    u = ca.SX.sym("u", 2)
    u_low = (acceleration_limits_mps2[0], -steering_rate_limit_radps)
    u_high = (acceleration_limits_mps2[1], steering_rate_limit_radps)

    def vector_field(s: ca.SX, c: ca.SX) -> ca.SX:
        return ca.vertcat(
            s[2] * ca.cos(s[3]),
            s[2] * ca.sin(s[3]),
            c[0],
            s[2] * ca.tan(s[4]) / wheelbase_m,
            c[1],
        )

    u_clipped = ca.vertcat(clip(u[0], u_low[0], u_high[0]), clip(u[1], u_low[1], u_high[1]))
    s = rk4_step(vector_field, x, u_clipped, dt_s)
    x_next = ca.vertcat(
        s[0],
        s[1],
        clip(s[2], speed_limits_mps[0], speed_limits_mps[1]),
        wrap_angle(s[3]),
        clip(s[4], -steering_limit_rad, steering_limit_rad),
    )
    step = ca.Function("bicycle_step", [x, u], [x_next], ["x", "u"], ["x_next"])
    assert math.isfinite(dt_s)
    return DiscreteSystem(
        step=step,
        state_names=("x", "y", "v", "psi", "delta"),
        control_names=("a", "omega"),
        control_low=u_low,
        control_high=u_high,
        dt_s=dt_s,
    )
