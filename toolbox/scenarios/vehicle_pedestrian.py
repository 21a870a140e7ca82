"""The running example as a scenario object: 18-D vehicle–pedestrian interaction (spec §1–§7)."""

from __future__ import annotations

import dataclasses

import casadi as ca
import numpy as np
import torch

from toolbox.scenarios.base import InteractionScenario
from toolbox.scenarios.networks import ScenarioNetworks
from toolbox.scenarios.vehicle_pedestrian_model import (
    NARROW_PARAMETERS,
    PriorBox,
    VehiclePedestrianParameters,
    build_margin,
    build_presentation,
    build_system,
    build_task_policy,
    build_value_features,
)
from toolbox.symbolic.adapters import SingleOutput

__all__ = ["VehiclePedestrian", "STATE_LAYOUT", "PriorBox", "VehiclePedestrianParameters", "NARROW_PARAMETERS"]

STATE_LAYOUT: dict[str, slice] = {
    "ego": slice(0, 5),          # x, y, v, ψ, δ
    "ego_position": slice(0, 2),
    "human": slice(5, 7),        # x_H, y_H
    "opponent": slice(5, 7),     # the opponent part of the declared layout (the human)
    "physical": slice(0, 7),
    "belief": slice(7, 18),
    "belief_class": slice(7, 9),  # b(ped), b(seg)
    "belief_goal": slice(9, 18),  # b(g_1..g_9)
}



