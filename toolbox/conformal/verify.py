"""Conformal safety verification of a filter: DirectCP (paper Prop. 1) and JIST (Thm. 1, Algorithm 1).

`verify` samples N initial states i.i.d. from P_0 restricted to the method's region (Ω_δ or Ω_δ|h,
`toolbox.conformal.regions`), rolls the filtered closed loop out from each, counts the k unsafe
trials (J = min_t g(z_t) < 0, eq. 6) and returns a `Verification`: the `Certificate` with ε from (N, k, β)
(`toolbox.conformal.certification.certify_trials`, the one certification path), the region, the initial
states and the per-trial rollouts.

N is fixed in advance and every trial is counted: there is no early stopping, which would void
the binomial-tail guarantee.

The jobs underneath, one module each: the streaming sampler (`toolbox.conformal.sampler`: the states are
drawn shard by shard, as the region sampler accepts them, so memory is bounded by the shard size, not by
N), the shards with their retries and executors (`toolbox.conformal.shards`; Ray in
`toolbox.conformal.ray_executor`), checkpoints (`toolbox.conformal.checkpoint`). Only the initial states
and per-trial scalar outcomes are kept (the state plus 18 bytes per trial), or, with
``keep_trials=False``, only the counts.

Reproducibility: the states depend only on ``(seed, n)`` (see `sample_region`; the streaming sampler
draws the same states, in the same order), and a trial's outcome does not depend on the shard it ran in,
so the certificate and every per-trial array are bit-identical for any shard size, number of workers and
executor (see `toolbox.conformal.shards` and ``tests/test_determinism.py``). Opponents must be
deterministic functions of (z, θ*) for this to hold.

Workers: ``executor=None`` (the default) runs the shards in this process. The library does not start
processes on its own: a pool costs seconds to start and needs picklable (or cloudpicklable) objects, so the
caller chooses and owns it (``executor=toolbox.pools.spawn_pool(n)``). The ``toolbox verify`` command does
start one worker per available core by default (`toolbox.pools.available_cores`; ``--workers 0``: in
this process), with the same certificate bit for bit.

Faults: with ``checkpoint_dir``, every finished shard and the certificate are saved; a killed run
restarted with the same arguments redoes no finished shard and gives the identical certificate. A worker
process that dies is retried up to ``retries`` times; after that `ShardFailedError` names the shards.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable, Iterator, Optional, Union

import numpy as np

from toolbox.checks import check_nonnegative_int, check_positive_int
from toolbox.conformal.bounds import check_open_unit
from toolbox.conformal.certificate import METHODS, Certificate
from toolbox.conformal.certification import TrialCounts, certify_trials
from toolbox.conformal.shards import (DEFAULT_RETRIES, RESULT_FIELDS, join_arrays, result_from_arrays, rollout_bar,
                                      run_shards)
from toolbox.streams import check_seed

if TYPE_CHECKING:
    import torch

    from toolbox.conformal.checkpoint import CheckpointStore
    from toolbox.conformal.regions import Region
    from toolbox.filters.protocol import SafetyFilter
    from toolbox.rollout.closed_loop import RolloutResult
    from toolbox.scenarios.base import InitialStates, InteractionScenario

# torch, the regions and the rollouts are imported inside the functions that use them: this module is
# imported by `toolbox.conformal` (and so by its pytest plugin), which must not need the layers below.

__all__ = ["DEFAULT_SHARD_SIZE", "Verification", "verify"]

DEFAULT_SHARD_SIZE = 2000
"""Rollouts per shard of `verify`, by default."""


@dataclass(frozen=True, eq=False, repr=False)
class Verification:
    """The result of `verify`: the certificate and what it was computed on (paper Algorithm 1).

    Deploy it with ``toolbox.filters.VerifiedFilter.from_verification(verification, fallback_filter=...)``
    (Algorithm 2), which takes the region and the filter from here.

    Attributes:
        certificate: the `Certificate`: P(unsafe) ≤ ε with probability ≥ 1 − β, with what it identifies
            (δ, the hashes of V, h_L and the opponent, the h_L and Û thresholds).
        region: the region the certificate holds on, Ω_δ (DirectCP) or Ω_δ|h (JIST), a
            `toolbox.conformal.regions.Region`; ``region.contains(z_0)`` is Algorithm 2's check.
        initial_states: the N initial states and true types θ* that were rolled out, in trial order
            (``None`` with ``keep_trials=False``).
        rollouts: the per-trial `toolbox.rollout.RolloutResult` (no trajectories), row i from
            ``initial_states`` row i (``None`` with ``keep_trials=False``).
        safety_filter: the certified filter φ.
        opponent: the opponent policy π_o the rollouts were run against.
    """

    certificate: Certificate
    region: Region
    initial_states: Optional[InitialStates]
    rollouts: Optional[RolloutResult]
    safety_filter: SafetyFilter
    opponent: Any

    @property
    def method(self) -> str:
        """The verification method, ``"directcp"`` or ``"jist"`` (the certificate's and the region's)."""
        return self.certificate.method

    @property
    def level(self) -> float:
        """δ, the level the certificate holds at (the certificate's and the region's)."""
        return self.certificate.level

    def __repr__(self) -> str:
        trials = "counts only" if self.rollouts is None else f"{len(self.rollouts)} rollouts kept"
        return f"Verification({self.certificate!r}, region {self.region.describe()}, {trials})"

    __str__ = __repr__


@dataclass(frozen=True)
class _Settings:
    """verify's arguments, checked, and what they resolve to (the region, the opponent)."""

    n_samples: int
    confidence: float
    seed: int
    shard_size: int
    horizon: int
    retries: int
    window: Optional[int]
    max_draws: Optional[int]
    region: Region
    opponent: Any
    opponent_model: str


