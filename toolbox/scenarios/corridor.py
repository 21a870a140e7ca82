"""The corridor: a 4-D scenario whose safety value and failure probabilities are known in closed form.

An ego and an opponent move on a line with velocity control; the ego must stay within 1 m of the
opponent. The opponent's hidden type is "calm" (|u_o| ≤ 0.5 m/s) or "rogue" (|u_o| ≤ 2 m/s); the ego
(|u_e| ≤ 1 m/s) can always cancel a calm opponent, never a rogue one.

State z = (x_e, x_o, b(calm), b(rogue)); r = x_e − x_o is the gap. Both type boxes are centred at 0,
so the Gaussian likelihoods of the two types are equal and the Bayes update f_L leaves the belief
unchanged (up to the belief floor): inference quality is decided by b_0 alone, which is what makes
the failure probabilities below computable.

Closed-form facts (derivations in the docstrings of :func:`failure_probability` and
:func:`inference_failure_probability`), for the switch filter with V(z) = 1 − |r|, π^shield = −sign(r),
the task u_e = +1 and the :class:`CorridorPusher`, from P_0 restricted to a region:

* a calm trial never fails, a rogue trial always fails (horizon ≥ 1 + 1/(dt·(2 − 1)) steps);
* DirectCP, Ω_δ = {|r| ≤ 1 − δ}:      p = b_max / 2,           P(inference fails) = ε² / (2 b_max);
* JIST, Ω_δ ∩ {h_L = b(rogue) − ε ≥ 0}: p = (ε + b_max) / 2,    P(inference fails) = 0.

V is the calm game's value, not the belief game's, so in this scenario the trusted-inference region
(rogue plausible, Û = D) holds *more* failures than Ω_δ: every failure there is a value-model error,
none an inference error. The scenario checks the arithmetic of verification, not JIST's advantage.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TypeVar, cast

import casadi as ca
import numpy as np
import torch
from torch import nn

from toolbox.belief.hypotheses import BoxTypeHypotheses
from toolbox.dynamics.joint import InteractionSystem
from toolbox.dynamics.particle import velocity_particle
from toolbox.scenarios.base import InteractionScenario
from toolbox.scenarios.validation import check_batch
from toolbox.symbolic.adapters import LoweredModule

__all__ = ["CorridorParameters", "CorridorScenario", "CorridorValue", "CorridorFallback", "CorridorPusher",
           "CorridorInferenceScore", "STATE_LAYOUT", "CALM", "ROGUE", "build_system", "build_margin",
           "build_task_policy", "build_value", "build_fallback", "build_pusher", "build_inference_score",
           "failure_probability", "inference_failure_probability", "region_probability"]

STATE_LAYOUT: dict[str, slice] = {
    "ego": slice(0, 1),           # x_e
    "opponent": slice(1, 2),      # x_o
    "physical": slice(0, 2),
    "belief": slice(2, 4),
    "belief_class": slice(2, 4),  # b(calm), b(rogue)
}
CALM, ROGUE = 0, 1  # joint-type indices (one family, product order = member order)
REGIONS = ("directcp", "jist")
_Module = TypeVar("_Module", bound=nn.Module)



@dataclass(frozen=True)
class CorridorParameters:
    """Parameters of the corridor, with units; validated so that the closed forms hold."""

    dt_s: float = 0.1
    ego_speed_mps: float = 1.0              # |u_e| ≤ this; the task drives at +this
    opponent_speed_mps: float = 2.0         # D = [−this, this]
    calm_speed_mps: float = 0.5             # U_calm = [−this, this]
    rogue_speed_mps: float = 2.0            # U_rogue = [−this, this]
    likelihood_sigma_mps: float = 1.0
    class_threshold: float = 0.1            # ε_class of Û (and of h_L by default)
    belief_floor: float = 1e-6
    rogue_belief_max: float = 0.4           # b_max: b_0(rogue) ~ U[0, b_max]
    opponent_position_m: tuple[float, float] = (-5.0, 5.0)  # x_o(0) ~ U[·]; r_0 ~ U[−1, 1]
    goal_x_m: float = 1.0                   # the task is complete once x_e ≥ this
    horizon_steps: int = 20

    def __post_init__(self) -> None:
        for name in ("dt_s", "ego_speed_mps", "opponent_speed_mps", "calm_speed_mps", "rogue_speed_mps",
                     "likelihood_sigma_mps"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be positive and finite, got {value}")
        if not self.calm_speed_mps < self.ego_speed_mps < self.rogue_speed_mps <= self.opponent_speed_mps:
            raise ValueError("speeds must satisfy calm < ego < rogue <= opponent (the ego cancels calm, not rogue)")
        if self.dt_s * (self.ego_speed_mps + self.calm_speed_mps) >= 1.0:
            raise ValueError("dt_s * (ego_speed + calm_speed) must be < 1 m (one fallback step stays inside)")
        if not 0.0 < self.rogue_belief_max < 1.0:
            raise ValueError(f"rogue_belief_max must lie in (0, 1), got {self.rogue_belief_max}")
        if not 0.0 <= self.class_threshold <= 1.0 - self.rogue_belief_max:
            raise ValueError(f"class_threshold must lie in [0, 1 - rogue_belief_max] so calm is always "
                             f"plausible, got {self.class_threshold}")
        low, high = self.opponent_position_m
        if not low < high:
            raise ValueError(f"opponent_position_m must be an increasing pair, got {self.opponent_position_m}")
        if isinstance(self.horizon_steps, bool) or not isinstance(self.horizon_steps, int) or self.horizon_steps <= 0:
            raise ValueError(f"horizon_steps must be a positive integer, got {self.horizon_steps!r}")


# ---- the symbolic declaration ---------------------------------------------------------------------
def _type_box_function(p: CorridorParameters) -> ca.Function:
    """U_calm = [−0.5, 0.5], U_rogue = [−2, 2], independent of x (rows: calm, rogue)."""
    x = ca.SX.sym("x", 2)
    low = ca.SX(ca.DM([[-p.calm_speed_mps], [-p.rogue_speed_mps]]))
    high = ca.SX(ca.DM([[p.calm_speed_mps], [p.rogue_speed_mps]]))
    return ca.Function("type_box", [x], [low, high], ["x"], ["low", "high"])


def build_system(p: CorridorParameters) -> InteractionSystem:
    """The 4-D joint system: two 1-D velocity particles + a belief over ("calm", "rogue")."""
    ego = dataclasses.replace(
        velocity_particle(dt_s=p.dt_s, velocity_low_mps=(-p.ego_speed_mps,), velocity_high_mps=(p.ego_speed_mps,),
                          dimension=1),
        state_names=("x_e",), control_names=("u_e",))
    opponent = dataclasses.replace(
        velocity_particle(dt_s=p.dt_s, velocity_low_mps=(-p.opponent_speed_mps,),
                          velocity_high_mps=(p.opponent_speed_mps,), dimension=1),
        state_names=("x_o",), control_names=("u_o",))
    hypotheses = BoxTypeHypotheses(
        family_names=("class",), member_names=(("calm", "rogue"),), type_box=_type_box_function(p),
        likelihood_sigma=p.likelihood_sigma_mps, thresholds=(p.class_threshold,), belief_floor=p.belief_floor)
    return InteractionSystem(ego=ego, opponent=opponent, hypotheses=hypotheses)


def build_margin(p: CorridorParameters) -> ca.Function:
    """g(z) = 1 − |x_e − x_o|; g ≥ 0 safe."""
    z = ca.SX.sym("z", 4)
    return ca.Function("margin", [z], [1.0 - ca.fabs(z[0] - z[1])], ["z"], ["g"])


def build_task_policy(p: CorridorParameters) -> ca.Function:
    """π_task(z) = +ego_speed: drive right, whatever the opponent does."""
    z = ca.SX.sym("z", 4)
    return ca.Function("task_policy", [z], [ca.SX(p.ego_speed_mps)], ["z"], ["u_e"])


def build_value(p: CorridorParameters) -> ca.Function:
    """V(z) = 1 − |x_e − x_o|: the calm game's value; {V ≥ δ} is control-invariant against calm.

    From |r| ≤ c the fallback gives |r'| ≤ max(|r| − dt(1 − 0.5), dt(1 + 0.5) − |r|), so
    {|r| ≤ c} is invariant for every c ≥ dt(1 + 0.5) = 0.15. A rogue opponent at 2 m/s opens the gap
    by ≥ dt(2 − 1) per step whatever the ego does, so no superlevel set is invariant against it.
    """
    z = ca.SX.sym("z", 4)
    return ca.Function("value", [z], [1.0 - ca.fabs(z[0] - z[1])], ["z"], ["V"])


def build_fallback(p: CorridorParameters) -> ca.Function:
    """π^shield(z) = −ego_speed · sign(x_e − x_o): move toward the opponent."""
    z = ca.SX.sym("z", 4)
    return ca.Function("fallback", [z], [-p.ego_speed_mps * ca.sign(z[0] - z[1])], ["z"], ["u_e"])


def build_pusher(p: CorridorParameters) -> ca.Function:
    """π_o(z) = −opponent_speed · sign(x_e − x_o): run away from the ego at full speed (before A*)."""
    z = ca.SX.sym("z", 4)
    return ca.Function("pusher", [z], [-p.opponent_speed_mps * ca.sign(z[0] - z[1])], ["z"], ["u_o"])


def build_inference_score(p: CorridorParameters, threshold: float) -> ca.Function:
    """h_L(z) = b(rogue) − ε: ≥ 0 where rogue is plausible, so Û = D and inference cannot fail."""
    z = ca.SX.sym("z", 4)
    return ca.Function("inference_score", [z], [z[3] - threshold], ["z"], ["h_L"])


# ---- closed forms ---------------------------------------------------------------------------------
def _check_closed_form(p: CorridorParameters, level: float, region: str, threshold: float | None) -> float:
    if isinstance(level, bool) or not isinstance(level, (int, float)) or not 0.0 <= level < 1.0:
        raise ValueError(f"level must lie in [0, 1) (Ω_δ = {{|r| <= 1 - δ}} within P_0's support), got {level!r}")
    if region not in REGIONS:
        raise ValueError(f"region must be one of {REGIONS}, got {region!r}")
    eps = p.class_threshold if threshold is None else float(threshold)
    if not 0.0 <= eps <= 1.0 - p.rogue_belief_max:
        raise ValueError(f"threshold must lie in [0, 1 - rogue_belief_max] = [0, {1 - p.rogue_belief_max:g}], "
                         f"got {threshold!r}")
    if region == "jist" and eps >= p.rogue_belief_max:
        raise ValueError(f"the JIST region {{b(rogue) >= {eps:g}}} is empty for rogue_belief_max = "
                         f"{p.rogue_belief_max:g}; pick threshold < rogue_belief_max")
    return eps


def region_probability(level: float, *, region: str = "directcp", threshold: float | None = None,
                       parameters: CorridorParameters | None = None) -> float:
    """P_0(region): Ω_δ has probability 1 − δ (r_0 ~ U[−1, 1]); JIST multiplies by P(b(rogue) ≥ ε) = 1 − ε/b_max."""
    p = parameters or CorridorParameters()
    eps = _check_closed_form(p, level, region, threshold)
    inside = 1.0 - float(level)
    return inside * (1.0 - eps / p.rogue_belief_max) if region == "jist" else inside


def failure_probability(level: float, *, region: str = "directcp", threshold: float | None = None,
                        parameters: CorridorParameters | None = None) -> float:
    """P(min_t g(z_t) < 0) for the switch filter at δ = level against the pusher, z_0 ~ P_0 | region.

    Derivation (r = x_e − x_o, s = dt (rogue − ego) = 0.1 m per step):

    * calm (pusher projected to ∓0.5): a kept task action satisfies the check over Û ⊇ U_calm, whose
      worst case is a vertex (V is concave in u_o), so |r'| ≤ 1 − δ; a fallback step gives
      |r'| ≤ max(|r|, dt (1 + 0.5)). So |r_t| ≤ max(|r_0|, 1 − δ, 0.15) ≤ 1: never fails.
    * rogue (pusher projected to ∓2): r > 0 grows by dt(1 + 2) (task) or dt(2 − 1) (fallback) per step,
      r < 0 shrinks by dt(2 − 1) under both (task and fallback are both +1), so |r_t| ≥ |r_0| + s t.
      With (T − 1) s ≥ 1, |r_T| ≥ 1 + s > 1: every rogue trial fails, whatever δ and the filter's ε.

    So p = P(θ* = rogue | region) = E[b_0(rogue) | region], because θ* ~ b_0 and b_0 ⊥ r_0:

    * ``"directcp"`` (Ω_δ, b unrestricted): p = b_max / 2;
    * ``"jist"`` (Ω_δ ∩ {b(rogue) ≥ ε}):     p = (ε + b_max) / 2.

    Args:
        level: δ ∈ [0, 1).
        region: "directcp" or "jist".
        threshold: ε of h_L (default: the scenario's ε_class); unused by "directcp".
        parameters: the corridor (default parameters if None).

    Raises:
        ValueError: bad level / region / threshold, an empty JIST region, or a horizon too short for
            every rogue trial to fail.
    """
    p = parameters or CorridorParameters()
    eps = _check_closed_form(p, level, region, threshold)
    s = p.dt_s * (p.rogue_speed_mps - p.ego_speed_mps)
    if (p.horizon_steps - 1) * s < 1.0:
        raise ValueError(f"the closed form needs (horizon_steps - 1) * dt * (rogue - ego) >= 1 m, got "
                         f"{(p.horizon_steps - 1) * s:g}; use horizon_steps >= {1 + math.ceil(1.0 / s - 1e-9)}")
    if region == "jist":
        return 0.5 * (eps + p.rogue_belief_max)
    return 0.5 * p.rogue_belief_max


def inference_failure_probability(level: float, *, region: str = "directcp", threshold: float | None = None,
                                  parameters: CorridorParameters | None = None) -> float:
    """P(∃ t < T: u_o,t ∉ Û_ε(z_t)) against the pusher, z_0 ~ P_0 | region (Inference Hypothesis broken).

    The belief never moves, so Û_ε = U_calm if b(rogue) < ε and D otherwise, at every t. A calm
    opponent stays in U_calm ⊆ Û; a rogue one acts at ±2 ∉ U_calm from t = 0 (r_0 ≠ 0 a.s.). So
    inference fails iff θ* = rogue and b_0(rogue) < ε, with b ~ U[0, b_max], m = min(ε, b_max):

    * ``"directcp"``: ∫_0^m b db / b_max = m² / (2 b_max);
    * ``"jist"``: 0 (the region is b(rogue) ≥ ε).

    Args and raises as :func:`failure_probability` (here ε is also Û's threshold); the horizon is
    not restricted.
    """
    p = parameters or CorridorParameters()
    eps = _check_closed_form(p, level, region, threshold)
    if region == "jist":
        return 0.0
    m = min(eps, p.rogue_belief_max)
    return m * m / (2.0 * p.rogue_belief_max)


# ---- closed-form "networks" -----------------------------------------------------------------------
class _LoweredModule(LoweredModule):
    """A lowered CasADi Function of z (…, 4) as a parameter-free, autograd-differentiable module."""

    def _evaluate(self, states: torch.Tensor) -> torch.Tensor:
        check_batch("states", states, 4, finite=False)  # NaN passes through, as with a network
        return super()._evaluate(states)


class CorridorValue(_LoweredModule):
    """V(z) = 1 − |x_e − x_o|: (…, 4) -> (…), the interface of :class:`toolbox.networks.ValueNetwork`."""

    def __init__(self, parameters: CorridorParameters | None = None) -> None:
        super().__init__(build_value(parameters or CorridorParameters()), "closed-form corridor value 1 - |r|")

    def forward(self, states: torch.Tensor) -> torch.Tensor:
        return self._evaluate(states)[..., 0]


class CorridorFallback(_LoweredModule):
    """π^shield(z) = −sign(x_e − x_o): (…, 4) -> (…, 1), the interface of a policy network."""

    def __init__(self, parameters: CorridorParameters | None = None) -> None:
        super().__init__(build_fallback(parameters or CorridorParameters()), "closed-form corridor fallback -sign(r)")

    def forward(self, states: torch.Tensor) -> torch.Tensor:
        return self._evaluate(states)


class CorridorInferenceScore(_LoweredModule):
    """h_L(z) = b(rogue) − ε: (…, 4) -> (…), ≥ 0 where inference is predicted (here: certain) to hold."""

    def __init__(self, parameters: CorridorParameters | None = None, *, threshold: float | None = None) -> None:
        p = parameters or CorridorParameters()
        eps = p.class_threshold if threshold is None else float(threshold)
        if not 0.0 <= eps < 1.0:
            raise ValueError(f"threshold must lie in [0, 1), got {threshold!r}")
        super().__init__(build_inference_score(p, eps), f"closed-form h_L = b(rogue) - {eps:g}")
        self.threshold = eps

    def forward(self, states: torch.Tensor) -> torch.Tensor:
        return self._evaluate(states)[..., 0]


class CorridorPusher(_LoweredModule):
    """π_o(z, θ*) = −2 sign(x_e − x_o) for every type; the rollout projects it into A* (calm: ∓0.5)."""

    def __init__(self, parameters: CorridorParameters | None = None) -> None:
        super().__init__(build_pusher(parameters or CorridorParameters()), "pusher: runs away from the ego")

    def forward(self, states: torch.Tensor, true_types: torch.Tensor) -> torch.Tensor:
        if not isinstance(true_types, torch.Tensor) or true_types.shape != states.shape[:-1]:
            raise ValueError(f"true_types must be a tensor of shape {tuple(states.shape[:-1])}, "
                             f"got {getattr(true_types, 'shape', type(true_types).__name__)}")
        return self._evaluate(states)


# ---- the scenario ---------------------------------------------------------------------------------
class CorridorScenario(InteractionScenario):
    """The corridor as a scenario; ``value``, ``fallback``, ``adversary`` and ``inference_score`` are
    the closed-form modules above instead of shipped networks."""

    name = "corridor"
    layout = STATE_LAYOUT

    def __init__(self, parameters: CorridorParameters | None = None, *, dtype: torch.dtype = torch.float32,
                 device: str | torch.device = "cpu", compile: bool | None = None) -> None:
        self.parameters = parameters or CorridorParameters()
        p = self.parameters
        super().__init__(build_system(p), build_margin(p), build_task_policy(p), horizon=p.horizon_steps,
                         dtype=dtype, device=device, compile=compile)
        self._closed_forms: dict[str, nn.Module] = {}

    # ---- P_0 and θ* -----------------------------------------------------------------------------
    def draw_prior(self, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """n raw draws of (z_0, θ*) (float64 numpy): x_o, r ~ U, b(rogue) ~ U[0, b_max], θ* ~ b_0."""
        p = self.parameters
        x_o = rng.uniform(*p.opponent_position_m, size=n)
        r = rng.uniform(-1.0, 1.0, size=n)
        b_rogue = rng.uniform(0.0, p.rogue_belief_max, size=n)
        theta = np.where(rng.uniform(size=n) < b_rogue, ROGUE, CALM)
        return np.column_stack([x_o + r, x_o, 1.0 - b_rogue, b_rogue]), theta


    def task_completed(self, states: torch.Tensor) -> torch.Tensor:
        """x_e ≥ goal_x_m (1 m): 'the task action was never overridden' is not a function of the state."""
        return states[..., 0] >= self.parameters.goal_x_m

    def task_progress(self, states: torch.Tensor) -> torch.Tensor:
        """x_e, metres along the corridor."""
        return states[..., 0]

    def describe_type(self, true_type: int) -> str:
        return self.system.hypotheses.member_names[0][int(true_type)]

    # ---- closed-form artifacts ------------------------------------------------------------------
    def _module(self, key: str, build: Callable[[], _Module]) -> _Module:
        """The closed-form module cached under ``key``, built by ``build`` on first use."""
        if key not in self._closed_forms:
            self._closed_forms[key] = build()
        # each key is only ever built by one property's ``build``, so the cached module is its type
        return cast(_Module, self._closed_forms[key])

    @property
    def value(self) -> CorridorValue:
        """V(z) = 1 − |x_e − x_o|."""
        return self._module("value", lambda: CorridorValue(self.parameters))

    @property
    def fallback(self) -> CorridorFallback:
        """π^shield(z) = −sign(x_e − x_o)."""
        return self._module("fallback", lambda: CorridorFallback(self.parameters))

    @property
    def adversary(self) -> CorridorPusher:
        """The pusher π_o(z, θ*) = −2 sign(x_e − x_o)."""
        return self._module("adversary", lambda: CorridorPusher(self.parameters))

    @property
    def inference_score(self) -> CorridorInferenceScore:
        """h_L(z) = b(rogue) − ε_class."""
        return self._module("inference_score", lambda: CorridorInferenceScore(self.parameters))

    # ---- closed-form facts, for this scenario's parameters ---------------------------------------
    def failure_probability(self, level: float, *, region: str = "directcp", threshold: float | None = None
                            ) -> float:
        """:func:`failure_probability` with this scenario's parameters."""
        return failure_probability(level, region=region, threshold=threshold, parameters=self.parameters)

    def inference_failure_probability(self, level: float, *, region: str = "directcp",
                                      threshold: float | None = None) -> float:
        """:func:`inference_failure_probability` with this scenario's parameters."""
        return inference_failure_probability(level, region=region, threshold=threshold, parameters=self.parameters)

    def region_probability(self, level: float, *, region: str = "directcp", threshold: float | None = None
                           ) -> float:
        """:func:`region_probability` with this scenario's parameters."""
        return region_probability(level, region=region, threshold=threshold, parameters=self.parameters)