class VehiclePedestrian(InteractionScenario):
    """The 18-D vehicle–pedestrian scenario of the paper's running example.

    ``sc.value``, ``sc.fallback``, ``sc.adversary``, ``sc.inference_score``, ``sc.physical_value`` and
    ``sc.physical_fallback`` are the networks of the scenario's bundle, each loaded on first use through
    ``sc.networks`` (:class:`~toolbox.scenarios.networks.ScenarioNetworks`): the shipped bundle under
    ``toolbox/artifacts/<name>/`` when its manifest records this declaration's fingerprint (see
    :mod:`toolbox.networks.bundle` for where else it looks).
    """

    name = "vehicle_pedestrian"
    layout = STATE_LAYOUT

    def __init__(self, parameters: VehiclePedestrianParameters | None = None, *, prior: PriorBox | None = None,
                 name: str | None = None, dtype: torch.dtype = torch.float32,
                 device: str | torch.device = "cpu", compile: bool | None = None) -> None:
        """Args:
            parameters: the frozen settings (defaults: the paper's, spec §2–§6).
            prior: overrides ``parameters.prior``.
            name: the name the bundle of networks is looked up under (defaults to ``vehicle_pedestrian``;
                a registered variant passes its own).
            dtype: of states and numerics.
            device: of states and numerics.
            compile: fuse the lowered programs with ``torch.compile`` (None: ``TOOLBOX_COMPILE``, read once).
        """
        parameters = parameters or VehiclePedestrianParameters()
        if not isinstance(parameters, VehiclePedestrianParameters):
            raise TypeError(f"parameters must be VehiclePedestrianParameters, got {type(parameters).__name__}")
        if prior is not None:
            parameters = dataclasses.replace(parameters, prior=prior)
        self.parameters = parameters
        self.prior = parameters.prior
        if name is not None:
            self.name = str(name)
        p = self.parameters
        super().__init__(build_system(p), build_margin(p), build_task_policy(p), horizon=p.horizon_steps,
                         dtype=dtype, device=device, compile=compile)
        self.presentation = build_presentation(p)  # what the study's figures draw (not hashed)
        self._artifacts: dict = {}  # lowered feature Functions, by feature-set name
        self.networks = ScenarioNetworks()

    # ---- P_0 and θ* -----------------------------------------------------------------------------
    def draw_prior(self, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """n raw draws of (z_0, θ*) from the box of spec §6, before rejection on g (float64 numpy)."""
        pr = self.prior
        cols = [rng.uniform(*r, size=n) for r in (pr.x_m, pr.y_m, pr.v_mps, pr.psi_rad, pr.delta_rad,
                                                  pr.x_h_m, pr.y_h_m)]
        n_class, n_goal = self.system.hypotheses.family_sizes
        class_logits = rng.uniform(0.0, pr.logit_max, size=(n, n_class))
        goal_logits = rng.uniform(0.0, pr.logit_max, size=(n, n_goal))
        b_class = _softmax(class_logits)
        b_goal = _softmax(goal_logits)
        # θ* ~ b_0, class and goal independently (the ego's prior is calibrated)
        c_star = _categorical(b_class, rng)
        k_star = _categorical(b_goal, rng)
        z = np.column_stack(cols + [b_class, b_goal])
        return z, c_star * n_goal + k_star


    def draw_training_states(self, n: int, rng: np.random.Generator) -> torch.Tensor:
        """n states from a box wider than P_0 (failures included), for value learning only.

        Beliefs mix the P_0 law with sharper ones (logits up to 12), so that pruned hypotheses are seen.
        """
        w = self.parameters.road_width_max_m
        cols = [rng.uniform(lo, hi, size=n) for lo, hi in ((-10.0, 115.0), (-1.0, w + 0.5), (0.0, 20.0),
                                                          (-1.2, 1.2), (-0.35, 0.35), (55.0, 110.0),
                                                          (-3.0, w + 2.5))]
        n_class, n_goal = self.system.hypotheses.family_sizes
        scale = rng.choice([5.0, 8.0, 12.0], size=(n, 1))
        b_class = _softmax(rng.uniform(0.0, 1.0, size=(n, n_class)) * scale)
        b_goal = _softmax(rng.uniform(0.0, 1.0, size=(n, n_goal)) * scale)
        z = np.column_stack(cols + [b_class, b_goal])
        return torch.as_tensor(z, dtype=self.dtype, device=self.device)

    task_candidate_index = 9  # where ego_action_candidates puts the task action

    def ego_action_candidates(self, states: torch.Tensor) -> torch.Tensor:
        """(B, 12, 2) ego actions for the max in the Isaacs equation: a 3×3 grid over the control box,
        the task action, brake-and-straighten and coast-and-straighten."""
        B = states.shape[0]
        low, high = self.ego_control_low.to(states.dtype), self.ego_control_high.to(states.dtype)
        mid = torch.stack([torch.tensor(-1.0, dtype=states.dtype), torch.tensor(0.0, dtype=states.dtype)])
        grid = torch.stack(torch.meshgrid(torch.stack([low[0], mid[0], high[0]]),
                                          torch.stack([low[1], mid[1], high[1]]), indexing="ij"), -1).reshape(9, 2)
        straighten = torch.clamp(-8.0 * states[:, 4], low[1], high[1])
        brake = torch.stack([torch.full_like(straighten, float(low[0])), straighten], -1)
        coast = torch.stack([torch.zeros_like(straighten), straighten], -1)
        task = self.task_policy(states, check=False)
        return torch.cat([grid.to(states.device).expand(B, 9, 2), task[:, None], brake[:, None], coast[:, None]], 1)

    def ego_action_candidates_function(self) -> ca.Function:
        """`ego_action_candidates` as a CasADi Function ``z (18) -> candidates (2 × 12)``, for code generation.

        The grid's corners are rounded to the scenario's dtype as the torch candidates are; the straightening
        steer clamp(−8 δ, box) and the task action are computed symbolically.
        """
        z = ca.SX.sym("z", self.state_dim)
        low64 = np.asarray(self.system.ego.control_low, dtype=np.float64)
        high64 = np.asarray(self.system.ego.control_high, dtype=np.float64)
        low, high = (self.ego_control_low.to(self.dtype).double().numpy(),
                     self.ego_control_high.to(self.dtype).double().numpy())
        grid = np.array([[a, b] for a in (low[0], -1.0, high[0]) for b in (low[1], 0.0, high[1])])  # (9, 2)
        (task,) = self.task_policy_function.call([z])
        straighten = ca.fmin(ca.fmax(-8.0 * z[4], low64[1]), high64[1])
        candidates = ca.horzcat(ca.DM(grid.T), task, ca.vertcat(low64[0], straighten), ca.vertcat(0.0, straighten))
        return ca.Function("ego_candidates", [z], [candidates], ["z"], ["candidates"])

    def task_completed(self, states: torch.Tensor) -> torch.Tensor:
        """x ≥ 110 m (the paper's 'timeout if t > 10 s' means: reached within the horizon)."""
        return states[..., 0] >= self.parameters.goal_x_m

    def task_progress(self, states: torch.Tensor) -> torch.Tensor:
        """x, metres along the road."""
        return states[..., 0]

    def describe_type(self, true_type: int) -> str:
        n_goal = self.system.hypotheses.family_sizes[1]
        return f"{self.parameters.class_names[true_type // n_goal]}, goal g{true_type % n_goal + 1}"

    # ---- network inputs -------------------------------------------------------------------------
    FEATURES = ("belief_features", "physical_features", "inference_features")

    def declared_features(self) -> dict[str, ca.Function]:
        """The three feature maps the shipped networks read, as the declaration records them."""
        return {name: build_value_features(self.parameters, physical_only=(name == "physical_features"),
                                           inference=(name == "inference_features")) for name in self.FEATURES}

    def declared_ego_candidates(self) -> tuple[ca.Function, int]:
        """E(z) as the declaration records it: :meth:`ego_action_candidates_function` and the task's column."""
        return self.ego_action_candidates_function(), self.task_candidate_index

    def feature_function(self, name: str):
        """The lowered feature Function ``name`` (one of ``FEATURES``): (…, 18) -> (…, d)."""
        if name not in self.FEATURES:
            raise ValueError(f"unknown feature set {name!r}; expected one of {self.FEATURES}")
        key = "features:" + name
        if key not in self._artifacts:
            twin = self.lower(build_value_features(self.parameters, physical_only=(name == "physical_features"),
                                                   inference=(name == "inference_features")))
            self._artifacts[key] = SingleOutput(twin)
        return self._artifacts[key]

    def separable_features(self, name: str):
        """The feature set ``name`` split into the entries that read the car's state and those that read
        only the rest (:class:`~toolbox.symbolic.separable.SeparableFeatures`): value iteration evaluates
        the second part once per opponent candidate instead of once per (ego, opponent) pair."""
        if name not in self.FEATURES:
            raise ValueError(f"unknown feature set {name!r}; expected one of {self.FEATURES}")
        key = "separable:" + name
        if key not in self._artifacts:
            from toolbox.symbolic.separable import SeparableFeatures, separate

            function = build_value_features(self.parameters, physical_only=(name == "physical_features"),
                                            inference=(name == "inference_features"))
            self._artifacts[key] = SeparableFeatures(separate(function, self.layout["ego"].stop))
        return self._artifacts[key]

    # ---- networks (the scenario's bundle) -------------------------------------------------------
    @property
    def value(self) -> torch.nn.Module:
        """The BeliefSF value network V(z)."""
        return self.networks.load(self, "value")

    @property
    def fallback(self) -> torch.nn.Module:
        """The BeliefSF fallback policy π^shield(z)."""
        return self.networks.load(self, "fallback")

    @property
    def physical_value(self) -> torch.nn.Module:
        """The physical-space baseline value V(z[0:7])."""
        return self.networks.load(self, "physical_value")

    @property
    def physical_fallback(self) -> torch.nn.Module:
        """The physical-space baseline fallback policy."""
        return self.networks.load(self, "physical_fallback")

    @property
    def adversary(self):
        """The adversarial opponent policy π_o(z, θ*)."""
        return self.networks.load(self, "adversary")

    @property
    def inference_score(self) -> torch.nn.Module:
        """The inference-score classifier h_L(z) (≥ 0: inference predicted to hold)."""
        return self.networks.load(self, "inference_score")

    @property
    def inference_score_free(self) -> torch.nn.Module:
        """h_L for the free opponent model: labelled against `toolbox.rollout.opponents.free_adversary`
        and the deployed (exact-fallback) switch filter (``toolbox train --stages inference_score_free``)."""
        return self.networks.load(self, "inference_score_free")


def _softmax(logits: np.ndarray) -> np.ndarray:
    e = np.exp(logits - logits.max(axis=1, keepdims=True))
    return e / e.sum(axis=1, keepdims=True)


def _categorical(probabilities: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    u = rng.uniform(size=(probabilities.shape[0], 1))
    return np.minimum((probabilities.cumsum(axis=1) < u).sum(axis=1), probabilities.shape[1] - 1)
