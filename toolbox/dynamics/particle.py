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
    state_names: tuple[str, ...] | None = None,
) -> DiscreteSystem:
    """State p ∈ R^d, control v ∈ R^d clipped to [velocity_low, velocity_high]; exact for constant v.

    Args:
        dt_s: the sampling time.
        velocity_low_mps: the lower corner of the velocity box, d entries.
        velocity_high_mps: the upper corner of the velocity box, d entries.
        dimension: d.
        state_names: one name per coordinate (the controls are named ``v_<name>``). Default: the running
            example's pedestrian ``("x_H", "y_H")`` for d = 2, else ``("p_1", ..., "p_d")``.

    Raises:
        ValueError: bounds or ``state_names`` without d entries.
    """
    if len(velocity_low_mps) != dimension or len(velocity_high_mps) != dimension:
        raise ValueError(f"velocity bounds must have {dimension} entries")
    if state_names is not None and (len(state_names) != dimension
                                    or not all(isinstance(n, str) and n for n in state_names)):
        raise ValueError(f"state_names must be {dimension} nonempty strings, got {state_names!r}")
    p = ca.SX.sym("p", dimension)
    v = ca.SX.sym("v", dimension)
    v_clipped = ca.vertcat(*[clip(v[i], velocity_low_mps[i], velocity_high_mps[i]) for i in range(dimension)])
    step = ca.Function("particle_step", [p, v], [p + dt_s * v_clipped], ["x", "u"], ["x_next"])
    if state_names is not None:
        names = tuple(state_names)
    else:  # only the planar default is the running example's human; other dimensions name no agent
        names = ("x_H", "y_H") if dimension == 2 else tuple(f"p_{i + 1}" for i in range(dimension))
    return DiscreteSystem(
        step=step,
        state_names=names,
        control_names=tuple(f"v_{n}" for n in names),
        control_low=tuple(velocity_low_mps),
        control_high=tuple(velocity_high_mps),
        dt_s=dt_s,
    )
