"""The joint system with a noisy sensor: z' = F(z, u_e, (u_o, w)), the hybrid belief updated from y = h(x_o') + w.

The information state is z = (x_e, x_o, b, s, c): the ego, the opponent's true state (for the
margin and the simulator), the type belief b, the tracker's Gaussian s = (μ, tril L) and the
confidence signals c of the last update. The sensor error w is part of the opponent's action, boxed by
``noise_bound``: in the safety game it is a worst-case disturbance inside that box (it enlarges every
type box by the same noise box), and a simulated sensor draws it at random (see
:class:`toolbox.scenarios.vehicle_pedestrian_noisy.GaussianSensorOpponent`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import casadi as ca

from toolbox.belief.hybrid import HybridTypeBelief
from toolbox.belief.hypotheses import BoxTypeHypotheses
from toolbox.dynamics.joint import EgoOpponentSteps
from toolbox.dynamics.system import DiscreteSystem

__all__ = ["SensedInteractionSystem"]


@dataclass(frozen=True)
class SensedInteractionSystem(EgoOpponentSteps):
    """An ego and an opponent, with the ego's hybrid belief fed by a noisy sensor of the opponent.

    Attributes:
        ego: the ego's discrete system (x_e, u_e) -> x_e'.
        agent: the opponent's physical system (x_o, u_o) -> x_o'.
        belief: the hybrid belief (types × tracker) over the opponent; its ``physical_estimate`` takes
            x_known = x_e.
        sensor: ``casadi.Function`` x_o -> y, the true noise-free measurement (the tracker's
            observation model is the ego's model of it).
        noise_bound: w ∈ [−noise_bound, noise_bound] per measurement coordinate.
    """

    ego: DiscreteSystem
    agent: DiscreteSystem
    belief: HybridTypeBelief
    sensor: ca.Function
    noise_bound: tuple[float, ...]
    _functions: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        m = self.belief.tracker.measurement_dim
        if len(self.noise_bound) != m or any(not (w >= 0.0) for w in self.noise_bound):
            raise ValueError(f"noise_bound must have {m} nonnegative entries, got {self.noise_bound}")
        if self.sensor.size1_in(0) != self.agent.state_dim or self.sensor.size1_out(0) != m:
            raise ValueError(f"sensor must map x_o ({self.agent.state_dim}) to y ({m})")
        if self.belief.known_dim != self.ego.state_dim:
            raise ValueError("the belief's physical_estimate must take x_known = x_e")
        if self.belief.hypotheses.physical_dim != self.physical_dim:
            raise ValueError("the type boxes must take the physical state (x_e, x_o)")
        if abs(self.ego.dt_s - self.agent.dt_s) > 1e-15:
            raise ValueError("ego and opponent must share dt_s")

    # ---- the game's view: the opponent's action is (u_o, w) ---------------------------------------
    # EgoOpponentSteps declares ``opponent`` as a plain attribute: InteractionSystem's dataclass field (a
    # property there would become that field's default); here it is derived, so read-only
    @property
    def opponent(self) -> DiscreteSystem:  # type: ignore[override]
        """The opponent as the game sees it: control (u_o, w), the sensor error w ignored by the physics."""

        def build() -> DiscreteSystem:
            a = self.agent
            x = ca.SX.sym("x", a.state_dim)
            uw = ca.SX.sym("u", a.control_dim + len(self.noise_bound))
            (x_next,) = a.step.call([x, uw[:a.control_dim]])
            noise_names = tuple(f"w_{k}" for k in range(len(self.noise_bound)))
            return DiscreteSystem(step=ca.Function("sensed_opponent_step", [x, uw], [x_next], ["x", "u"], ["x_next"]),
                                  state_names=a.state_names, control_names=a.control_names + noise_names,
                                  control_low=tuple(a.control_low) + tuple(-w for w in self.noise_bound),
                                  control_high=tuple(a.control_high) + tuple(self.noise_bound), dt_s=a.dt_s)

        return self._cached("opponent", build)

    @property
    def hypotheses(self) -> BoxTypeHypotheses:
        """The type boxes over (u_o, w): U_θ(x) × [−noise_bound, noise_bound]."""

        def build() -> BoxTypeHypotheses:
            h = self.belief.hypotheses
            x = ca.SX.sym("x", h.physical_dim)
            low, high = h.type_box(x)
            w = ca.DM(list(self.noise_bound)).T
            ones = ca.DM.ones(h.n_types, 1)
            box = ca.Function("sensed_type_box", [x], [ca.horzcat(low, -ones @ w), ca.horzcat(high, ones @ w)],
                              ["x"], ["low", "high"])
            return BoxTypeHypotheses(family_names=h.family_names, member_names=h.member_names, type_box=box,
                                     likelihood_sigma=h.likelihood_sigma, thresholds=h.thresholds,
                                     belief_floor=h.belief_floor)

        return self._cached("hypotheses", build)

    # ---- sizes ----------------------------------------------------------------------------------
    @property
    def physical_dim(self) -> int:
        return self.ego.state_dim + self.agent.state_dim

    @property
    def state_dim(self) -> int:
        return self.physical_dim + self.belief.state_dim

    def layout(self) -> dict[str, slice]:
        """Where each part of z sits."""
        ne, np_ = self.ego.state_dim, self.physical_dim
        nb, ns = self.belief.type_dim, self.belief.gaussian_dim
        nm = self.belief.tracker.state_dim
        return {"ego": slice(0, ne), "opponent": slice(ne, np_), "physical": slice(0, np_),
                "belief": slice(np_, np_ + nb), "tracker": slice(np_ + nb, np_ + nb + ns),
                "tracker_mean": slice(np_ + nb, np_ + nb + nm),
                "tracker_cholesky": slice(np_ + nb + nm, np_ + nb + ns),
                "confidence": slice(np_ + nb + ns, self.state_dim)}

    # ---- symbolic steps -------------------------------------------------------------------------
    def _opponent_and_belief(self, z: ca.SX, uo: ca.SX) -> ca.SX:
        """(x_o', b', s', c') from z and the opponent's action (u_o, w)."""
        ne, np_ = self.ego.state_dim, self.physical_dim
        nb, ns = self.belief.type_dim, self.belief.gaussian_dim
        uo_applied = ca.fmin(ca.fmax(uo, ca.DM(self.opponent.control_low)), ca.DM(self.opponent.control_high))
        (xo,) = self.opponent.step.call([z[ne:np_], uo_applied])
        (y_clean,) = self.sensor.call([xo])
        y = y_clean + uo_applied[self.agent.control_dim:]  # y = h(x_o') + w
        b, s = z[np_:np_ + nb], z[np_ + nb:np_ + nb + ns]
        b_next, s_next, min_nis, log_evidence = self.belief.update().call([b, s, z[:ne], y])
        return ca.vertcat(xo, b_next, s_next, min_nis, log_evidence)

    def joint_step(self) -> ca.Function:
        """F: (z, u_e, (u_o, w)) -> z'."""

        def build() -> ca.Function:
            ne = self.ego.state_dim
            z = ca.SX.sym("z", self.state_dim)
            ue = ca.SX.sym("u_e", self.ego.control_dim)
            uo = ca.SX.sym("u_o", self.opponent.control_dim)
            (xe,) = self.ego.step.call([z[:ne], ue])
            return ca.Function("F", [z, ue, uo], [ca.vertcat(xe, self._opponent_and_belief(z, uo))],
                               ["z", "u_e", "u_o"], ["z_next"])

        return self._cached("F", build)

    def opponent_step(self) -> ca.Function:
        """(z, (u_o, w)) -> (x_o', b', s', c')."""

        def build() -> ca.Function:
            z = ca.SX.sym("z", self.state_dim)
            uo = ca.SX.sym("u_o", self.opponent.control_dim)
            return ca.Function("F_opponent", [z, uo], [self._opponent_and_belief(z, uo)], ["z", "u_o"],
                               ["x_o_b_next"])

        return self._cached("F_opponent", build)

