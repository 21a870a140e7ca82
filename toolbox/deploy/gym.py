"""A gymnasium environment for any scenario, and a wrapper that filters its actions through a safety filter.

`ScenarioEnv` is one closed-loop trial of `toolbox.rollout.rollout` as a `gymnasium.Env`: the observation is
the information state z, the action the ego's u_e, the opponent a callable (states, true_types) -> u_o (the
scenario's adversary, a league member, ...), z_0 and θ* are drawn from P_0 with the env's seeded generator, and
every step is z_{t+1} = F(z_t, u_e, u_o) with the scenario's own step (which also updates the belief).

`SafetyFilterWrapper` puts a toolbox filter φ between the agent and the env: the agent proposes u_task, the env
applies φ(z, u_task), and ``info`` says whether φ intervened. Given a certificate it refuses a filter (or an
opponent) that is not the one the certificate is about.

gymnasium is an optional dependency (the ``toolbox[deploy]`` extra); only this module imports it.
"""

from __future__ import annotations

import math
import warnings
from typing import Any, SupportsFloat

import numpy as np
import torch

try:
    import gymnasium
    from gymnasium import spaces
except ImportError as error:  # pragma: no cover - exercised in a subprocess without gymnasium
    raise ImportError(
        "toolbox.deploy.gym needs gymnasium, an optional dependency of the toolbox: install the deploy extra, "
        "pip install 'toolbox[deploy]' (or pip install gymnasium)") from error

from toolbox.deploy.identity import as_certificate, deployment_identity, format_identity, identity_mismatches
from toolbox.filters.protocol import FilterStatus
from toolbox.filters.verified import REJECTED_STATUS, Rejected, VerifiedFilter
from toolbox.identity import describe
from toolbox.rollout.league import ModelPredictiveSearch
from toolbox.rollout.opponents import NominalOpponent, confine, opponent_model_of
from toolbox.scenarios.base import InteractionScenario
from toolbox.scenarios.capabilities import ProvidesNetworks, require
from toolbox.scenarios.validation import BELIEF_TOLERANCE

__all__ = ["ScenarioEnv", "SafetyFilterWrapper", "OPPONENT_NAMES"]

OPPONENT_NAMES = ("adversary", "nominal")
"""The opponents `ScenarioEnv` builds by name: the scenario's shipped adversary, or the nominal human."""


def _numpy_dtype(dtype: torch.dtype) -> np.dtype:
    return torch.empty(0, dtype=dtype).numpy().dtype