def verify(
    scenario: InteractionScenario,
    safety_filter: SafetyFilter,
    *,
    method: str,
    n_samples: int,
    confidence: float,
    seed: int,
    level: Optional[float] = None,
    value: Optional[Callable[[torch.Tensor], torch.Tensor]] = None,
    opponent: Optional[Callable[[torch.Tensor, torch.Tensor], torch.Tensor]] = None,
    inference_score: Optional[Callable[[torch.Tensor], torch.Tensor]] = None,
    opponent_model: Optional[str] = None,
    horizon: Optional[int] = None,
    executor: Any = None,
    shard_size: int = DEFAULT_SHARD_SIZE,
    max_draws: Optional[int] = None,
    progress: bool = True,
    keep_trials: bool = True,
    checkpoint_dir: Union[str, os.PathLike, None] = None,
    retries: int = DEFAULT_RETRIES,
    max_in_flight: Optional[int] = None,
) -> Verification:
    """Certify a safety filter: P(unsafe) ≤ ε from z_0 in the method's region, with probability ≥ 1 − β.

    Steps: (1) N initial states i.i.d. from P_0 restricted to Ω_δ = {V ≥ δ} (DirectCP) or
    Ω_δ|h = {V ≥ δ, h_L ≥ 0} (JIST), drawn shard by shard; (2) N closed-loop rollouts of the filtered task
    policy against the opponent over T steps, one shard at a time (or a window of shards on ``executor``);
    (3) k = #{J < 0}; (4) ε = violation_bound(N, k, β).

    The region is the filter's own: δ and V are ``safety_filter.level`` and ``safety_filter.value``. Passing
    ``level`` or ``value`` is only for filters that lack them; a different one is refused (a certificate at
    another δ or for another V would not be about this filter).

    Args:
        scenario: the system, P_0, the margin g and the task policy.
        safety_filter: φ, a `toolbox.filters.SafetyFilter`.
        method: ``"directcp"`` (Prop. 1) or ``"jist"`` (Thm. 1), case-insensitive.
        n_samples: N, the number of rollouts, fixed in advance (a positive integer).
        confidence: β in (0, 1); the certificate holds with probability at least 1 − β.
        seed: non-negative integer seed of the initial-state sampler.
        level: δ of the region (a Python, numpy or 0-d torch number); defaults to ``safety_filter.level``,
            and must equal it when the filter has one.
        value: V defining the region; defaults to ``safety_filter.value``, and must be it (or have the same
            content hash) when the filter has one.
        opponent: π_o(z, θ*), deterministic; defaults to the model's opponent: ``scenario.adversary``
            (typed), or `toolbox.rollout.opponents.free_adversary` of the filter (free).
        inference_score: h_L (JIST only); defaults to ``scenario.inference_score`` (typed) or
            ``scenario.inference_score_free`` (free).
        opponent_model: ``"typed"`` or ``"free"`` (:mod:`toolbox.rollout.opponents`); defaults to the
            opponent's own (``"typed"`` when no opponent is given). Recorded in the certificate.
        horizon: T in steps; defaults to ``scenario.horizon``.
        executor: anything with ``submit(fn, *args)`` returning a future with ``result()`` (a
            `concurrent.futures.Executor`, e.g. ``toolbox.pools.spawn_pool(n)``, a
            `toolbox.conformal.RayExecutor`, …); ``None`` (the default) runs the shards in this process.
            Except for a ThreadPoolExecutor, the scenario, filter and opponent are sent as one serialised
            payload (pickle, or cloudpickle when pickle cannot), deserialised once per worker.
        shard_size: S, rollouts per shard (a positive integer); memory grows with S, not with N.
        max_draws: cap on P_0 draws of the region sampler; defaults to 200 × N.
        progress: show tqdm bars (rollouts, with their rate in rollouts per second). ``True`` by default,
            like every ``progress`` of the public API.
        keep_trials: keep the initial states and the per-trial outcomes in the result (18 bytes per trial
            for the outcomes, plus the states); ``False`` keeps only the counts the certificate needs
            (``initial_states`` and ``rollouts`` are then ``None``), for N = 10^6 and more.
        checkpoint_dir: save every finished shard and the certificate under this directory
            (`toolbox.conformal.checkpoint.CheckpointStore`); a rerun with the same arguments reuses them.
        retries: how many times a shard whose worker process died is resubmitted (a non-negative integer).
            A broken ``ProcessPoolExecutor`` is replaced by a new one with its arguments; the shards of any other
            broken executor fail with `ShardFailedError`.
        max_in_flight: shards submitted to ``executor`` ahead of the one being gathered; defaults to twice
            the executor's workers (at least 4; 4 for an executor of unknown size).

    Returns:
        The `Verification`: ``.certificate``, ``.region``, ``.initial_states``, ``.rollouts``.

    Raises:
        ValueError: a bad argument (the message names it): N ≤ 0, β outside (0, 1), an unknown
            method, JIST without an inference score, a filter without ``level`` or ``value``, a ``level``
            or ``value`` other than the filter's own, a non-positive shard size or horizon, a negative seed
            or retries.
        TypeError: the executor has no ``submit``, or the payload cannot be serialised for it.
        FloatingPointError: a rollout produced a NaN safety score (never silently counted).
        RegionSamplingError: the region is too rare under P_0 to reach N within ``max_draws``.
        ShardFailedError: a shard's worker died more than ``retries`` times.
    """
    start = time.perf_counter()
    if executor is not None and not callable(getattr(executor, "submit", None)):
        raise TypeError(f"executor must have a submit(fn, *args) method, got {type(executor).__name__}")
    settings = _settings(scenario, safety_filter, method=method, n_samples=n_samples, confidence=confidence,
                         seed=seed, level=level, value=value, opponent=opponent, inference_score=inference_score,
                         opponent_model=opponent_model, horizon=horizon, shard_size=shard_size,
                         max_draws=max_draws, retries=retries, max_in_flight=max_in_flight)

    def result(certificate: Certificate, trials: Optional[_Trials] = None) -> Verification:
        initial, rollouts = (None, None) if trials is None else trials.kept(scenario)
        return Verification(certificate=certificate, region=settings.region, initial_states=initial,
                            rollouts=rollouts, safety_filter=safety_filter, opponent=settings.opponent)

    store = None if checkpoint_dir is None else _checkpoint(checkpoint_dir, scenario, safety_filter, settings)
    finished = None if store is None else store.load_certificate()
    if finished is not None and not keep_trials:
        return result(finished)
    trials = _roll_out(scenario, safety_filter, settings, executor=executor, store=store, progress=progress,
                       keep_trials=keep_trials)
    certificate = certify_trials(trials.counts, region=settings.region, confidence=settings.confidence,
                                 seed=settings.seed, horizon=settings.horizon, acceptance_rate=trials.acceptance_rate,
                                 wall_time_s=time.perf_counter() - start, scenario=scenario,
                                 safety_filter=safety_filter, opponent=settings.opponent)
    if store is not None:
        finished = store.load_certificate()
        if finished is not None:  # the run was restarted after its certificate was saved: keep that one
            certificate = finished
        else:
            store.save_certificate(certificate)
    return result(certificate, trials if keep_trials else None)


