"""The joint (information-space) system z' = F(z, u_e, u_o) = (f(x, u_e, u_o), f_L(b, x, y)), paper eq. 3."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import casadi as ca

from toolbox.belief.hypotheses import BoxTypeHypotheses
from toolbox.dynamics.system import DiscreteSystem

__all__ = ["JointSystem", "BeliefStepBounds", "EgoOpponentSteps", "InteractionSystem"]


class JointSystem(Protocol):
    """What a scenario reads of its joint system F: an :class:`InteractionSystem`, or a
    :class:`~toolbox.dynamics.sensed.SensedInteractionSystem`.

    Attributes:
        ego: the ego's discrete system.
        opponent: the opponent as the game sees it (its control is the opponent's action).
        hypotheses: the opponent's hidden-type model over the physical state.
    """

    @property
    def ego(self) -> DiscreteSystem: ...

    @property
    def opponent(self) -> DiscreteSystem: ...

    @property
    def hypotheses(self) -> BoxTypeHypotheses: ...

    @property
    def physical_dim(self) -> int: ...

    @property
    def state_dim(self) -> int: ...

    @property
    def dt_s(self) -> float: ...

    def joint_step(self) -> ca.Function:
        """F: (z, u_e, u_o) -> z'."""

    def ego_step(self) -> ca.Function:
        """(z, u_e) -> x_e'."""

    def opponent_step(self) -> ca.Function:
        """(z, u_o) -> the rest of z'."""


@runtime_checkable
class BeliefStepBounds(Protocol):
    """A joint system that bounds its belief step over a box of opponent actions
    (:meth:`InteractionSystem.belief_step_bounds`; a sensed system does not)."""

    def belief_step_bounds(self) -> ca.Function: ...


class EgoOpponentSteps:
    """The steps every ego–opponent system shares, on its ``ego`` and ``opponent`` (DiscreteSystems),
    ``physical_dim``, ``state_dim`` and a ``_functions`` cache: dt, the physical step f and the ego part of F.
    """

    ego: DiscreteSystem
    opponent: DiscreteSystem
    _functions: dict

    @property
    def physical_dim(self) -> int:
        """x = (x_e, x_o): defined by every subclass."""
        raise NotImplementedError

    @property
    def state_dim(self) -> int:
        """z: defined by every subclass."""
        raise NotImplementedError

    @property
    def dt_s(self) -> float:
        return self.ego.dt_s

    def _cached(self, name: str, build):
        if name not in self._functions:
            self._functions[name] = build()
        return self._functions[name]

    def physical_step(self) -> ca.Function:
        """f: (x, u_e, u_o) -> x' (u_o is the opponent's control as the game sees it)."""

        def build() -> ca.Function:
            ne = self.ego.state_dim
            x = ca.SX.sym("x", self.physical_dim)
            ue = ca.SX.sym("u_e", self.ego.control_dim)
            uo = ca.SX.sym("u_o", self.opponent.control_dim)
            (xe,) = self.ego.step.call([x[:ne], ue])
            (xo,) = self.opponent.step.call([x[ne:], uo])
            return ca.Function("f", [x, ue, uo], [ca.vertcat(xe, xo)], ["x", "u_e", "u_o"], ["x_next"])

        return self._cached("f", build)

    def ego_step(self) -> ca.Function:
        """(z, u_e) -> x_e': the part of F that depends on u_e only."""

        def build() -> ca.Function:
            ne = self.ego.state_dim
            z = ca.SX.sym("z", self.state_dim)
            ue = ca.SX.sym("u_e", self.ego.control_dim)
            (xe,) = self.ego.step.call([z[:ne], ue])
            return ca.Function("F_ego", [z, ue], [xe], ["z", "u_e"], ["x_e_next"])

        return self._cached("F_ego", build)


@dataclass(frozen=True)
class InteractionSystem(EgoOpponentSteps):
    """An ego and an opponent with separate physical dynamics, plus the ego's belief over the opponent's type.

    The information state is z = (x_e, x_o, b); the observation is the opponent's control, y = u_o.

    Attributes:
        ego: the ego's discrete system (x_e, u_e) -> x_e'.
        opponent: the opponent's discrete system (x_o, u_o) -> x_o'.
        hypotheses: the opponent's hidden-type model over the physical state x = (x_e, x_o).
    """

    ego: DiscreteSystem
    opponent: DiscreteSystem
    hypotheses: BoxTypeHypotheses
    _functions: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.hypotheses.physical_dim != self.physical_dim:
            raise ValueError(
                f"hypotheses.type_box takes a physical state of size {self.hypotheses.physical_dim}, "
                f"but ego + opponent have {self.physical_dim} states"
            )
        if self.hypotheses.control_dim != self.opponent.control_dim:
            raise ValueError("hypotheses' control dimension must equal the opponent's")
        if abs(self.ego.dt_s - self.opponent.dt_s) > 1e-15:
            raise ValueError("ego and opponent must share dt_s")

    @property
    def physical_dim(self) -> int:
        return self.ego.state_dim + self.opponent.state_dim

    @property
    def state_dim(self) -> int:
        return self.physical_dim + self.hypotheses.belief_dim

    def joint_step(self) -> ca.Function:
        """F: (z, u_e, u_o) -> z', the physical step plus the belief update with y = u_o (paper eq. 3)."""

        def build() -> ca.Function:
            np_ = self.physical_dim
            z = ca.SX.sym("z", self.state_dim)
            ue = ca.SX.sym("u_e", self.ego.control_dim)
            uo = ca.SX.sym("u_o", self.opponent.control_dim)
            x, b = z[:np_], z[np_:]
            # the belief update uses the opponent's *applied* (clipped) control, as observed
            uo_applied = ca.fmin(ca.fmax(uo, ca.DM(self.opponent.control_low)), ca.DM(self.opponent.control_high))
            (x_next,) = self.physical_step().call([x, ue, uo])
            (b_next,) = self.hypotheses.belief_update().call([b, x, uo_applied])
            return ca.Function("F", [z, ue, uo], [ca.vertcat(x_next, b_next)], ["z", "u_e", "u_o"], ["z_next"])

        return self._cached("F", build)

    def opponent_step(self) -> ca.Function:
        """(z, u_o) -> (x_o', b'): the part of F that depends on u_o only."""

        def build() -> ca.Function:
            ne, np_ = self.ego.state_dim, self.physical_dim
            z = ca.SX.sym("z", self.state_dim)
            uo = ca.SX.sym("u_o", self.opponent.control_dim)
            uo_applied = ca.fmin(ca.fmax(uo, ca.DM(self.opponent.control_low)), ca.DM(self.opponent.control_high))
            (xo,) = self.opponent.step.call([z[ne:np_], uo])
            (b_next,) = self.hypotheses.belief_update().call([z[np_:], z[:np_], uo_applied])
            return ca.Function("F_opponent", [z, uo], [ca.vertcat(xo, b_next)], ["z", "u_o"], ["x_o_b_next"])

        return self._cached("F_opponent", build)

    def belief_step_bounds(self) -> ca.Function:
        """(z, u_o_lo, u_o_hi) -> (b_next_lo, b_next_hi): bounds of the belief part of F over a box of u_o.

        The applied (clipped) control of a box is the box of the clipped ends (clipping is monotone);
        the bounds are :meth:`~toolbox.belief.hypotheses.BoxTypeHypotheses.belief_update_bounds`.
        """

        def build() -> ca.Function:
            np_ = self.physical_dim
            z = ca.SX.sym("z", self.state_dim)
            lo = ca.SX.sym("u_o_lo", self.opponent.control_dim)
            hi = ca.SX.sym("u_o_hi", self.opponent.control_dim)
            low, high = ca.DM(self.opponent.control_low), ca.DM(self.opponent.control_high)
            applied = [ca.fmin(ca.fmax(v, low), high) for v in (lo, hi)]
            b_lo, b_hi = self.hypotheses.belief_update_bounds().call([z[np_:], z[:np_], *applied])
            return ca.Function("F_belief_bounds", [z, lo, hi], [b_lo, b_hi], ["z", "u_o_lo", "u_o_hi"],
                               ["b_next_lo", "b_next_hi"])

        return self._cached("F_belief_bounds", build)