class ScenarioEnv(gymnasium.Env[np.ndarray, np.ndarray]):
    """One closed-loop trial of a scenario as a gymnasium environment (no rendering).

    * Observation: the information state z_t, shape (n,), the scenario's dtype. Physical components are
      unbounded; each belief component lies in [−tol, 1 + K·tol] (tol = ``BELIEF_TOLERANCE``, K the size of
      its family): the states the scenario's own check accepts.
    * Action: u_e in ``Box(scenario.ego_control_low, scenario.ego_control_high)``. An action outside the box
      is saturated by F, as in every rollout; a NaN or a wrong shape raises ``ValueError``.
    * Opponent: u_o = π_o(z_t, θ*), confined as `toolbox.rollout.rollout` confines it: projected into
      A*(x) = U_θ*(x) for a typed opponent, clipped to D for one declaring ``opponent_model = "free"``.
    * Reset: (z_0, θ*) ~ P_0 by ``scenario.sample_initial_states(1, self.np_random)``, so ``reset(seed=s)``
      gives the same start for the same s; ``options={"initial_state": z_0, "true_type": θ*}`` starts from
      a given one.
    * Step: z_{t+1} = ``scenario.step(z_t, u_e, u_o)`` (the dynamics and the Bayes update of the belief).
    * Reward: r_t = p(z_{t+1}) − p(z_t) + ``completion_reward`` at the first completion − ``failure_penalty``
      if g(z_{t+1}) < 0, with p = ``scenario.task_progress`` (0 where the scenario defines none).
    * Terminated: on failure, g(z_{t+1}) < 0 (the trial is unsafe, J = min_t g(z_t) < 0), or on task
      completion (``scenario.task_completed``) when ``terminate_on_completion``. Truncated: at t = T.

    `toolbox.rollout.rollout` and `verify` do not stop at completion: a trial is unsafe if g < 0 at any
    t ≤ T. With ``terminate_on_completion=False`` an episode ends only on failure or at T, and its outcome
    is exactly the rollout's (``tests/test_gym.py`` holds the two to the same J).

    ``info`` (reset and step): ``g`` = g(z_t), ``safety_score`` = min over the episode of g so far,
    ``failed`` (g < 0), ``task_completed`` (at some step of the episode), ``true_type`` θ*, ``step`` t;
    after a step also ``opponent_action`` u_o as applied, ``inference_held`` (u_o ∈ Û(z_t) for the tracked
    bound) and ``inference_failed`` (u_o ∉ Û at some step so far). Without ``track_inference`` the last two
    are absent.

    Args:
        scenario: the system (any `toolbox.scenarios.InteractionScenario`).
        opponent: ``"adversary"`` (the scenario's shipped adversary; needs the networks capability),
            ``"nominal"`` (the centre of A*(x)), or a callable (states (B, n), true_types (B,)) -> (B, m_o),
            e.g. a `toolbox.rollout.league` member or `toolbox.rollout.opponents.free_adversary`. It should
            be a deterministic state feedback (the env does not reset it).
        horizon: T in steps (defaults to ``scenario.horizon``).
        failure_penalty: subtracted from the reward on the failing step (≥ 0).
        completion_reward: added on the step the task is first completed (≥ 0).
        terminate_on_completion: end the episode when the task is completed.
        inference_bound: the opponent bound whose Inference Hypothesis u_o ∈ Û(z) is tracked (defaults to
            ``scenario.inferred_bound()``; pass a filter's ``bound`` to track the filter's Û).
        track_inference: evaluate the Inference Hypothesis at every step (one bound check per step).

    Raises:
        ValueError: on an argument outside the ranges above, an unknown opponent name, a scenario without
            the networks an opponent name needs, or `ModelPredictiveSearch` (a plan search, not a feedback).
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self, scenario: InteractionScenario, opponent: Any = "adversary", *, horizon: int | None = None,
                 failure_penalty: float = 10.0, completion_reward: float = 0.0, terminate_on_completion: bool = True,
                 inference_bound=None, track_inference: bool = True) -> None:
        if not isinstance(scenario, InteractionScenario):
            raise ValueError(f"scenario must be a toolbox.scenarios.InteractionScenario, got {type(scenario).__name__}")
        T = scenario.horizon if horizon is None else horizon
        if isinstance(T, bool) or not isinstance(T, (int, np.integer)) or T <= 0:
            raise ValueError(f"horizon must be a positive integer or None (the scenario's), got {horizon!r}")
        for name, value in (("failure_penalty", failure_penalty), ("completion_reward", completion_reward)):
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not (0.0 <= value < math.inf):
                raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
        self.scenario = scenario
        self.opponent = _opponent(scenario, opponent)
        self.opponent_model = opponent_model_of(self.opponent)
        self.horizon = int(T)
        self.failure_penalty = float(failure_penalty)
        self.completion_reward = float(completion_reward)
        self.terminate_on_completion = bool(terminate_on_completion)
        self.track_inference = bool(track_inference)
        self.inference_bound = scenario.inferred_bound() if inference_bound is None else inference_bound
        if self.track_inference and not callable(getattr(self.inference_bound, "contains", None)):
            raise ValueError(f"inference_bound must be an opponent bound with contains(states, actions), got "
                             f"{type(inference_bound).__name__}")
        self._dtype = _numpy_dtype(scenario.dtype)
        self.observation_space = spaces.Box(*_observation_bounds(scenario, self._dtype), dtype=self._dtype)
        self.action_space = spaces.Box(scenario.ego_control_low.cpu().numpy().astype(self._dtype),
                                       scenario.ego_control_high.cpu().numpy().astype(self._dtype), dtype=self._dtype)
        self._z: torch.Tensor | None = None  # (1, n) the current state
        self._theta: torch.Tensor | None = None  # (1,) θ*
        self._t = 0
        self._J = math.inf
        self._completed = False
        self._inference_failed = False
        self._progress: torch.Tensor | None = None
        self._over = False

    # ---- what the env is at ---------------------------------------------------------------------
    @property
    def state(self) -> torch.Tensor:
        """A copy of the current information state z_t, (n,), in the scenario's dtype."""
        if self._z is None:
            raise RuntimeError("the environment has no state yet; call reset() first")
        return self._z[0].clone()

    @property
    def true_type(self) -> int:
        """θ*, the opponent's true joint type in this episode."""
        if self._theta is None:
            raise RuntimeError("the environment has no episode yet; call reset() first")
        return int(self._theta[0])

    @property
    def elapsed_steps(self) -> int:
        """t, the steps taken in this episode."""
        return self._t

    def describe(self) -> str:
        return (f"ScenarioEnv({getattr(self.scenario, 'name', type(self.scenario).__name__)}, opponent: "
                f"{describe(self.opponent)} [{self.opponent_model}], T={self.horizon})")

    def action_tensor(self, action: Any, name: str = "action") -> torch.Tensor:
        """``action`` as a (m_e,) tensor of the scenario's dtype and device, checked for shape and finiteness.

        Args:
            action: an array-like of m_e numbers.
            name: the argument's name in error messages.

        Raises:
            ValueError: naming ``name``, on a wrong shape or a NaN or inf.
        """
        m = self.scenario.ego_control_dim
        try:
            array = np.asarray(action, dtype=np.float64)
        except (TypeError, ValueError) as error:
            raise ValueError(f"{name} must be an array of {m} numbers, got {action!r}") from error
        if array.shape != (m,):
            raise ValueError(f"{name} must have shape ({m},), got {array.shape}")
        if not np.isfinite(array).all():
            raise ValueError(f"{name} contains NaN or inf: {array.tolist()}")
        return torch.as_tensor(array, dtype=self.scenario.dtype, device=self.scenario.device)

    # ---- the gymnasium API ----------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode from (z_0, θ*) ~ P_0, or from ``options["initial_state"]`` and ``options["true_type"]``.

        Args:
            seed: seeds the env's generator (``self.np_random``), as in every gymnasium env.
            options: None, or a dict with both ``"initial_state"`` (n numbers, a valid z with g(z) ≥ 0) and
                ``"true_type"`` (an integer in [0, n_types)).

        Returns:
            (z_0, info).

        Raises:
            ValueError: on unknown option keys or an invalid initial state or true type.
        """
        super().reset(seed=seed)
        sc = self.scenario
        if options:
            z, theta = self._given_start(options)
        else:
            initial = sc.sample_initial_states(1, self.np_random)
            z, theta = initial.states, initial.true_types
        with torch.no_grad():
            g = float(sc.margin(z, check=False)[0])
            self._completed = bool(sc.task_completed(z)[0])
            self._progress = sc.task_progress(z)
        self._z, self._theta = z, theta
        self._t, self._J, self._inference_failed, self._over = 0, g, False, False
        return self._observation(), self._info(g)

    def step(self, action: Any) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        """One step of the closed loop with the ego action ``action``.

        Args:
            action: u_e, m_e numbers (saturated to the control box by F).

        Returns:
            (z_{t+1}, reward, terminated, truncated, info).

        Raises:
            RuntimeError: before `reset` or after the episode ended.
            ValueError: on an action of the wrong shape or with NaN or inf.
            FloatingPointError: if the closed loop produced a non-finite state.
        """
        if self._z is None or self._theta is None:
            raise RuntimeError("call reset() before step()")
        if self._over:
            raise RuntimeError("the episode has ended (terminated or truncated); call reset()")
        sc, z, theta = self.scenario, self._z, self._theta
        u_e = self.action_tensor(action)[None]
        with torch.no_grad():
            u_o = confine(sc, self.opponent_model, z, theta, self.opponent(z, theta).to(z.dtype))
            held = bool(self.inference_bound.contains(z, u_o)[0]) if self.track_inference else True
            z_next = sc.step(z, u_e, u_o, check=False)
            if not bool(torch.isfinite(z_next).all()):
                raise FloatingPointError("the closed loop produced a non-finite state; check the policies")
            g = float(sc.margin(z_next, check=False)[0])
            completed_now = bool(sc.task_completed(z_next)[0])
            progress = sc.task_progress(z_next)
        reward = 0.0
        if progress is not None and self._progress is not None:
            reward += float(progress[0]) - float(self._progress[0])
        if completed_now and not self._completed:
            reward += self.completion_reward
        failed = g < 0.0
        if failed:
            reward -= self.failure_penalty
        self._z, self._progress, self._t = z_next, progress, self._t + 1
        self._J = min(self._J, g)
        self._completed = self._completed or completed_now
        self._inference_failed = self._inference_failed or not held
        terminated = failed or (completed_now and self.terminate_on_completion)
        truncated = not terminated and self._t >= self.horizon
        self._over = terminated or truncated
        info = self._info(g)
        info["opponent_action"] = u_o[0].cpu().numpy().copy()
        if self.track_inference:
            info["inference_held"] = held
            info["inference_failed"] = self._inference_failed
        return self._observation(), float(reward), bool(terminated), bool(truncated), info

    # ---- internals ------------------------------------------------------------------------------
    def _observation(self) -> np.ndarray:
        assert self._z is not None
        return self._z[0].detach().cpu().numpy().copy()

    def _info(self, g: float) -> dict[str, Any]:
        return {"g": g, "safety_score": self._J, "failed": g < 0.0, "task_completed": self._completed,
                "true_type": self.true_type, "step": self._t}

    def _given_start(self, options: dict[str, Any]) -> tuple[torch.Tensor, torch.Tensor]:
        sc = self.scenario
        unknown = sorted(set(options) - {"initial_state", "true_type"})
        if unknown or set(options) != {"initial_state", "true_type"}:
            raise ValueError(f"options must hold both 'initial_state' and 'true_type' (or be empty), got keys "
                             f"{sorted(options)}")
        try:
            array = np.asarray(options["initial_state"], dtype=np.float64)
        except (TypeError, ValueError) as error:
            raise ValueError(f"options['initial_state'] must be {sc.state_dim} numbers") from error
        if array.shape != (sc.state_dim,):
            raise ValueError(f"options['initial_state'] must have shape ({sc.state_dim},), got {array.shape}")
        z = torch.as_tensor(array, dtype=sc.dtype, device=sc.device)[None]
        if not bool(torch.isfinite(z).all()):
            raise ValueError("options['initial_state'] contains NaN or inf")
        sc.check_states(z, "options['initial_state']")
        g = float(sc.margin(z, check=False)[0])
        if g < 0:
            raise ValueError(f"options['initial_state'] must be safe (g(z_0) >= 0, as P_0 is), got g = {g:.6g}")
        theta = options["true_type"]
        if isinstance(theta, bool) or not isinstance(theta, (int, np.integer)) or not 0 <= theta < sc.n_types:
            raise ValueError(f"options['true_type'] must be an integer in [0, {sc.n_types}), got {theta!r}")
        return z, torch.tensor([int(theta)], dtype=torch.long, device=sc.device)


def _opponent(scenario: InteractionScenario, opponent: Any):
    """The opponent callable for ``opponent`` (a name of `OPPONENT_NAMES` or a callable)."""
    if isinstance(opponent, str):
        if opponent == "adversary":
            return require(scenario, ProvidesNetworks, purpose="ScenarioEnv(opponent='adversary')").adversary
        if opponent == "nominal":
            return scenario.sampled_opponent(NominalOpponent(scenario))
        raise ValueError(f"opponent must be one of {OPPONENT_NAMES} or a callable (states, true_types) -> actions, "
                         f"got {opponent!r}")
    if isinstance(opponent, ModelPredictiveSearch):
        raise ValueError("opponent must be a state feedback; ModelPredictiveSearch searches plans over whole "
                         "rollouts (use it with toolbox.rollout.League)")
    if not callable(opponent):
        raise ValueError(f"opponent must be one of {OPPONENT_NAMES} or a callable (states, true_types) -> actions, "
                         f"got {type(opponent).__name__}")
    return opponent


def _observation_bounds(scenario: InteractionScenario, dtype: np.dtype) -> tuple[np.ndarray, np.ndarray]:
    """(low, high) of z: unbounded physical components, beliefs within the scenario check's tolerance."""
    low = np.full(scenario.state_dim, -np.inf, dtype=dtype)
    high = np.full(scenario.state_dim, np.inf, dtype=dtype)
    offset = scenario.physical_dim
    for family in scenario.system.hypotheses.family_slices():
        rows = slice(family.start + offset, family.stop + offset)
        size = family.stop - family.start
        low[rows] = -BELIEF_TOLERANCE  # b ≥ −tol and Σ b ≤ 1 + tol (check_beliefs) give b ≤ 1 + size·tol
        high[rows] = 1.0 + size * BELIEF_TOLERANCE
    return low, high


