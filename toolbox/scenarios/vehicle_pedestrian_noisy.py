"""The running example with a noisy position sensor: the hybrid belief (types × EKF) replaces exact u_o.

Everything but the observation is the 18-D scenario: the same car, human, types, margin and task.
The ego no longer sees the human's velocity u_o; it measures the human's position, y = p_H' + w,
w ~ N(0, σ² I) truncated to ±``noise_bound_sigmas`` σ, and tracks (p_H, v_H) with an EKF inside a
:class:`~toolbox.belief.hybrid.HybridTypeBelief`. State (34):

    z = (x_e (5), p_H (2, true), b (11), μ = (p̂_H, v̂_H) (4), tril L (10), min_type_nis, log_evidence).

The true p_H is kept for the margin g (safety is about the real human), the true type box A*(x) and
the simulator's step. Everything the ego computes reads only the information part (x_e, p̂_H, b, L,
confidence signals): the networks' features, and, through the declared information view
(:func:`build_information_view`, composed by every backend), the inferred bound Û(z) (at (x_e, p̂_H))
and the successors F(z, u_e, u_o) that the filters' checks, the exact fallback and the value
iteration's Bellman backups (:func:`toolbox.filters.maxmin.minimax_grid`) evaluate (predicted from p̂_H).
In the safety game the sensor error w is part of the opponent's action, inside the noise box; the
sampled opponents used for certificates draw it at random with :class:`GaussianSensorOpponent`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np
import torch

from toolbox.belief.hybrid import HybridTypeBelief
from toolbox.belief.kalman import ExtendedKalmanFilter
from toolbox.dynamics.sensed import SensedInteractionSystem
from toolbox.scenarios.networks import ScenarioNetworks
from toolbox.scenarios.vehicle_pedestrian import VehiclePedestrian
from toolbox.scenarios.vehicle_pedestrian_model import VehiclePedestrianParameters, build_margin, build_system, \
    build_task_policy, build_value_features
from toolbox.symbolic.adapters import SingleOutput, outputs
from toolbox.symbolic.lowering import lower

__all__ = ["NoisySensorParameters", "VehiclePedestrianNoisy", "GaussianSensorOpponent", "build_tracker",
           "build_sensed_system", "build_noisy_features", "build_information_view", "NOISY_STATE_LAYOUT"]

NOISY_STATE_LAYOUT: dict[str, slice] = {
    "ego": slice(0, 5), "ego_position": slice(0, 2), "human": slice(5, 7), "opponent": slice(5, 7),
    "physical": slice(0, 7), "estimate": slice(18, 20),
    "belief": slice(7, 18), "belief_class": slice(7, 9), "belief_goal": slice(9, 18),
    "tracker": slice(18, 32), "tracker_mean": slice(18, 22), "human_estimate": slice(18, 20),
    "velocity_estimate": slice(20, 22), "tracker_cholesky": slice(22, 32), "confidence": slice(32, 34),
}


@dataclass(frozen=True)
class NoisySensorParameters:
    """The sensor and the tracker (units: m, m/s).

    Attributes:
        position_sigma_m: σ of the position sensor's error (each axis).
        noise_bound_sigmas: the error is truncated to ± this many σ (the game's noise box).
        process_noise_position_m2: tracker process noise on p̂ per step (variance).
        process_noise_velocity_m2ps2: tracker process noise on v̂ per step (variance), on top of each
            type's box variance.
        initial_velocity_sigma_mps: σ of the tracker's initial velocity estimate (v̂₀ = 0).
        warmup_steps: steps the ego tracks the human before t = 0 (see ``draw_prior``).
    """

    position_sigma_m: float = 0.3
    noise_bound_sigmas: float = 2.5
    process_noise_position_m2: float = 1e-4
    process_noise_velocity_m2ps2: float = 1e-2
    initial_velocity_sigma_mps: tuple[float, float] = (0.75, 3.0)
    warmup_steps: int = 5

    def __post_init__(self) -> None:
        for name in ("position_sigma_m", "noise_bound_sigmas", "process_noise_position_m2",
                     "process_noise_velocity_m2ps2"):
            value = getattr(self, name)
            if not (value > 0 and math.isfinite(value)):
                raise ValueError(f"{name} must be positive and finite, got {value}")
        if not isinstance(self.warmup_steps, int) or self.warmup_steps < 0:
            raise ValueError(f"warmup_steps must be a nonnegative integer, got {self.warmup_steps}")
        if len(self.initial_velocity_sigma_mps) != 2 or any(not (s > 0) for s in self.initial_velocity_sigma_mps):
            raise ValueError(f"initial_velocity_sigma_mps must be two positive values, got "
                             f"{self.initial_velocity_sigma_mps}")

    @property
    def noise_bound_m(self) -> float:
        return self.noise_bound_sigmas * self.position_sigma_m


def build_tracker(p: VehiclePedestrianParameters, s: NoisySensorParameters) -> ExtendedKalmanFilter:
    """The EKF over the human's (p_H, v_H): p' = p + dt u, v' = u; y = p + w."""
    m, u = ca.SX.sym("m", 4), ca.SX.sym("u", 2)
    step = ca.Function("human_track_step", [m, u], [ca.vertcat(m[:2] + p.dt_s * u, u)], ["x", "u"], ["x_next"])
    sensor = ca.Function("position_sensor", [m], [m[:2]], ["x"], ["y"])
    Q = np.diag([s.process_noise_position_m2] * 2 + [s.process_noise_velocity_m2ps2] * 2)
    return ExtendedKalmanFilter(step, sensor, Q, s.position_sigma_m**2 * np.eye(2))


def build_sensed_system(p: VehiclePedestrianParameters, s: NoisySensorParameters) -> SensedInteractionSystem:
    """The 34-D system: the 18-D system's ego, human and types, sensed through the hybrid belief."""
    exact = build_system(p)
    xe, mean = ca.SX.sym("x_e", 5), ca.SX.sym("m", 4)
    estimate = ca.Function("physical_estimate", [xe, mean], [ca.vertcat(xe, mean[:2])], ["x_known", "mean"], ["x"])
    belief = HybridTypeBelief(exact.hypotheses, build_tracker(p, s), estimate)
    x_o = ca.SX.sym("x_o", 2)
    sensor = ca.Function("true_position_sensor", [x_o], [x_o], ["x_o"], ["y"])
    return SensedInteractionSystem(ego=exact.ego, agent=exact.opponent, belief=belief, sensor=sensor,
                                   noise_bound=(s.noise_bound_m,) * 2)


def _on_exact_state(function: ca.Function, name: str) -> ca.Function:
    """A Function of the 18-D exact-observation state, applied to the first 18 entries of z (34)."""
    z = ca.SX.sym("z", 34)
    return ca.Function(name, [z], function.call([z[:18]]), ["z"], function.name_out())


def _information_view(z: ca.SX) -> ca.SX:
    """The 18-D state with the human's position replaced by its estimate: (x_e, p̂_H, b)."""
    return ca.vertcat(z[0:5], z[18:20], z[7:18])


def build_information_view() -> ca.Function:
    """What F and Û read (the scenario's declared ``information_view``): z (34) with the true p_H replaced by
    its estimate p̂_H, the state as the ego can know it; every other entry is z's own."""
    z = ca.SX.sym("z", 34)
    return ca.Function("information_view", [z], [ca.vertcat(z[0:5], z[18:20], z[7:34])], ["z"], ["z_view"])


def build_noisy_features(p: VehiclePedestrianParameters, *, physical_only: bool = False,
                         inference: bool = False) -> ca.Function:
    """φ(z): the 18-D scenario's features of (x_e, p̂_H, b), plus the tracker's confidence signals.

    Added: the estimate's standard deviations (p̂ and v̂), the velocity estimate, min_θ NIS_θ and the
    log evidence of the last update (clipped). The physical baseline also gets the tracker's signals
    (it has no type belief, but it may know how good its estimate is).
    """
    z = ca.SX.sym("z", 34)
    (base,) = build_value_features(p, physical_only=physical_only, inference=inference).call([_information_view(z)])
    L = z[22:32]  # rows (L00), (L10, L11), (L20, L21, L22), (L30, L31, L32, L33)
    std = [ca.sqrt(L[0] ** 2), ca.sqrt(L[1] ** 2 + L[2] ** 2), ca.sqrt(L[3] ** 2 + L[4] ** 2 + L[5] ** 2),
           ca.sqrt(L[6] ** 2 + L[7] ** 2 + L[8] ** 2 + L[9] ** 2)]
    extra = [std[0] / 0.3, std[1] / 0.3, std[2] / 0.75, std[3] / 3.0, z[20] / 0.75, z[21] / 4.0,
             ca.fmin(z[32], 50.0) / 10.0, ca.fmax(ca.fmin(z[33], 5.0), -50.0) / 10.0]
    name = "physical_features" if physical_only else ("inference_features" if inference else "belief_features")
    return ca.Function(name, [z], [ca.vertcat(base, *extra)], ["z"], ["features"])


class VehiclePedestrianNoisy(VehiclePedestrian):
    """The 18-D scenario with a noisy position sensor and a hybrid (types × EKF) belief; 34-D state.

    ``sc.adversary`` is the shipped adversarial human with its sensor errors replaced by random
    Gaussian ones (:class:`GaussianSensorOpponent`); ``sc.adversary_network`` is the network alone.
    """

    name = "vehicle_pedestrian_noisy"
    layout = NOISY_STATE_LAYOUT
    system: SensedInteractionSystem

    def __init__(self, parameters: VehiclePedestrianParameters | None = None, *, sensor=None, prior=None,
                 dtype: torch.dtype = torch.float32, device: str | torch.device = "cpu",
                 compile: bool | None = None) -> None:
        from toolbox.scenarios.base import InteractionScenario
        from toolbox.scenarios.vehicle_pedestrian import PriorBox

        self.parameters = parameters or VehiclePedestrianParameters()
        self.sensor = sensor or NoisySensorParameters()
        self.prior = prior or PriorBox()
        p = self.parameters
        InteractionScenario.__init__(
            self, build_sensed_system(p, self.sensor), _on_exact_state(build_margin(p), "margin"),
            _on_exact_state(build_task_policy(p), "task_policy"), horizon=p.horizon_steps, dtype=dtype,
            device=device, compile=compile, information_view=build_information_view())
        self._artifacts: dict = {}  # lowered Functions (features, the hybrid update), by name
        self.networks = ScenarioNetworks()

    def declared_parameters(self):
        """The frozen parameters the declaration records: the scenario's, the sensor's and P_0's box."""
        return (self.parameters, self.sensor, self.prior)

    # ---- P_0 ------------------------------------------------------------------------------------
    def _initial_tracker(self, p_h: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """(n, 16): the tracker after a first measurement y₀ = p_H + w₀, v̂₀ = 0, and zero signals."""
        s = self.sensor
        n = p_h.shape[0]
        noise = np.clip(rng.normal(scale=s.position_sigma_m, size=(n, 2)), -s.noise_bound_m, s.noise_bound_m)
        sx, sy = s.initial_velocity_sigma_mps
        L = np.zeros((n, 10))
        L[:, [0, 2]] = s.position_sigma_m
        L[:, 5], L[:, 9] = sx, sy
        return np.column_stack([p_h + noise, np.zeros((n, 2)), L, np.zeros((n, 2))])

    def draw_prior(self, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """The 18-D scenario's P_0 (spec §6), then ``warmup_steps`` of tracking before t = 0.

        The tracker starts from one noisy measurement (v̂ = 0); the human then walks its true type's
        nominal action for ``warmup_steps`` while the ego (held where it is) filters the noisy
        measurements with the hybrid belief. b_0 is therefore the posterior of the calibrated prior
        given that short track, and the confidence signals at t = 0 carry information.
        """
        z, theta = super().draw_prior(n, rng)
        tracker = self._initial_tracker(z[:, 5:7], rng)
        if self.sensor.warmup_steps:
            update = self._hybrid_update_twin()
            x = torch.as_tensor(z[:, :7], dtype=torch.float64)
            b = torch.as_tensor(z[:, 7:18], dtype=torch.float64)
            s = torch.as_tensor(tracker[:, :14], dtype=torch.float64)
            signals = torch.zeros(n, 2, dtype=torch.float64)
            onehot = torch.nn.functional.one_hot(torch.as_tensor(theta, dtype=torch.long), self.n_types).double()
            bound = self.sensor.noise_bound_m
            for _ in range(self.sensor.warmup_steps):
                low, high = outputs(self._true_box(x, onehot))
                x = torch.cat([x[:, :5], x[:, 5:7] + self.dt_s * 0.5 * (low[:, :2] + high[:, :2])], 1)
                w = np.clip(rng.normal(scale=self.sensor.position_sigma_m, size=(n, 2)), -bound, bound)
                b, s, nis, log_evidence = update(b, s, x[:, :5], x[:, 5:7] + torch.as_tensor(w))
                signals = torch.cat([nis, log_evidence], 1)
            z = np.column_stack([x.numpy(), b.numpy()])
            tracker = np.column_stack([s.numpy(), signals.numpy()])
        return np.column_stack([z, tracker]), theta

    def _hybrid_update_twin(self):
        if "hybrid_update" not in self._artifacts:
            self._artifacts["hybrid_update"] = lower(self.system.belief.update())
        return self._artifacts["hybrid_update"]

    def draw_training_states(self, n: int, rng: np.random.Generator) -> torch.Tensor:
        """The 18-D scenario's broad training states with trackers of random accuracy and signals."""
        z = super().draw_training_states(n, rng).cpu().numpy().astype(np.float64)
        scale = rng.uniform(0.3, 3.0, size=(n, 1))
        tracker = self._initial_tracker(z[:, 5:7], rng)
        tracker[:, 0:2] = z[:, 5:7] + (tracker[:, 0:2] - z[:, 5:7]) * scale
        tracker[:, 2] = rng.uniform(-0.75, 0.75, size=n)
        tracker[:, 3] = rng.uniform(-8.0, 2.0, size=n)
        tracker[:, 4:14] *= rng.uniform(0.3, 1.5, size=(n, 1))
        tracker[:, 14] = rng.exponential(2.0, size=n) * scale[:, 0]
        tracker[:, 15] = rng.uniform(-10.0, 1.0, size=n)
        return torch.as_tensor(np.column_stack([z, tracker]), dtype=self.dtype, device=self.device)

    # ---- network inputs -------------------------------------------------------------------------
    def separable_features(self, name: str):
        """Not split: the noisy features read the position estimate, not the simulator's state."""
        return None

    def declared_features(self) -> dict[str, ca.Function]:
        """The noisy feature maps (they read the position estimate), as the declaration records them."""
        return {name: build_noisy_features(self.parameters, physical_only=(name == "physical_features"),
                                           inference=(name == "inference_features")) for name in self.FEATURES}

    def feature_function(self, name: str):
        if name not in self.FEATURES:
            raise ValueError(f"unknown feature set {name!r}; expected one of {self.FEATURES}")
        key = "features:" + name
        if key not in self._artifacts:
            features = build_noisy_features(self.parameters, physical_only=(name == "physical_features"),
                                            inference=(name == "inference_features"))
            self._artifacts[key] = SingleOutput(self.lower(features))
        return self._artifacts[key]

    # ---- sensing ---------------------------------------------------------------------------------
    def sampled_opponent(self, opponent, seed: int = 0) -> "GaussianSensorOpponent":
        """``opponent`` with its sensor errors replaced by seeded random Gaussian ones."""
        return GaussianSensorOpponent(opponent, self, seed=seed)

    @property
    def adversary_network(self):
        """The adversarial opponent network π_o(z, θ*) → (u_o, w) of the bundle: its w is worst-case noise."""
        return self.networks.load(self, "adversary")

    @property
    def adversary(self):
        """The shipped adversarial human with a random (seed 0) Gaussian sensor: what certificates use."""
        return self.sampled_opponent(self.adversary_network, seed=0)


_MASK32 = 0xFFFFFFFF


def _mix32(x: torch.Tensor) -> torch.Tensor:
    """A 32-bit integer finaliser (xorshift–multiply), on int64 tensors holding 32-bit values."""
    x = ((x >> 16) ^ x) * 0x45D9F3B & _MASK32
    x = ((x >> 16) ^ x) * 0x45D9F3B & _MASK32
    return (x >> 16) ^ x


class GaussianSensorOpponent:
    """An opponent whose sensor-error components are i.i.d.-looking N(0, σ²), a deterministic hash of z.

    The velocity part comes from ``opponent``; the error w is a counter-free pseudo-random function of
    the bits of the current state z and ``seed`` (Box–Muller on two 32-bit hashes), so a trial's noise
    is reproducible, independent of batching and sharding, and different at every step (z changes).
    The rollout truncates it to the noise box when it projects onto A*(x).
    """

    def __init__(self, opponent, scenario: VehiclePedestrianNoisy, *, seed: int = 0) -> None:
        self.opponent = opponent
        self.sigma = scenario.sensor.position_sigma_m
        self.velocity_dim = scenario.system.agent.control_dim
        self.seed = int(seed) & _MASK32

    def noise(self, states: torch.Tensor) -> torch.Tensor:
        """(B, 2) Gaussian errors for the states (B, n)."""
        bits = (states.to(torch.float32).contiguous().view(torch.int32).to(torch.int64)) & _MASK32
        h = torch.full(states.shape[:-1], self.seed, dtype=torch.int64, device=states.device)
        for k in range(bits.shape[-1]):
            h = _mix32(h ^ bits[..., k])
        u1 = (_mix32(h ^ 0x9E3779B9).to(torch.float64) + 1.0) / 4294967297.0  # in (0, 1)
        u2 = _mix32(h ^ 0x85EBCA6B).to(torch.float64) / 4294967296.0
        radius = torch.sqrt(-2.0 * torch.log(u1))
        angle = 2.0 * math.pi * u2
        return (self.sigma * torch.stack([radius * torch.cos(angle), radius * torch.sin(angle)], -1)).to(states.dtype)

    def __call__(self, states: torch.Tensor, true_types: torch.Tensor) -> torch.Tensor:
        action = self.opponent(states, true_types)
        return torch.cat([action[..., :self.velocity_dim], self.noise(states)], dim=-1)

    def describe(self) -> str:
        inner = getattr(self.opponent, "describe", lambda: type(self.opponent).__name__)()
        return f"{inner}, with a Gaussian position sensor (σ = {self.sigma} m)"