# ---- the arguments ------------------------------------------------------------------------------------------
def _settings(scenario, safety_filter, *, method, n_samples, confidence, seed, level, value, opponent,
              inference_score, opponent_model, horizon, shard_size, max_draws, retries, max_in_flight) -> _Settings:
    """verify's arguments checked (a ValueError names the bad one), the region and the opponent resolved."""
    from toolbox.conformal.regions import region_for

    method_name = _check_method(method)
    n_samples = check_positive_int(n_samples, "n_samples")
    confidence = check_open_unit(confidence, "confidence")
    seed = check_seed(seed)
    shard_size = check_positive_int(shard_size, "shard_size")
    horizon = scenario.horizon if horizon is None else check_positive_int(horizon, "horizon")
    retries = check_nonnegative_int(retries, "retries")
    window = None if max_in_flight is None else check_positive_int(max_in_flight, "max_in_flight")
    max_draws = None if max_draws is None else check_positive_int(max_draws, "max_draws")
    delta = _level(safety_filter, level)
    V = _value(safety_filter, value)
    pi_o, model = _opponent(scenario, safety_filter, opponent, opponent_model)
    h_L = None
    if method_name == "jist":
        h_L = inference_score if inference_score is not None else _scenario_attribute(
            scenario, "inference_score" if model == "typed" else "inference_score_free")
    return _Settings(n_samples=n_samples, confidence=confidence, seed=seed, shard_size=shard_size, horizon=horizon,
                     retries=retries, window=window, max_draws=max_draws,
                     region=region_for(method_name, V, delta, h_L), opponent=pi_o, opponent_model=model)


