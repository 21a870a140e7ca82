"""A planar particle with velocity control: p' = p + dt · clip(v, box)."""

from __future__ import annotations

import casadi as ca

from toolbox.dynamics.system import DiscreteSystem
from toolbox.symbolic.blocks import clip

__all__ = ["velocity_particle"]


def velocity_particle(
    *,
    dt_s: float = 0.1,
    velocity_low_mps: tuple[float, ...] = (-0.75, -8.0),
    velocity_high_mps: tuple[float, ...] = (0.75, 2.0),
    dimension: int = 2,
) -> DiscreteSystem:
    """State p ∈ R^d, control v ∈ R^d clipped to [velocity_low, velocity_high]; exact for constant v."""
    if len(velocity_low_mps) != dimension or len(velocity_high_mps) != dimension:
        raise ValueError(f"velocity bounds must have {dimension} entries")
    p = ca.SX.sym("p", dimension)
    v = ca.SX.sym("v", dimension)
    v_clipped = ca.vertcat(*[clip(v[i], velocity_low_mps[i], velocity_high_mps[i]) for i in range(dimension)])
    step = ca.Function("particle_step", [p, v], [p + dt_s * v_clipped], ["x", "u"], ["x_next"])
    names = ("x_H", "y_H", "z_H")[:dimension] if dimension <= 3 else tuple(f"p{i}" for i in range(dimension))
    return DiscreteSystem(
        step=step,
        state_names=names,
        control_names=tuple(f"v_{n}" for n in names),
        control_low=tuple(velocity_low_mps),
        control_high=tuple(velocity_high_mps),
        dt_s=dt_s,
    )
