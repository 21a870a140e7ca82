"""A discrete-time control system declared with CasADi symbols."""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

__all__ = ["DiscreteSystem"]


@dataclass(frozen=True)
class DiscreteSystem:
    """x' = step(x, u): a CasADi SX Function with named states and a control box.

    Attributes:
        step: ``casadi.Function`` with inputs ``(x, u)`` and output ``x_next``.
        state_names: one name per state coordinate.
        control_names: one name per control coordinate.
        control_low: lower corner of the control box (controls are clipped to it first).
        control_high: upper corner of the control box.
        dt_s: sampling time in seconds.
    """

    step: ca.Function
    state_names: tuple[str, ...]
    control_names: tuple[str, ...]
    control_low: tuple[float, ...]
    control_high: tuple[float, ...]
    dt_s: float

    def __post_init__(self) -> None:
        if self.step.n_in() != 2 or self.step.n_out() != 1:
            raise ValueError("step must be a casadi.Function (x, u) -> x_next")
        nx, nu = self.step.size1_in(0), self.step.size1_in(1)
        if len(self.state_names) != nx or self.step.size1_out(0) != nx:
            raise ValueError(f"state_names must have {nx} entries, got {len(self.state_names)}")
        if len(self.control_names) != nu or len(self.control_low) != nu or len(self.control_high) != nu:
            raise ValueError(f"control_names, control_low and control_high must have {nu} entries")
        if np.any(np.asarray(self.control_low) > np.asarray(self.control_high)):
            raise ValueError("control_low must be <= control_high")
        if not (self.dt_s > 0 and np.isfinite(self.dt_s)):
            raise ValueError(f"dt_s must be positive and finite, got {self.dt_s}")

    @property
    def state_dim(self) -> int:
        return len(self.state_names)

    @property
    def control_dim(self) -> int:
        return len(self.control_names)