def _check_method(method: object) -> str:
    if not isinstance(method, str) or method.lower() not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    return method.lower()


def _level(safety_filter, level) -> float:
    """δ: the filter's own, or ``level`` if the filter has none (a different one is refused)."""
    from toolbox.identity import as_level

    own_level = getattr(safety_filter, "level", None)
    if level is None:
        return as_level(_filter_attribute(safety_filter, "level"), "safety_filter.level")
    delta = as_level(level, "level")
    if own_level is not None and not math.isclose(delta, as_level(own_level, "safety_filter.level"),
                                                  rel_tol=1e-12, abs_tol=1e-12):
        raise ValueError(f"level={delta!r} differs from the filter's own level {float(own_level)!r}: the "
                         f"certificate would not be about this filter; build the filter at that level "
                         f"(e.g. safety_filter.with_level({delta!r})) instead of passing level")
    return delta


def _value(safety_filter, value):
    """V: the filter's own, or ``value`` if the filter has none (one with another content hash is refused)."""
    from toolbox.identity import object_hash

    own_value = getattr(safety_filter, "value", None)
    if value is None:
        return _filter_attribute(safety_filter, "value")
    if own_value is not None and value is not own_value and object_hash(value) != object_hash(own_value):
        raise ValueError("value differs from the filter's own value network (content hashes differ): the "
                         "region would not be the filter's safe set; pass no value, or build the filter "
                         "with this one")
    return value


def _opponent(scenario, safety_filter, opponent, opponent_model) -> tuple[Any, str]:
    """(π_o, its opponent model): the given opponent (its model must match ``opponent_model``), or the model's."""
    from toolbox.rollout.opponents import check_opponent_model, free_adversary, opponent_model_of

    if opponent is None:
        model = "typed" if opponent_model is None else check_opponent_model(opponent_model)
        if model == "typed":
            return _scenario_attribute(scenario, "adversary"), model
        return free_adversary(scenario, safety_filter), model
    model = opponent_model_of(opponent)
    if opponent_model is not None and check_opponent_model(opponent_model) != model:
        raise ValueError(f"opponent_model={opponent_model!r} but the opponent declares {model!r}; wrap a free "
                         f"policy in toolbox.rollout.opponents.FreeOpponent")
    return opponent, model


def _filter_attribute(safety_filter: Any, name: str) -> Any:
    if not hasattr(safety_filter, name):
        raise ValueError(f"safety_filter {type(safety_filter).__name__} has no {name!r}; pass {name}= to verify")
    return getattr(safety_filter, name)


def _scenario_attribute(scenario: Any, name: str) -> Any:
    argument = {"adversary": "opponent"}.get(name, name)
    try:
        return getattr(scenario, name)
    except (AttributeError, FileNotFoundError) as error:
        detail = f": {error}" if isinstance(error, FileNotFoundError) else ""
        raise ValueError(f"{argument} is None and scenario {getattr(scenario, 'name', '?')!r} provides no "
                         f"{name}{detail}; pass {argument}= to verify") from error


