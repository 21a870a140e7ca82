"""A scenario: a symbolic interaction system plus margin, task policy and P_0, with batched torch numerics.

The opponent sets (Û(z), D) live in :mod:`toolbox.scenarios.bounds`, input checks in
:mod:`toolbox.scenarios.validation`, the frozen declaration in :mod:`toolbox.scenarios.declaration`; their
names are re-exported here.

Every batched number here comes from lowering a CasADi Function (``toolbox.symbolic.lowering``);
nothing is re-typed by hand.
"""

from __future__ import annotations

import abc
from collections.abc import Mapping
from dataclasses import dataclass

import casadi as ca
import numpy as np
import torch

from toolbox.checks import check_positive_int
from toolbox.dynamics.joint import BeliefStepBounds, JointSystem
from toolbox.scenarios.validation import check_batch, check_beliefs
from toolbox.symbolic.adapters import outputs
from toolbox.scenarios.bounds import FullBound, InferredBound, OpponentBound, candidate_box, compact_candidates
from toolbox.symbolic.boxes import box_vertices_and_centre
from toolbox.symbolic.lowering import lower

__all__ = ["InteractionScenario", "InitialStates", "OpponentBound", "InferredBound", "FullBound", "candidate_box",
           "box_vertices_and_centre", "compact_candidates", "compile_default", "identity_view",
           "check_information_view"]


COMPILE_ENVIRONMENT_VARIABLE = "TOOLBOX_COMPILE"


def identity_view(state_dim: int) -> ca.Function:
    """The default information view: z -> z (F and Û read the state itself)."""
    z = ca.SX.sym("z", state_dim)
    return ca.Function("information_view", [z], [z], ["z"], ["z_view"])


def check_information_view(view, state_dim: int) -> ca.Function | None:
    """``view`` if it is a CasADi Function z -> z of size ``state_dim`` (one input, one output), or None for None.

    Raises:
        ValueError: naming ``information_view`` and the expected shape.
    """
    if view is None:
        return None
    if not isinstance(view, ca.Function):
        raise ValueError(f"information_view must be a casadi.Function z -> z or None, got {type(view).__name__}")
    if (view.n_in() != 1 or view.n_out() != 1 or view.numel_in(0) != state_dim or view.numel_out(0) != state_dim
            or view.size2_in(0) != 1 or view.size2_out(0) != 1):
        raise ValueError(f"information_view must map one ({state_dim}, 1) input to one ({state_dim}, 1) output, got "
                         f"{view.n_in()} inputs {[view.size_in(i) for i in range(view.n_in())]} and {view.n_out()} "
                         f"outputs {[view.size_out(i) for i in range(view.n_out())]}")
    return view


def compile_default() -> bool:
    """The default of a scenario's ``compile`` option: ``TOOLBOX_COMPILE`` set (and not 0/false/no).

    Read once, when a scenario is constructed with ``compile=None``; nothing else reads it.
    """
    import os

    return os.environ.get(COMPILE_ENVIRONMENT_VARIABLE, "0").strip().lower() not in ("", "0", "false", "no")


@dataclass(frozen=True)
class InitialStates:
    """A batch of initial information states and the opponent's latent true types.

    Attributes:
        states: (n, state_dim) information states z_0.
        true_types: (n,) joint-type index θ* of each trial.
        n_drawn: how many raw draws were made to get them (rejection sampling).
    """

    states: torch.Tensor
    true_types: torch.Tensor
    n_drawn: int

    def __len__(self) -> int:
        return int(self.states.shape[0])

    def subset(self, index: torch.Tensor | slice) -> "InitialStates":
        return InitialStates(self.states[index], self.true_types[index], self.n_drawn)