class SafetyFilterWrapper(gymnasium.Wrapper[np.ndarray, np.ndarray, np.ndarray, np.ndarray]):
    """Filters the actions of a `ScenarioEnv` (or of a wrapper around one) through a toolbox safety filter.

    The agent's action is u_task; the env applies φ(z_t, u_task) (``safety_filter.filter`` on the env's
    current z_t, one state). Step ``info`` adds ``task_action`` (u_task), ``filter_action`` (what the env
    applied), ``filter_intervened`` (φ changed u_task: every status but TASK and TASK_CLIPPED),
    ``filter_status`` (the `FilterStatus` name, ``"REJECTED"`` for a row Algorithm 2 rejected) and
    ``filter_value`` (the worst-case value the decision used).

    With ``certificate=`` (a `toolbox.conformal.Certificate` or `Verification`) the wrapper checks at
    construction that the filter and the env's opponent are what the certificate identifies: the scenario
    name, δ, V's content hash, the thresholds of Û, and (``check_opponent``) the opponent's hash and
    opponent model, each derived as `verify` derives it (`deployment_identity`); any difference raises a
    ``ValueError`` naming both identities. A certificate computed on other numerics than the filter's one-state
    calls (``toolbox.filters.online.single_state_numerics``) only warns: the two decide alike except within
    about 1e-4 of δ (build the filter with ``online=False`` to deploy the certified numerics).

    A `VerifiedFilter` (Algorithm 2) is checked against its own certificate when ``certificate`` is not
    given, and each `reset` starts its episode at z_0 (reset ``info["verified_action"]``: ``"filter"``,
    ``"fallback"`` or ``"reject"``). A rejected start raises `toolbox.filters.verified.Rejected` at the
    first step (also from a guard built with ``raise_on_reject=False``: there is no action to apply).

    Args:
        env: a `ScenarioEnv`, or a wrapper whose ``unwrapped`` is one (observations need not be z: the
            filter reads the env's own state).
        safety_filter: a toolbox filter, ``filter(states, task_actions) -> FilterOutput``, for the env's scenario.
        certificate: the certificate the deployment claims (None: no identity check).
        check_opponent: compare the env's opponent with the certificate's too.

    Raises:
        ValueError: on an env that is not a `ScenarioEnv`, a filter for another scenario (other sizes or
            name) or without ``filter``, or an identity that differs from the certificate's.
    """

    def __init__(self, env: gymnasium.Env, safety_filter, *, certificate=None, check_opponent: bool = True) -> None:
        super().__init__(env)
        base = env.unwrapped
        if not isinstance(base, ScenarioEnv):
            raise ValueError(f"env must be a ScenarioEnv or wrap one, got {type(base).__name__}")
        if not callable(getattr(safety_filter, "filter", None)) or not hasattr(safety_filter, "level"):
            raise ValueError(f"safety_filter must be a toolbox SafetyFilter (filter(states, task_actions), level), "
                             f"got {type(safety_filter).__name__}")
        deployed = safety_filter.safety_filter if isinstance(safety_filter, VerifiedFilter) else safety_filter
        _check_same_scenario(base.scenario, getattr(deployed, "scenario", None))
        self.base_env = base
        self.safety_filter = safety_filter
        if certificate is None and isinstance(safety_filter, VerifiedFilter):
            certificate = safety_filter.certificate
        self.certificate = None if certificate is None else as_certificate(certificate)
        if self.certificate is not None:
            identity = deployment_identity(safety_filter, opponent=base.opponent if check_opponent else None,
                                           scenario=base.scenario)
            differences = identity_mismatches(self.certificate, identity)
            if differences:
                certified = {name: getattr(self.certificate, name) for name in identity}
                raise ValueError(
                    f"SafetyFilterWrapper: the filter's identity differs from the certificate's in "
                    f"{', '.join(differences)}: filter {format_identity(identity)} vs certificate "
                    f"{format_identity(certified)}; wrap the filter (and opponent) that was verified, or verify "
                    f"this one")
            if not isinstance(safety_filter, VerifiedFilter):  # a VerifiedFilter compares numerics itself
                _warn_numerics(self.certificate, safety_filter)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset the env (and start a `VerifiedFilter`'s episode at z_0).

        Args:
            seed: as for `ScenarioEnv.reset`.
            options: as for `ScenarioEnv.reset`.
        """
        observation, info = self.env.reset(seed=seed, options=options)
        if isinstance(self.safety_filter, VerifiedFilter):
            decision = self.safety_filter.start(self.base_env.state)[0]
            info["verified_action"] = decision.action
        return observation, info

    def step(self, action: Any) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        """Apply φ(z_t, ``action``) to the env.

        Args:
            action: u_task, the agent's proposed ego action (m_e numbers).

        Returns:
            (observation, reward, terminated, truncated, info) of the env, ``info`` with the filter's fields.

        Raises:
            ValueError: on an action of the wrong shape or with NaN or inf, as the env.
            toolbox.filters.verified.Rejected: a `VerifiedFilter` rejected z_0.
        """
        u_task = self.base_env.action_tensor(action)
        with torch.no_grad():
            out = self.safety_filter.filter(self.base_env.state, u_task)
        status = int(out.status)
        if status == REJECTED_STATUS:  # Algorithm 2 gave no action (a guard that does not raise on reject)
            raise Rejected("the VerifiedFilter rejected this episode's z_0 (outside the certified region) and gives no "
                           "action; reset() for another start, or deploy it with on_reject='fallback'",
                           rejected=torch.ones(1, dtype=torch.bool))
        applied = out.actions.detach().cpu().numpy().copy()
        observation, reward, terminated, truncated, info = self.env.step(applied)
        info["task_action"] = u_task.cpu().numpy().copy()
        info["filter_action"] = applied
        info["filter_intervened"] = bool(out.intervened)
        info["filter_status"] = "REJECTED" if status == REJECTED_STATUS else FilterStatus(status).name
        info["filter_value"] = float(out.value)
        return observation, reward, terminated, truncated, info


def _check_same_scenario(scenario: InteractionScenario, filter_scenario) -> None:
    if filter_scenario is None:
        return
    for attribute in ("state_dim", "ego_control_dim"):
        theirs, ours = getattr(filter_scenario, attribute, None), getattr(scenario, attribute)
        if theirs != ours:
            raise ValueError(f"safety_filter is for a scenario with {attribute} {theirs}, the env's has {ours}")
    name, env_name = getattr(filter_scenario, "name", None), getattr(scenario, "name", None)
    if name != env_name:
        raise ValueError(f"safety_filter is for scenario {name!r}, the env runs {env_name!r}")


def _warn_numerics(certificate, safety_filter) -> None:
    certified = (getattr(certificate, "backend", ""), getattr(certificate, "dtype", ""))
    if not certified[0] or getattr(safety_filter, "scenario", None) is None:
        return
    from toolbox.filters.online import single_state_numerics

    deployed = single_state_numerics(safety_filter)
    if deployed != certified:
        warnings.warn(f"the certificate was computed on {certified[0]} ({certified[1]}), but one-state calls of this "
                      f"filter run {deployed[0]} ({deployed[1]}); the two decide the same except within about 1e-4 "
                      f"of δ (build the filter with online=False to deploy the certified numerics)", UserWarning,
                      stacklevel=3)