def _checkpoint(directory, scenario, safety_filter, settings: _Settings) -> CheckpointStore:
    """The run's checkpoint, keyed by everything its certificate depends on (not the executor)."""
    from toolbox.conformal.checkpoint import CheckpointStore, fingerprint
    from toolbox.identity import describe

    region = settings.region
    return CheckpointStore(directory, {
        "what": "verify", "method": region.method, "level": float(region.level), "n": settings.n_samples,
        "confidence": settings.confidence, "seed": settings.seed, "horizon": settings.horizon,
        "shard_size": settings.shard_size, "max_draws": settings.max_draws,
        "scenario": str(getattr(scenario, "name", type(scenario).__name__)), "filter": describe(safety_filter),
        "opponent": describe(settings.opponent), "opponent_model": settings.opponent_model,
        "fingerprint": fingerprint(scenario, safety_filter, settings.opponent, getattr(region, "value"),
                                   getattr(region, "inference_score", None))},
        kind="verify")


# ---- the rollouts -------------------------------------------------------------------------------------------
class _Trials:
    """The shards' outcomes, gathered in order: the counts, and with ``keep_trials`` the states and arrays."""

    def __init__(self, keep_trials: bool, horizon: int) -> None:
        self.keep_trials, self.horizon = bool(keep_trials), int(horizon)
        self.counts = TrialCounts()
        self.acceptance_rate = math.nan
        self.n_drawn = 0
        self.states: list[np.ndarray] = []
        self.types: list[np.ndarray] = []
        self.parts: list[dict[str, np.ndarray]] = []

    def keep_states(self, shards: Iterator[tuple[int, np.ndarray, np.ndarray]]
                    ) -> Iterator[tuple[int, np.ndarray, np.ndarray]]:
        """The shards, passed through; their states are kept with ``keep_trials``."""
        for index, states, types in shards:
            if self.keep_trials:
                self.states.append(states)
                self.types.append(types)
            yield index, states, types

    def add(self, index: int, arrays: dict[str, np.ndarray]) -> None:
        """Count shard ``index``'s outcomes (a NaN safety score raises FloatingPointError)."""
        _check_shard_scores(index, arrays["safety_score"], self.counts.n_trials)
        self.counts += TrialCounts.of_arrays(arrays)
        if self.keep_trials:
            self.parts.append({name: arrays[name] for name in RESULT_FIELDS if name in arrays})

    def kept(self, scenario) -> tuple[InitialStates, RolloutResult]:
        """The initial states and the per-trial rollouts, in trial order."""
        import torch

        from toolbox.scenarios.base import InitialStates

        initial = InitialStates(
            states=torch.tensor(np.concatenate(self.states), dtype=scenario.dtype, device=scenario.device),
            true_types=torch.tensor(np.concatenate(self.types), dtype=torch.long, device=scenario.device),
            n_drawn=self.n_drawn)
        return initial, result_from_arrays(join_arrays(self.parts), torch.zeros(()), self.horizon)


def _roll_out(scenario, safety_filter, settings: _Settings, *, executor, store: Optional[CheckpointStore],
              progress: bool, keep_trials: bool) -> _Trials:
    """Draw the N states shard by shard and roll them out (on ``executor``), counting as the shards return."""
    from toolbox.conformal.sampler import StreamingSampler

    sampler = StreamingSampler(scenario, settings.region, settings.n_samples, settings.seed, settings.shard_size,
                               settings.max_draws)
    trials = _Trials(keep_trials, settings.horizon)
    with rollout_bar(progress, settings.n_samples) as bar:
        run_shards(scenario, safety_filter, settings.opponent, trials.keep_states(iter(sampler)),
                   horizon=settings.horizon, executor=executor, confine=False, on_part=trials.add, checkpoint=store,
                   retries=settings.retries, window=settings.window, bar=bar)
    sampler.warn_nan(stacklevel=4)  # the warning points at verify's caller
    trials.acceptance_rate, trials.n_drawn = sampler.acceptance_rate, sampler.n_drawn
    return trials


def _check_shard_scores(index: int, safety_score: np.ndarray, offset: int) -> None:
    nan = np.isnan(safety_score)
    if nan.any():
        trials = (np.flatnonzero(nan) + offset)[:5].tolist()
        raise FloatingPointError(
            f"{int(nan.sum())} of the {len(safety_score)} rollouts of shard {index} have a NaN safety score J "
            f"(first trials {trials}); a NaN is neither safe nor unsafe, so no certificate is issued. "
            f"Check the margin g and the policies")