class InteractionScenario(abc.ABC):
    """Batched numerics for a joint system (:class:`~toolbox.dynamics.joint.JointSystem`: an
    :class:`~toolbox.dynamics.joint.InteractionSystem` or a :class:`~toolbox.dynamics.sensed.SensedInteractionSystem`).

    Subclasses declare the margin, task policy and initial-state distribution; this base class
    lowers them all to torch once and validates every public input. What some scenarios add (networks,
    training, a physical baseline, their own ego candidates) is declared by the capability protocols
    of :mod:`toolbox.scenarios.capabilities`.

    States are (B, state_dim) tensors of ``dtype`` on ``device``; actions (B, m).

    Args:
        system: the joint system.
        margin: g(z).
        task_policy: π_task(z).
        horizon: T, steps.
        dtype: of states and numerics.
        device: of states and numerics.
        compile: fuse the lowered programs with ``torch.compile`` (:func:`~toolbox.symbolic.lowering.lower`);
            ``None`` (default) reads ``TOOLBOX_COMPILE`` once, here (:func:`compile_default`).
        information_view: what F and Û read, a CasADi Function z -> z of the same size (``None``, the
            default: the identity, z itself). Composed into every place F and Û are evaluated for a
            decision: :meth:`successors`, :meth:`successors_grid`, :meth:`ego_successors`,
            :meth:`opponent_successors`, the interval twins (:meth:`successor_box`,
            :meth:`opponent_successor_interval`), :meth:`opponent_candidates`, :meth:`in_inferred_bound`,
            :meth:`plausible_types`, :meth:`type_boxes` (so :meth:`inferred_bounding_box` and
            :meth:`project_to_inferred_bound`), and, symbolically, the one-state CasADi backend
            (:mod:`toolbox.filters.online`). The simulator's :meth:`step`, the margin g, π_task, the true
            type box A*(x) and its projection read the raw state z. A scenario whose sensor is noisy declares
            here that the ego predicts from its estimate (e.g. the estimated human position in place of the
            true one).

    Raises:
        ValueError: ``information_view`` is not a CasADi Function of one input and one output of size
            ``state_dim``.
    """

    name: str = "scenario"

    def __init__(
        self,
        system: JointSystem,
        margin: ca.Function,
        task_policy: ca.Function,
        *,
        horizon: int,
        dtype: torch.dtype = torch.float32,
        device: str | torch.device = "cpu",
        compile: bool | None = None,
        information_view: ca.Function | None = None,
    ) -> None:
        if horizon <= 0:
            raise ValueError(f"horizon must be positive, got {horizon}")
        self.system = system
        self.horizon = int(horizon)
        self.dtype = dtype
        self.device = torch.device(device)
        self.margin_function = margin
        self.task_policy_function = task_policy
        h = system.hypotheses
        if compile is not None and not isinstance(compile, bool):
            raise ValueError(f"compile must be True, False or None (the TOOLBOX_COMPILE default), got {compile!r}")
        self.compiled = compile_default() if compile is None else compile
        self.declared_view = check_information_view(information_view, system.state_dim)
        # the identity is not composed at all: the scenarios without a view keep their numerics bit for bit
        self._view = None if self.declared_view is None else self.lower(self.declared_view)
        self._joint_step = self.lower(system.joint_step())
        self._ego_step = self.lower(system.ego_step())
        self._opponent_step = self.lower(system.opponent_step())
        self._margin = self.lower(margin)
        self._task = self.lower(task_policy)
        self._candidates = self.lower(h.inferred_bound())
        self._contains = self.lower(h.inferred_bound_contains())
        self._project = self.lower(h.project_to_true_type())
        self._true_box = lower(h.true_type_box())
        self._type_box = lower(h.type_box)
        self._belief_update = lower(h.belief_update())
        self._plausible = lower(h.plausible())
        self.default_thresholds = tuple(h.thresholds)
        self._box_twins: tuple | None = None  # successor_box's twins, lowered on first use

    @property
    def declaration(self):
        """This scenario as a frozen :class:`~toolbox.scenarios.declaration.ScenarioDeclaration`: the system
        (dynamics and hypotheses), g, π_task, P_0, T, completion, the information view, and (where the
        scenario has them) its ``layout``, ``draw_training_states``, parameters, ``version``, ``presentation``,
        feature maps (:meth:`declared_features`) and E(z) (:meth:`declared_ego_candidates`); a
        :class:`~toolbox.scenarios.declaration.DeclaredScenario` built from it is an equivalent scenario."""
        from toolbox.scenarios.declaration import ScenarioDeclaration

        ego_candidates, task_index = self.declared_ego_candidates()
        return ScenarioDeclaration(name=self.name, system=self.system, margin=self.margin_function,
                                   task_policy=self.task_policy_function, draw_prior=self.draw_prior,
                                   horizon=self.horizon, task_completed=self.task_completed,
                                   information_view=self.declared_view, layout=getattr(self, "layout", None),
                                   training_states=getattr(self, "draw_training_states", None),
                                   parameters=self.declared_parameters(), version=getattr(self, "version", None),
                                   presentation=getattr(self, "presentation", None),
                                   features=self.declared_features(), ego_candidates=ego_candidates,
                                   task_candidate_index=task_index)

    def declared_features(self):
        """What :attr:`declaration` records as the feature maps (name -> CasADi Function of z), or None (the
        declaration's defaults); a scenario whose networks read maps of its own returns them."""
        return None

    def declared_ego_candidates(self):
        """What :attr:`declaration` records as E(z): ``(CasADi Function z -> (m_e × I), task column)``, or
        ``(None, None)`` (the declaration's default grid)."""
        return None, None

    def declared_parameters(self):
        """What :attr:`declaration` records as the frozen parameters (hashed by its fingerprint): the
        scenario's ``parameters`` attribute, or None."""
        return getattr(self, "parameters", None)

    @property
    def information_view(self) -> ca.Function:
        """What F and Û read: the declared CasADi Function z -> z, or the identity if none was declared."""
        return self.declared_view if self.declared_view is not None else identity_view(self.state_dim)

    def information_states(self, states: torch.Tensor) -> torch.Tensor:
        """The information view of ``states`` (…, n) -> (…, n): what F and Û read (``states`` itself when
        the scenario declares no view). No input checks."""
        if self._view is None:
            return states
        return outputs(self._view(states))[0]

    def lower(self, function: ca.Function):
        """``function`` lowered to torch, fused with ``torch.compile`` if the scenario was built with
        ``compile=True``: for the scenario's own Functions (dynamics, margin, features, …)."""
        return lower(function, compile=self.compiled)

    # ---- sizes ----------------------------------------------------------------------------------
    @property
    def state_dim(self) -> int:
        return self.system.state_dim

    @property
    def physical_dim(self) -> int:
        return self.system.physical_dim

    @property
    def ego_control_dim(self) -> int:
        return self.system.ego.control_dim

    @property
    def opponent_control_dim(self) -> int:
        return self.system.opponent.control_dim

    @property
    def n_types(self) -> int:
        return self.system.hypotheses.n_types

    @property
    def dt_s(self) -> float:
        return self.system.dt_s

    def _tensor(self, values) -> torch.Tensor:
        return torch.as_tensor(np.asarray(values, dtype=np.float64), dtype=self.dtype, device=self.device)

    @property
    def ego_control_low(self) -> torch.Tensor:
        return self._tensor(self.system.ego.control_low)

    @property
    def ego_control_high(self) -> torch.Tensor:
        return self._tensor(self.system.ego.control_high)

    @property
    def opponent_control_low(self) -> torch.Tensor:
        return self._tensor(self.system.opponent.control_low)

    @property
    def opponent_control_high(self) -> torch.Tensor:
        return self._tensor(self.system.opponent.control_high)

    # ---- checks ---------------------------------------------------------------------------------
    def check_states(self, states: torch.Tensor, name: str = "states", *, beliefs: bool = True) -> torch.Tensor:
        """Shape (…, state_dim), finite, the scenario's dtype and device, and (optionally) beliefs on the
        simplex; else ValueError naming ``name``."""
        check_batch(name, states, self.state_dim)
        if states.dtype != self.dtype or states.device != self.device:
            raise ValueError(f"{name} must be {self.dtype} on {self.device} like the scenario, got "
                             f"{states.dtype} on {states.device}")
        if beliefs:
            offset = self.physical_dim
            slices = [slice(s.start + offset, s.stop + offset) for s in self.system.hypotheses.family_slices()]
            check_beliefs(name, states, slices)
        return states

    def resolve_thresholds(self, thresholds=None) -> tuple[float, ...]:
        """The plausibility thresholds ε_f, one per hypothesis family, validated.

        Args:
            thresholds: None (the scenario's defaults), a sequence with one value per family (in family
                order), or a mapping from family name to value (e.g. ``{"class": 0.1, "goal": 0.2}``;
                families left out keep their defaults).

        Raises:
            ValueError: a wrong count, an unknown family name, or a value outside [0, 1).
        """
        families = tuple(self.system.hypotheses.family_names)
        if thresholds is None:
            t = self.default_thresholds
        elif isinstance(thresholds, Mapping):
            unknown = [k for k in thresholds if k not in families]
            if unknown:
                raise ValueError(f"thresholds name unknown hypothesis families {unknown}; the families are {families}")
            t = tuple(float(thresholds.get(f, d)) for f, d in zip(families, self.default_thresholds))
        else:
            t = tuple(float(v) for v in thresholds)
        if len(t) != len(self.default_thresholds) or any(not (0.0 <= v < 1.0) for v in t):
            raise ValueError(
                f"thresholds must be {len(self.default_thresholds)} values in [0, 1) (families {families}), "
                f"got {thresholds}"
            )
        return t

    def _thresholds(self, thresholds) -> torch.Tensor:
        return self._tensor(self.resolve_thresholds(thresholds))

    # ---- dynamics -------------------------------------------------------------------------------
    def step(self, states: torch.Tensor, ego_actions: torch.Tensor, opponent_actions: torch.Tensor,
             *, check: bool = True) -> torch.Tensor:
        """z' = F(z, u_e, u_o) (paper eq. 3), batched."""
        if check:
            self.check_states(states)
            check_batch("ego_actions", ego_actions, self.ego_control_dim)
            check_batch("opponent_actions", opponent_actions, self.opponent_control_dim)
        return outputs(self._joint_step(states, ego_actions, opponent_actions))[0]

    def successors(self, states: torch.Tensor, ego_actions: torch.Tensor, opponent_actions: torch.Tensor,
                   *, check: bool = True) -> torch.Tensor:
        """F(z, u_e, u_o^k) for K opponent actions per state: (B, n), (B, m_e), (B, K, m_o) -> (B, K, n).

        The ego part depends only on u_e and the opponent/belief part only on u_o, so they are
        stepped separately and broadcast.
        """
        if check:
            self.check_states(states, beliefs=False)
            check_batch("ego_actions", ego_actions, self.ego_control_dim)
            check_batch("opponent_actions", opponent_actions, self.opponent_control_dim)
            if opponent_actions.ndim != 3 or ego_actions.ndim != 2:
                raise ValueError(f"ego_actions must be (B, m_e) and opponent_actions (B, K, m_o), got "
                                 f"{tuple(ego_actions.shape)} and {tuple(opponent_actions.shape)}")
        B, K = opponent_actions.shape[:2]
        states = self.information_states(states)
        ego_next = outputs(self._ego_step(states, ego_actions))[0]
        opp_next = outputs(self._opponent_step(states[:, None, :], opponent_actions))[0]
        return torch.cat([ego_next[:, None, :].expand(B, K, ego_next.shape[-1]), opp_next], dim=-1)

    def successor_box(self, states: torch.Tensor, ego_actions: torch.Tensor, opponent_low: torch.Tensor,
                      opponent_high: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Box of F(z, u_e, u_o) over u_o in [opponent_low, opponent_high]: (B, n) low and high.

        The ego part, which does not depend on u_o, is the point F_ego(z, u_e), as in :meth:`successors`;
        the opponent's physical part is the interval twin of its step; the belief part is
        :meth:`~toolbox.dynamics.joint.InteractionSystem.belief_step_bounds` (much tighter than the
        natural interval extension of Bayes' rule). Where a box reaches a NaN, its bounds are NaN.
        """
        if self._box_twins is None:
            if not isinstance(self.system, BeliefStepBounds):
                raise AttributeError(f"successor_box needs a system that bounds its belief step "
                                     f"(belief_step_bounds); {type(self.system).__name__} does not")
            self._box_twins = (lower(self.system.opponent.step), lower(self.system.belief_step_bounds()))
        opponent_step, belief_bounds = self._box_twins
        ne, np_ = self.system.ego.state_dim, self.physical_dim
        states = self.information_states(states)
        ego_next = outputs(self._ego_step(states, ego_actions))[0]
        opp_lo, opp_hi = opponent_step.interval(states[..., ne:np_], (opponent_low, opponent_high))
        b_lo, b_hi = outputs(belief_bounds(states, opponent_low, opponent_high))
        return torch.cat([ego_next, opp_lo, b_lo], dim=-1), torch.cat([ego_next, opp_hi, b_hi], dim=-1)

    def ego_successors(self, states: torch.Tensor, ego_actions: torch.Tensor) -> torch.Tensor:
        """The ego block of F(z, u_e, ·): (…, n) and (…, m_e) -> (…, n_e); it does not depend on u_o.
        No input checks (a kernel for the layers above, e.g. the max–min grid)."""
        return outputs(self._ego_step(self.information_states(states), ego_actions))[0]

    def opponent_successors(self, states: torch.Tensor, opponent_actions: torch.Tensor) -> torch.Tensor:
        """The rest of F(z, ·, u_o), the human and the belief: (…, n) and (…, m_o) -> (…, n − n_e); it does
        not depend on u_e. No input checks."""
        return outputs(self._opponent_step(self.information_states(states), opponent_actions))[0]

    def opponent_successor_interval(self, states: torch.Tensor, opponent_low: torch.Tensor,
                                    opponent_high: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The natural interval extension of :meth:`opponent_successors` over u_o in [opponent_low,
        opponent_high]: (…, n − n_e) low and high, the interval twin of F_opponent (its belief part is much
        looser than :meth:`successor_box`'s). No input checks."""
        low, high = self._opponent_step.interval(self.information_states(states), (opponent_low, opponent_high))
        return low, high

    def successors_grid(self, states: torch.Tensor, ego_actions: torch.Tensor, opponent_actions: torch.Tensor
                        ) -> torch.Tensor:
        """F for every (u_e^i, u_o^k) pair: (B, n), (B, I, m_e), (B, K, m_o) -> (B, I, K, n)."""
        B, I = ego_actions.shape[:2]
        K = opponent_actions.shape[1]
        states = self.information_states(states)
        ego_next = outputs(self._ego_step(states[:, None, :], ego_actions))[0]  # (B, I, ne)
        opp_next = outputs(self._opponent_step(states[:, None, :], opponent_actions))[0]  # (B, K, n - ne)
        return torch.cat(
            [ego_next[:, :, None, :].expand(B, I, K, ego_next.shape[-1]),
             opp_next[:, None, :, :].expand(B, I, K, opp_next.shape[-1])],
            dim=-1,
        )

    def margin(self, states: torch.Tensor, *, check: bool = True) -> torch.Tensor:
        """g(z), (…, n) -> (…); g ≥ 0 is safe."""
        if check:
            self.check_states(states)
        return outputs(self._margin(states))[0][..., 0]

    def margin_parts(self, states: torch.Tensor) -> dict[str, torch.Tensor]:
        """Every output of the margin Function, by name (e.g. g_road, g_col, g_yaw)."""
        check_batch("states", states, self.state_dim)
        outs = outputs(self._margin(states))
        return {n: o[..., 0] for n, o in zip(self.margin_function.name_out(), outs)}

    def task_policy(self, states: torch.Tensor, *, check: bool = True) -> torch.Tensor:
        """π_task(z), (B, n) -> (B, m_e)."""
        if check:
            self.check_states(states)
        return outputs(self._task(states))[0]

    # ---- the inferred bound ---------------------------------------------------------------------
    def inferred_bound(self, thresholds=None, *, class_threshold: float | None = None,
                       goal_threshold: float | None = None) -> "InferredBound":
        """Û(z) with plausibility thresholds ε_θ (paper eq. 5); defaults from the scenario.

        ``thresholds``: one value per family, or a mapping from family name to value (see
        :meth:`resolve_thresholds`)."""
        t = list(self.resolve_thresholds(thresholds))
        if class_threshold is not None:
            t[0] = class_threshold
        if goal_threshold is not None:
            if len(t) < 2:
                raise ValueError("goal_threshold needs a second hypothesis family")
            t[1] = goal_threshold
        return InferredBound(self, tuple(t))

    def full_bound(self) -> "FullBound":
        """The opponent's whole control box D, at all times (the physical-space baseline's bound)."""
        return FullBound(self)

    def opponent_candidates(self, states: torch.Tensor, thresholds=None, *, compact: bool = True
                            ) -> tuple[torch.Tensor, torch.Tensor]:
        """Vertices and centres of the plausible type boxes: (B, K, m_o) and a (B, K) bool mask."""
        nb, np_ = self.system.hypotheses.belief_dim, self.physical_dim
        states = self.information_states(states)
        cands, mask = outputs(self._candidates(states[..., np_:np_ + nb], states[..., :np_],
                                                self._thresholds(thresholds)))
        K, m = mask.shape[-1], self.opponent_control_dim
        cands = cands.reshape(*cands.shape[:-1], m, K).transpose(-1, -2)  # column-major K × m
        mask = mask > 0.5
        if compact:
            return compact_candidates(cands, mask)
        return cands, mask

    def inferred_bounding_box(self, states: torch.Tensor, thresholds=None
                              ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Box of Û(z), the union of the plausible type boxes: (B, m_o) low, high, (B,) bool "Û(z) ≠ ∅"
        (where False, the corners are 0). Equal to the box of :meth:`opponent_candidates`."""
        low, high = self.type_boxes(states)  # (B, n_types, m)
        plausible = self.plausible_types(states, thresholds)
        big = torch.finfo(low.dtype).max
        any_plausible = plausible.any(dim=1, keepdim=True)
        box_low = torch.where(plausible[..., None], low, big).amin(dim=1)
        box_high = torch.where(plausible[..., None], high, -big).amax(dim=1)
        return (torch.where(any_plausible, box_low, 0.0), torch.where(any_plausible, box_high, 0.0),
                any_plausible[:, 0])

    def in_inferred_bound(self, states: torch.Tensor, opponent_actions: torch.Tensor, thresholds=None,
                          *, check: bool = True) -> torch.Tensor:
        """(B,) bool: the Inference Hypothesis u_o ∈ Û(z) at each state."""
        if check:
            self.check_states(states, beliefs=False)
            check_batch("opponent_actions", opponent_actions, self.opponent_control_dim)
        nb, np_ = self.system.hypotheses.belief_dim, self.physical_dim
        states = self.information_states(states)
        (inside,) = outputs(self._contains(states[..., np_:np_ + nb], states[..., :np_], opponent_actions,
                                            self._thresholds(thresholds)))
        return inside[..., 0] > 0.5

    def plausible_types(self, states: torch.Tensor, thresholds=None) -> torch.Tensor:
        """(B, n_types) bool: the joint types inside Û(z), i.e. b(θ_f) ≥ ε_f in every family."""
        nb, np_ = self.system.hypotheses.belief_dim, self.physical_dim
        states = self.information_states(states)
        (mask,) = outputs(self._plausible(states[..., np_:np_ + nb], self._thresholds(thresholds)))
        return mask > 0.5

    def type_boxes(self, states: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, n_types, m_o) low and high corners of every U_θ(x)."""
        low, high = outputs(self._type_box(self.information_states(states)[..., :self.physical_dim]))
        m, n = self.opponent_control_dim, self.n_types
        return (low.reshape(*low.shape[:-1], m, n).transpose(-1, -2),
                high.reshape(*high.shape[:-1], m, n).transpose(-1, -2))

    def check_true_types(self, true_types: torch.Tensor, n: int, name: str = "true_types") -> torch.Tensor:
        """Shape (n,), integer joint-type indices in [0, n_types); else ValueError naming ``name``."""
        if not isinstance(true_types, torch.Tensor) or true_types.shape != (n,):
            raise ValueError(f"{name} must be a tensor of shape ({n},)")
        if true_types.is_floating_point() or bool(((true_types < 0) | (true_types >= self.n_types)).any()):
            raise ValueError(f"{name} must be integer type indices in [0, {self.n_types})")
        return true_types

    def true_type_onehot(self, true_types: torch.Tensor) -> torch.Tensor:
        return torch.nn.functional.one_hot(true_types.long(), self.n_types).to(self.dtype)

    def true_type_box(self, states: torch.Tensor, true_types: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """A*(x) = U_θ*(x): (B, m_o) low and high."""
        low, high = outputs(self._true_box(states[..., :self.physical_dim], self.true_type_onehot(true_types)))
        return low, high

    def project_to_true_type(self, states: torch.Tensor, true_types: torch.Tensor, opponent_actions: torch.Tensor
                             ) -> torch.Tensor:
        """clip(u_o, A*(x)): every opponent's output is confined to its true type's box."""
        return outputs(self._project(states[..., :self.physical_dim], self.true_type_onehot(true_types),
                                      opponent_actions))[0]

    def project_to_inferred_bound(self, states: torch.Tensor, opponent_actions: torch.Tensor, thresholds=None
                                  ) -> torch.Tensor:
        """The nearest point of Û(z) = ∪ plausible U_θ(x) to u_o (Euclidean): the Inference Hypothesis,
        enforced. Used to measure the filter when inference holds."""
        low, high = self.type_boxes(states)  # (B, n_types, m)
        plausible = self.plausible_types(states, thresholds)
        u = opponent_actions[:, None, :]
        nearest = torch.minimum(torch.maximum(u, low), high)
        dist = ((nearest - u) ** 2).sum(-1)
        dist = torch.where(plausible, dist, torch.full_like(dist, float("inf")))
        best = dist.argmin(dim=1)
        return nearest[torch.arange(states.shape[0], device=states.device), best]

    # ---- P_0 --------------------------------------------------------------------------------------
    prior_block_size: int = 4096  # P_0 is drawn in blocks of this size: a smaller n gives a prefix of a larger one

    def sample_initial_states(self, n: int, rng: np.random.Generator | int) -> InitialStates:
        """n i.i.d. draws from P_0: ``draw_prior`` rejected while g(z_0) < 0, with true types θ* ~ b_0.

        ``rng`` is a ``numpy.random.Generator`` or an integer seed.
        """
        if rng is None or isinstance(rng, bool) or not isinstance(rng, (np.random.Generator, int, np.integer)):
            raise ValueError(f"rng must be a numpy.random.Generator or an integer seed, got {rng!r}")
        rng = np.random.default_rng(rng)
        n = check_positive_int(n, "n")
        states, types, drawn, have = [], [], 0, 0
        while have < n:
            z, theta = self.draw_prior(self.prior_block_size, rng)
            drawn += self.prior_block_size
            zt = torch.as_tensor(z, dtype=self.dtype, device=self.device)
            keep = (self.margin(zt, check=False) >= 0).cpu().numpy()
            states.append(zt[torch.as_tensor(keep, device=self.device)])
            types.append(theta[keep])
            have += int(keep.sum())
        z_all = torch.cat(states)[:n]
        t_all = torch.as_tensor(np.concatenate(types)[:n], dtype=torch.long, device=self.device)
        return InitialStates(states=z_all, true_types=t_all, n_drawn=drawn)

    def sampled_opponent(self, opponent):
        """``opponent`` as it acts when trials are sampled (e.g. with a simulated sensor); itself by default."""
        return opponent

    # ---- what subclasses declare ----------------------------------------------------------------
    @abc.abstractmethod
    def draw_prior(self, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """n raw draws (z_0, θ*) from P_0 before its rejection on g: (n, state_dim) and (n,) numpy arrays."""

    def separable_features(self, name: str):
        """The feature set ``name`` split for value iteration
        (:class:`~toolbox.symbolic.separable.SeparableFeatures`), or ``None`` (the default) where the scenario
        does not declare one; value iteration then evaluates the whole feature map per pair."""
        return None

    @abc.abstractmethod
    def task_completed(self, states: torch.Tensor) -> torch.Tensor:
        """(B,) bool: the task is complete at this state."""

    def task_progress(self, states: torch.Tensor) -> torch.Tensor | None:
        """(B,) a measure of task progress at this state (e.g. metres along the road), for the
        permissiveness figures; None (the default) if the scenario has none."""
        return None
