"""Conformal safety verification of a filter: DirectCP (paper Prop. 1) and JIST (Thm. 1, Algorithm 1).

`verify` samples N initial states i.i.d. from P_0 restricted to the method's region (Ω_δ or Ω_δ|h,
`toolbox.conformal.regions`), rolls the filtered closed loop out from each, counts the k unsafe
trials (J = min_t g(z_t) < 0, eq. 6) and returns a `Verification`: the `Certificate` with ε from (N, k, β),
the region, the initial states and the per-trial rollouts.

N is fixed in advance and every trial is counted: there is no early stopping, which would void
the binomial-tail guarantee.

Streaming: the initial states are drawn shard by shard, as the region sampler accepts them, and at most a
window of shards is in flight at once, so memory is bounded by the shard size, not by N. Only the initial
states and per-trial scalar outcomes are kept (the state plus 18 bytes per trial), or, with
``keep_trials=False``, only the counts.

Reproducibility: the states depend only on ``(seed, n)`` (see `sample_region`; the streaming sampler
draws the same states, in the same order); shard ``i`` is ``states[i·S:(i+1)·S]`` for the shard size S,
and shards are gathered in order. Every network is evaluated in canonical row blocks
(`toolbox.networks.BLOCK_ROWS`) and a one-row shard is padded to two rows (a one-row batch would take the
filters' one-state path, whose CasADi arithmetic rounds differently), so a trial's outcome does not depend
on the shard it ran in: the certificate and every per-trial array are bit-identical for any shard size,
number of workers and executor (no executor, a thread pool, a process pool, Ray); see
``tests/test_determinism.py``. Opponents must be deterministic functions of (z, θ*) for this to hold.

Faults: with ``checkpoint_dir``, every finished shard and the certificate are saved
(`toolbox.conformal.checkpoint`); a killed run restarted with the same arguments redoes no finished shard
and gives the identical certificate. A worker process that dies (a broken process pool, a crashed Ray
worker) is retried up to ``retries`` times (a broken pool is replaced by a new one of the same size);
after that `ShardFailedError` names the shards: no shard is ever silently lost.
"""

from __future__ import annotations

import collections
import hashlib
import math
import numbers
import os
import pickle
import threading
import time
import warnings
from concurrent.futures import Executor, Future, ProcessPoolExecutor, ThreadPoolExecutor
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable, Iterable, Iterator, Optional, Union

import numpy as np

from toolbox.checks import renamed_keyword
from toolbox.conformal.bounds import _check_open_unit
from toolbox.conformal.certificate import METHODS, Certificate, certify

if TYPE_CHECKING:
    import torch

    from toolbox.conformal.checkpoint import CheckpointStore
    from toolbox.conformal.regions import Region
    from toolbox.filters.protocol import SafetyFilter
    from toolbox.rollout.closed_loop import RolloutResult
    from toolbox.scenarios.base import InitialStates, InteractionScenario

# torch, the regions and the rollouts are imported inside the functions that use them: this module is
# imported by `toolbox.conformal` (and so by its pytest plugin), which must not need the layers below.

__all__ = ["RayExecutor", "RayFuture", "ShardFailedError", "Verification", "verify", "rollout_in_shards",
           "check_safety_scores"]

_DEFAULT_SHARD_SIZE = 2000
_DEFAULT_RETRIES = 2
FAULT_SHARD_ENV = "TOOLBOX_TEST_KILL_SHARD"
"""Test hook: a worker process (never the caller) that starts the shard with this index calls ``os._exit``."""
FAULT_ONCE_ENV = "TOOLBOX_TEST_KILL_ONCE"
"""Test hook: a marker file; when set, the worker dies only if it can create the file (so only once)."""


class ShardFailedError(RuntimeError):
    """Shards whose worker died more often than the retries allow; they were not computed, so no result is given."""


@dataclass(frozen=True, eq=False, repr=False)
class Verification:
    """The result of `verify`: the certificate and what it was computed on (paper Algorithm 1).

    Deploy it with ``toolbox.filters.VerifiedFilter.from_verification(verification, fallback_filter=...)``
    (Algorithm 2), which takes the region and the filter from here.

    For backwards compatibility a Verification also answers the attributes of its certificate
    (``verification.violation``, ``.coverage``, ``.to_json(...)``, …) with a DeprecationWarning, and unpacks
    as ``certificate, rollouts = verification`` (the old ``return_rollouts=True`` return value), also with a
    DeprecationWarning; use ``verification.certificate`` and ``verification.rollouts``.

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

    def __getattr__(self, name: str) -> Any:
        if name.startswith("_"):
            raise AttributeError(name)
        certificate = self.__dict__.get("certificate")
        if certificate is None or not hasattr(certificate, name):
            raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")
        warnings.warn(f"verify returns a Verification; use verification.certificate.{name} (the certificate's "
                      f"attributes on the Verification are deprecated)", DeprecationWarning, stacklevel=2)
        return getattr(certificate, name)

    def __iter__(self) -> Iterator[Any]:
        warnings.warn("unpacking verify's result as (certificate, rollouts) is deprecated; use "
                      "verification.certificate and verification.rollouts", DeprecationWarning, stacklevel=2)
        return iter((self.certificate, self.rollouts))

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


def verify(
    scenario: InteractionScenario,
    safety_filter: SafetyFilter,
    *,
    method: str,
    n_samples: Optional[int] = None,
    confidence: float,
    seed: int,
    level: Optional[float] = None,
    value: Optional[Callable[[torch.Tensor], torch.Tensor]] = None,
    opponent: Optional[Callable[[torch.Tensor, torch.Tensor], torch.Tensor]] = None,
    inference_score: Optional[Callable[[torch.Tensor], torch.Tensor]] = None,
    opponent_model: Optional[str] = None,
    horizon: Optional[int] = None,
    executor: Optional[Executor] = None,
    shard_size: int = _DEFAULT_SHARD_SIZE,
    max_draws: Optional[int] = None,
    progress: bool = True,
    keep_trials: bool = True,
    checkpoint_dir: Union[str, os.PathLike, None] = None,
    retries: int = _DEFAULT_RETRIES,
    max_in_flight: Optional[int] = None,
    **deprecated: Any,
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
        n_samples: N, the number of rollouts, fixed in advance (a positive integer). The old name ``n``
            still works and warns.
        confidence: β in (0, 1); the certificate holds with probability at least 1 − β.
        seed: non-negative integer seed of the initial-state sampler.
        level: δ of the region (a Python, numpy or 0-d torch number); defaults to ``safety_filter.level``,
            and must equal it when the filter has one.
        value: V defining the region; defaults to ``safety_filter.value``, and must be it (or have the same
            content hash) when the filter has one.
        opponent: π_o(z, θ*), deterministic; defaults to the model's opponent: ``scenario.adversary``
            (typed), or `toolbox.rollout.opponents.free_adversary` of the filter (free).
        opponent_model: ``"typed"`` or ``"free"`` (:mod:`toolbox.rollout.opponents`); defaults to the
            opponent's own (``"typed"`` when no opponent is given). Recorded in the certificate.
        inference_score: h_L (JIST only); defaults to ``scenario.inference_score`` (typed) or
            ``scenario.inference_score_free`` (free).
        horizon: T in steps; defaults to ``scenario.horizon``.
        executor: anything with ``submit(fn, *args)`` returning a future with ``result()`` (a
            `concurrent.futures.Executor`, `RayExecutor`, …); ``None`` runs the shards in this
            process. Except for a ThreadPoolExecutor, the scenario, filter and opponent are sent
            as one serialised payload (pickle, or cloudpickle when pickle cannot), deserialised
            once per worker.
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
        **deprecated: ``n`` (now ``n_samples``) and ``return_rollouts`` (the rollouts are always in the
            result with ``keep_trials``), accepted with a DeprecationWarning.

    Returns:
        The `Verification`: ``.certificate``, ``.region``, ``.initial_states``, ``.rollouts``.

    Raises:
        ValueError: a bad argument (the message names it): N ≤ 0, β outside (0, 1), an unknown
            method, JIST without an inference score, a filter without ``level`` or ``value``, a ``level``
            or ``value`` other than the filter's own, a non-positive shard size or horizon, a negative seed
            or retries, ``return_rollouts`` without ``keep_trials``.
        TypeError: the executor has no ``submit``, the payload cannot be serialised for it, or an unknown
            keyword argument.
        FloatingPointError: a rollout produced a NaN safety score (never silently counted).
        RegionSamplingError: the region is too rare under P_0 to reach N within ``max_draws``.
        ShardFailedError: a shard's worker died more than ``retries`` times.
    """
    import torch

    from toolbox.identity import as_level, object_hash
    from toolbox.conformal.regions import region_for
    from toolbox.scenarios.base import InitialStates

    start = time.perf_counter()
    n_samples = renamed_keyword("verify", deprecated, "n", "n_samples", n_samples)
    return_rollouts = deprecated.pop("return_rollouts", None)
    if return_rollouts is not None:
        warnings.warn("verify(return_rollouts=...) is deprecated: the rollouts are in the result "
                      "(verification.rollouts) whenever keep_trials=True", DeprecationWarning, stacklevel=2)
    if deprecated:
        raise TypeError(f"verify() got unexpected keyword arguments {sorted(deprecated)}")
    if n_samples is None:
        raise ValueError("n_samples (N, the number of rollouts) must be given")
    method_name = _check_method(method)
    N = _check_positive_int(n_samples, "n_samples")
    beta = _check_open_unit(confidence, "confidence")
    seed_value = _check_seed(seed)
    S = _check_positive_int(shard_size, "shard_size")
    T = scenario.horizon if horizon is None else _check_positive_int(horizon, "horizon")
    retry_count = _check_nonnegative_int(retries, "retries")
    window = None if max_in_flight is None else _check_positive_int(max_in_flight, "max_in_flight")
    if executor is not None and not callable(getattr(executor, "submit", None)):
        raise TypeError(f"executor must have a submit(fn, *args) method, got {type(executor).__name__}")
    if return_rollouts and not keep_trials:
        raise ValueError("return_rollouts=True needs keep_trials=True (the per-trial outcomes are not kept)")
    own_level = getattr(safety_filter, "level", None)
    if level is None:
        delta = as_level(_filter_attribute(safety_filter, "level"), "safety_filter.level")
    else:
        delta = as_level(level, "level")
        if own_level is not None and not _same_level(delta, as_level(own_level, "safety_filter.level")):
            raise ValueError(f"level={delta!r} differs from the filter's own level {float(own_level)!r}: the "
                             f"certificate would not be about this filter; build the filter at that level "
                             f"(e.g. safety_filter.with_level({delta!r})) instead of passing level")
    own_value = getattr(safety_filter, "value", None)
    if value is None:
        V = _filter_attribute(safety_filter, "value")
    else:
        V = value
        if own_value is not None and V is not own_value and object_hash(V) != object_hash(own_value):
            raise ValueError("value differs from the filter's own value network (content hashes differ): the "
                             "region would not be the filter's safe set; pass no value, or build the filter "
                             "with this one")
    from toolbox.rollout.opponents import check_opponent_model, free_adversary, opponent_model_of

    if opponent is None:
        model = "typed" if opponent_model is None else check_opponent_model(opponent_model)
        pi_o = _scenario_attribute(scenario, "adversary") if model == "typed" else free_adversary(scenario, safety_filter)
    else:
        pi_o = opponent
        model = opponent_model_of(opponent)
        if opponent_model is not None and check_opponent_model(opponent_model) != model:
            raise ValueError(f"opponent_model={opponent_model!r} but the opponent declares {model!r}; wrap a free "
                             f"policy in toolbox.rollout.opponents.FreeOpponent")
    h_L = None
    if method_name == "jist":
        if inference_score is not None:
            h_L = inference_score
        else:
            h_L = _scenario_attribute(scenario, "inference_score" if model == "typed" else "inference_score_free")
    region = region_for(method_name, V, delta, h_L)

    def result(certificate: Certificate, initial: Optional[InitialStates],
               rollouts: Optional[RolloutResult]) -> Verification:
        return Verification(certificate=certificate, region=region, initial_states=initial, rollouts=rollouts,
                            safety_filter=safety_filter, opponent=pi_o)

    store = None
    if checkpoint_dir is not None:
        from toolbox.conformal.checkpoint import CheckpointStore, fingerprint

        store = CheckpointStore(checkpoint_dir, {
            "what": "verify", "method": method_name, "level": float(region.level), "n": N, "confidence": beta,
            "seed": seed_value, "horizon": T, "shard_size": S, "max_draws": max_draws,
            "scenario": str(getattr(scenario, "name", type(scenario).__name__)), "filter": _describe(safety_filter),
            "opponent": _describe(pi_o), "opponent_model": model,
            "fingerprint": fingerprint(scenario, safety_filter, pi_o, V, h_L)},
            kind="verify")
        finished = store.load_certificate()
        if finished is not None and not keep_trials:
            return result(finished, None, None)

    sampler = _StreamingSampler(scenario, region, N, seed_value, S, max_draws)
    kept_states: list[np.ndarray] = []
    kept_types: list[np.ndarray] = []

    def shards() -> Iterator[tuple[int, np.ndarray, np.ndarray]]:
        for index, states, types in sampler:
            if keep_trials:
                kept_states.append(states)
                kept_types.append(types)
            yield index, states, types

    outcomes = _Outcomes(keep_trials, T)
    with _rollout_bar(progress, N) as bar:
        _run_shards(scenario, safety_filter, pi_o, shards(), horizon=T, executor=executor, confine=False,
                    on_part=outcomes.add, checkpoint=store, retries=retry_count, window=window, bar=bar)
    sampler.warn_nan()
    bound_thresholds = getattr(getattr(safety_filter, "bound", None), "thresholds", None)
    from toolbox.filters.online import batched_numerics

    backend, dtype = batched_numerics(scenario)  # shards are batches: the torch twins, whatever the filter's online flag
    certificate = certify(
        method_name, region.level, N, outcomes.n_unsafe, beta,  # ε = violation_bound(N, k, β)   (Prop. 1 / Thm. 1)
        seed=seed_value,
        horizon=T,
        acceptance_rate=sampler.acceptance_rate,
        n_inference_failures=outcomes.n_inference_failed,
        n_failures_with_inference_failure=outcomes.n_unsafe_and_inference_failed,
        n_solver_failures=outcomes.n_solver_failed,
        wall_time_s=time.perf_counter() - start,
        scenario=str(getattr(scenario, "name", type(scenario).__name__)),
        filter=_describe(safety_filter),
        opponent=_describe(pi_o),
        opponent_model=model,
        value_hash=object_hash(V),
        inference_score_hash=object_hash(h_L),
        opponent_hash=object_hash(pi_o),
        inference_threshold=0.0 if method_name == "jist" else None,  # Ω_δ|h = {V ≥ δ, h_L ≥ 0}
        bound_thresholds=tuple(bound_thresholds) if bound_thresholds is not None else (),
        backend=backend, dtype=dtype,
    )
    if store is not None:
        finished = store.load_certificate()
        if finished is not None:  # the run was restarted after its certificate was saved: keep that one
            certificate = finished
        else:
            store.save_certificate(certificate)
    if not keep_trials:
        return result(certificate, None, None)
    initial = InitialStates(
        states=torch.tensor(np.concatenate(kept_states), dtype=scenario.dtype, device=scenario.device),
        true_types=torch.tensor(np.concatenate(kept_types), dtype=torch.long, device=scenario.device),
        n_drawn=sampler.n_drawn)
    return result(certificate, initial, outcomes.result())


def _same_level(a: float, b: float) -> bool:
    return math.isclose(a, b, rel_tol=1e-12, abs_tol=1e-12)


# ---- streaming sampler ------------------------------------------------------------------------------
class _StreamingSampler:
    """`sample_region`'s states, shard by shard: iterating gives ``(index, states, true_types)`` numpy shards.

    The same proposal blocks, tested in the same order and stopped at the same block as `sample_region`,
    so the concatenated shards are exactly its N states, and the acceptance rate is the same number; only
    up to one shard plus one proposal block of states is held at a time.
    """

    def __init__(self, scenario, region, n: int, seed: int, shard_size: int, max_draws: Optional[int]) -> None:
        from toolbox.conformal.regions import _DEFAULT_MAX_DRAWS_PER_SAMPLE, _as_seed_sequence

        self.scenario, self.region, self.n, self.shard_size = scenario, region, n, shard_size
        self.root = _as_seed_sequence(seed)
        self.cap = _DEFAULT_MAX_DRAWS_PER_SAMPLE * n if max_draws is None else _check_positive_int(max_draws,
                                                                                                   "max_draws")
        self.n_accepted = self.n_drawn = self.n_nan = self.n_blocks = 0

    @property
    def acceptance_rate(self) -> float:
        return self.n_accepted / self.n_drawn

    def __iter__(self) -> Iterator[tuple[int, np.ndarray, np.ndarray]]:
        from toolbox.conformal.regions import (PROPOSAL_BLOCK_SIZE, RegionSamplingError, _too_rare_message,
                                               proposal_generator)

        states: list[np.ndarray] = []
        types: list[np.ndarray] = []
        buffered = emitted = index = 0
        while emitted < self.n:
            while buffered < min(self.shard_size, self.n - emitted):
                if self.n_accepted >= self.n:
                    break
                if self.n_drawn >= self.cap:
                    raise RegionSamplingError(_too_rare_message(self.region, self.n, self.n_accepted,
                                                                self.n_drawn, self.cap))
                block = self.scenario.sample_initial_states(PROPOSAL_BLOCK_SIZE,
                                                            proposal_generator(self.root, self.n_blocks))
                membership = self.region.classify(block.states)
                keep = membership.inside
                self.n_nan += membership.n_nan
                take = min(int(keep.sum()), self.n - (emitted + buffered))
                states.append(block.states[keep][:take].detach().cpu().numpy().copy())
                types.append(block.true_types[keep][:take].detach().cpu().numpy().copy())
                buffered += take
                self.n_accepted += int(keep.sum())
                self.n_drawn += len(block)
                self.n_blocks += 1
            size = min(self.shard_size, self.n - emitted)
            all_states, all_types = np.concatenate(states), np.concatenate(types)
            yield index, all_states[:size].copy(), all_types[:size].copy()
            states, types = [all_states[size:]], [all_types[size:]]
            buffered -= size
            emitted += size
            index += 1

    def warn_nan(self) -> None:
        if self.n_nan:
            warnings.warn(f"{self.n_nan} of {self.n_drawn} proposals were rejected from {self.region.describe()} "
                          f"because V or h_L was NaN", RuntimeWarning, stacklevel=3)


class _Outcomes:
    """The shards' outcomes, gathered in order: per-trial arrays (``keep_trials``) or only the counts."""

    def __init__(self, keep_trials: bool, horizon: int) -> None:
        self.keep_trials = bool(keep_trials)
        self.horizon = int(horizon)
        self.parts: list[dict[str, np.ndarray]] = []
        self.n_trials = self.n_unsafe = self.n_inference_failed = 0
        self.n_unsafe_and_inference_failed = self.n_solver_failed = 0

    def add(self, index: int, arrays: dict[str, np.ndarray]) -> None:
        _check_shard_scores(index, arrays["safety_score"], self.n_trials)
        unsafe = arrays["safety_score"] < 0
        inference_failed = arrays["inference_failed"]
        self.n_trials += len(unsafe)
        self.n_unsafe += int(unsafe.sum())
        self.n_inference_failed += int(inference_failed.sum())
        self.n_unsafe_and_inference_failed += int((unsafe & inference_failed).sum())
        self.n_solver_failed += int((arrays["solver_failures"] > 0).sum())
        if self.keep_trials:
            self.parts.append({name: arrays[name] for name in _RESULT_FIELDS if name in arrays})

    def result(self) -> RolloutResult:
        import torch

        return _result_from_arrays(_join_arrays(self.parts), torch.zeros(()), self.horizon)


def _check_shard_scores(index: int, safety_score: np.ndarray, offset: int) -> None:
    nan = np.isnan(safety_score)
    if nan.any():
        trials = (np.flatnonzero(nan) + offset)[:5].tolist()
        raise FloatingPointError(
            f"{int(nan.sum())} of the {len(safety_score)} rollouts of shard {index} have a NaN safety score J "
            f"(first trials {trials}); a NaN is neither safe nor unsafe, so no certificate is issued. "
            f"Check the margin g and the policies")


# ---- sharded rollouts -------------------------------------------------------------------------------
def rollout_in_shards(scenario, safety_filter, opponent, initial: InitialStates, *, horizon: int, shard_size: int,
                      executor=None, progress: bool = True, confine_to_inferred_bound: bool = False,
                      checkpoint: Optional[CheckpointStore] = None, retries: int = _DEFAULT_RETRIES,
                      max_in_flight: Optional[int] = None) -> RolloutResult:
    """`rollout` over fixed-size shards of ``initial``, in this process or on ``executor``, in order.

    Shard i is ``initial[i·S:(i+1)·S]`` whatever the executor, and every trial's outcome is bit-identical
    whatever S, the executor and the number of workers (module docstring).

    Args:
        scenario: as for `verify`.
        safety_filter: as for `verify`.
        opponent: as for `verify`.
        initial: the initial states and true types.
        horizon: T.
        shard_size: S.
        executor: as for `verify`.
        progress: show a bar of rollouts (with rollouts per second).
        confine_to_inferred_bound: passed to `rollout`.
        checkpoint: save each finished shard there and reuse the ones already saved.
        retries: resubmissions of a shard whose worker died.
        max_in_flight: as for `verify`.
    """
    S = _check_positive_int(shard_size, "shard_size")
    shards = ((j, *_shard_arrays(initial, i, min(i + S, len(initial))))
              for j, i in enumerate(range(0, len(initial), S)))
    parts: list[dict[str, np.ndarray]] = []  # NaN safety scores are the caller's check (check_safety_scores)
    with _rollout_bar(progress, len(initial)) as bar:
        _run_shards(scenario, safety_filter, opponent, shards, horizon=horizon, executor=executor,
                    confine=bool(confine_to_inferred_bound), on_part=lambda index, arrays: parts.append(arrays),
                    checkpoint=checkpoint, retries=_check_nonnegative_int(retries, "retries"),
                    window=max_in_flight, bar=bar)
    return _result_from_arrays(_join_arrays(parts), initial.states, horizon)


def _rollout_bar(progress: bool, total: int):
    from tqdm.auto import tqdm

    return tqdm(total=total, desc="rollouts", unit="rollout", unit_scale=True, disable=not progress,
                smoothing=0.1, bar_format="{l_bar}{bar}| {n_fmt}/{total_fmt} [{elapsed}<{remaining}, {rate_fmt}]")


def _run_shards(scenario, safety_filter, opponent, shards: Iterable[tuple[int, np.ndarray, np.ndarray]], *,
                horizon: int, executor, confine: bool, on_part: Callable[[int, dict], None],
                checkpoint: Optional[CheckpointStore], retries: int, window: Optional[int], bar) -> None:
    """Roll out ``shards`` (lazily, in order) and call ``on_part(index, arrays)`` for each, in order.

    Finished shards found in ``checkpoint`` are read instead of rolled out; new ones are saved there. On an
    executor, at most ``window`` shards are in flight; a shard whose worker died is resubmitted (a broken
    process pool is replaced by a new one of the same size) up to ``retries`` times, then `ShardFailedError`.
    """
    def finish(index: int, arrays: dict, computed: bool) -> None:
        if computed and checkpoint is not None:
            checkpoint.save_shard(index, arrays)
        on_part(index, arrays)

    if executor is None:
        for index, states, types in shards:
            if checkpoint is not None and checkpoint.has_shard(index):
                arrays = checkpoint.load_shard(index)
                bar.update(len(arrays["safety_score"]))
                finish(index, arrays, computed=False)
                continue
            step = (lambda _, rows=len(states): bar.update(rows / horizon))
            finish(index, _rollout_shard(scenario, safety_filter, opponent, states, types, horizon, confine, step),
                   computed=True)
        return

    threads = isinstance(executor, ThreadPoolExecutor)
    payload = None if threads else _Payload.of(scenario, safety_filter, opponent, executor)
    limit = window or max(4, 2 * _workers(executor))
    current, owned = executor, None

    def submit(index: int, states: np.ndarray, types: np.ndarray):
        try:
            if threads:
                return current.submit(_rollout_shard, scenario, safety_filter, opponent, states, types, horizon,
                                      confine)
            return current.submit(_rollout_shard_from_payload, payload, index, states, types, horizon, confine)
        except Exception as error:  # noqa: BLE001 (only a broken pool is turned into a failed future)
            if not _is_broken_pool(error):
                raise
            # a worker died before this shard was handed over: the shard fails like the ones inside the
            # pool, and the loop below resubmits it to a fresh pool (or reports it)
            failed: Future = Future()
            failed.set_exception(error)
            return failed

    pending: collections.deque = collections.deque()  # [index, states, types, future | arrays, deaths]
    iterator = iter(shards)

    def fill() -> None:
        while len(pending) < limit:
            item = next(iterator, None)
            if item is None:
                return
            index, states, types = item
            if checkpoint is not None and checkpoint.has_shard(index):
                pending.append([index, None, None, checkpoint.load_shard(index), 0])
            else:
                pending.append([index, states, types, submit(index, states, types), 0])

    try:
        fill()
        while pending:
            entry = pending[0]
            index, states, types, job, _ = entry
            if isinstance(job, dict):  # read from the checkpoint
                pending.popleft()
                bar.update(len(job["safety_score"]))
                finish(index, job, computed=False)
                fill()
                continue
            try:
                arrays = job.result()
            except Exception as error:  # noqa: BLE001 (only a worker death is retried; the rest re-raises)
                if not _is_worker_death(error):
                    raise
                broken_pool = _is_broken_pool(error)
                # a broken pool runs nothing more: every shard in it that has not returned is resubmitted
                failed = [e for e in pending if not isinstance(e[3], dict)
                          and (e is entry or (broken_pool and not _returned(e[3])))]
                for e in failed:
                    e[4] += 1
                lost = [e[0] for e in failed if e[4] > retries]
                if lost:
                    raise ShardFailedError(
                        f"shards {lost} were not computed: their worker process died {retries + 1} times "
                        f"(last error: {type(error).__name__}: {error}); no certificate is issued") from error
                warnings.warn(f"a worker died running shard {index} ({type(error).__name__}); resubmitting "
                              f"{len(failed)} shard(s) (retry {max(e[4] for e in failed)} of {retries})",
                              RuntimeWarning, stacklevel=2)
                if broken_pool:
                    if owned is not None:
                        owned.shutdown(wait=False, cancel_futures=True)
                    current = owned = _fresh_pool(current, error)
                for e in failed:
                    e[3] = submit(e[0], e[1], e[2])
                continue
            pending.popleft()
            bar.update(len(arrays["safety_score"]))
            finish(index, arrays, computed=True)
            fill()
    finally:
        if owned is not None:
            owned.shutdown(wait=True, cancel_futures=True)


def _is_broken_pool(error: BaseException) -> bool:
    from concurrent.futures.process import BrokenProcessPool

    return isinstance(error, BrokenProcessPool)


_RAY_WORKER_DEATHS = frozenset({"WorkerCrashedError", "NodeDiedError", "ActorDiedError", "LocalRayletDiedError",
                                "OwnerDiedError", "ObjectLostError", "ObjectReconstructionFailedError"})


def _is_worker_death(error: BaseException) -> bool:
    """A worker process died (a broken process pool or a crashed Ray worker), as opposed to an error in the shard."""
    if _is_broken_pool(error):
        return True
    return any(cls.__name__ in _RAY_WORKER_DEATHS and cls.__module__.startswith("ray")
               for cls in type(error).__mro__)


def _returned(future) -> bool:
    """The future finished with a result (not an exception)."""
    return future.done() and future.exception() is None


def _pool_arguments(executor) -> Optional[tuple]:
    """(workers, mp_context, initializer, initargs) of a ``ProcessPoolExecutor``, as the standard library records
    them, or None for any other executor (or a Python that does not record them). The one place that reads
    that record: the standard library keeps it only as private attributes."""
    if not isinstance(executor, ProcessPoolExecutor):
        return None
    workers = getattr(executor, "_max_workers", None)
    if not (isinstance(workers, int) and workers > 0):
        return None
    return (workers, getattr(executor, "_mp_context", None), getattr(executor, "_initializer", None),
            tuple(getattr(executor, "_initargs", ())))


def _workers(executor) -> int:
    """The workers of a process or thread pool (2 if unknown): only the number of shards in flight depends on it."""
    workers = getattr(executor, "_max_workers", None) if isinstance(executor, (ProcessPoolExecutor,
                                                                               ThreadPoolExecutor)) else None
    return workers if isinstance(workers, int) and workers > 0 else 2


def _fresh_pool(pool, error: BaseException) -> ProcessPoolExecutor:
    """A new ProcessPoolExecutor like the broken ``pool`` (same size, start method and initializer)."""
    arguments = _pool_arguments(pool)
    if arguments is None:
        raise ShardFailedError(f"the process pool broke ({error}) and cannot be rebuilt: {type(pool).__name__} is not "
                               f"a ProcessPoolExecutor whose arguments are known; pass a fresh executor") from error
    workers, context, initializer, initargs = arguments
    return ProcessPoolExecutor(workers, mp_context=context, initializer=initializer, initargs=initargs)


def _shard_arrays(initial: InitialStates, start: int, stop: int) -> tuple[np.ndarray, np.ndarray]:
    """A shard as numpy arrays (exact copies), so any executor can ship it without torch's shared memory."""
    return (initial.states[start:stop].detach().cpu().numpy().copy(),
            initial.true_types[start:stop].detach().cpu().numpy().copy())


_RESULT_FIELDS = ("safety_score", "completed", "inference_failed", "interventions", "solver_failures", "nan_values",
                  "empty_bounds", "completion_step", "progress")  # progress: absent if the scenario has none


def _rollout_shard(scenario, safety_filter, opponent, states: np.ndarray, true_types: np.ndarray, horizon: int,
                   confine: bool = False, progress: Optional[Callable[[int], None]] = None) -> dict[str, np.ndarray]:
    """Roll out one shard; the per-trial results as numpy arrays (picklable, exact).

    A one-row shard is rolled out beside a copy of itself: a one-row batch would take the filters' one-state
    path (CasADi features, an unblocked MLP), which rounds differently from the batched path.
    """
    import torch

    from toolbox.rollout.closed_loop import rollout
    from toolbox.scenarios.base import InitialStates

    rows = len(states)
    if rows == 1:
        states, true_types = np.concatenate([states, states]), np.concatenate([true_types, true_types])
    initial = InitialStates(
        states=torch.tensor(states, dtype=scenario.dtype, device=scenario.device),  # copies: Ray's arrays are read-only
        true_types=torch.tensor(true_types, dtype=torch.long, device=scenario.device),
        n_drawn=len(states),
    )
    result = rollout(scenario, safety_filter, opponent, initial, horizon=horizon, progress=progress,
                     confine_to_inferred_bound=confine)
    return {name: value.detach().cpu().numpy()[:rows] for name in _RESULT_FIELDS
            if (value := getattr(result, name)) is not None}


def _result_from_arrays(arrays: dict[str, np.ndarray], like: torch.Tensor, horizon: int) -> RolloutResult:
    import torch

    from toolbox.rollout.closed_loop import RolloutResult

    return RolloutResult(**{name: torch.tensor(arrays[name], device=like.device) for name in _RESULT_FIELDS
                            if name in arrays}, horizon=horizon)


def _join_arrays(parts: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """The shards' arrays concatenated per field (a field only some shards have is dropped)."""
    names = [n for n in _RESULT_FIELDS if parts and all(n in p for p in parts)]
    return {n: np.concatenate([p[n] for p in parts]) for n in names}


def check_safety_scores(rollouts: RolloutResult) -> None:
    """Raise FloatingPointError if any safety score J is NaN (never counted as safe or unsafe)."""
    import torch

    nan = torch.isnan(rollouts.safety_score)
    if bool(nan.any()):
        trials = nan.nonzero()[:, 0]
        raise FloatingPointError(
            f"{int(nan.sum())} of {len(rollouts)} rollouts have a NaN safety score J (first trials "
            f"{trials[:5].tolist()}); a NaN is neither safe nor unsafe, so no certificate is issued. "
            f"Check the margin g and the policies")


@dataclass(frozen=True)
class _Payload:
    """The scenario, filter and opponent, serialised once for executors that run in other processes."""

    data: bytes
    digest: str

    @classmethod
    def of(cls, scenario, safety_filter, opponent, executor) -> "_Payload":
        objects = (scenario, safety_filter, opponent)
        try:
            data = pickle.dumps(objects, protocol=pickle.HIGHEST_PROTOCOL)
        except Exception as pickle_error:  # noqa: BLE001 (any pickling failure: try cloudpickle)
            try:
                import cloudpickle
            except ImportError:
                raise TypeError(
                    f"executor {type(executor).__name__} runs shards in other processes, but the scenario, "
                    f"filter or opponent cannot be pickled ({pickle_error}); install cloudpickle, use a "
                    f"ThreadPoolExecutor, or executor=None") from pickle_error
            try:
                data = cloudpickle.dumps(objects, protocol=pickle.HIGHEST_PROTOCOL)
            except Exception as error:  # noqa: BLE001
                raise TypeError(
                    f"executor {type(executor).__name__} runs shards in other processes, but the scenario, "
                    f"filter or opponent cannot be serialised by pickle ({pickle_error}) or cloudpickle "
                    f"({error}); use a ThreadPoolExecutor or executor=None") from error
        return cls(data=data, digest=hashlib.sha256(data).hexdigest())


_WORKER_OBJECTS: dict[str, tuple] = {}  # per worker process: payload digest → (scenario, filter, opponent)
_WORKER_LOCK = threading.Lock()
_WORKER_CACHE_SIZE = 4


def _rollout_shard_from_payload(payload: _Payload, index: int, states: np.ndarray, true_types: np.ndarray,
                                horizon: int, confine: bool = False) -> dict[str, np.ndarray]:
    _inject_fault(index)
    with _WORKER_LOCK:
        objects = _WORKER_OBJECTS.get(payload.digest)
        if objects is None:
            objects = pickle.loads(payload.data)  # cloudpickle output loads with plain pickle
            if len(_WORKER_OBJECTS) >= _WORKER_CACHE_SIZE:
                _WORKER_OBJECTS.pop(next(iter(_WORKER_OBJECTS)))
            _WORKER_OBJECTS[payload.digest] = objects
    scenario, safety_filter, opponent = objects
    return _rollout_shard(scenario, safety_filter, opponent, states, true_types, horizon, confine)


def _inject_fault(index: int) -> None:
    """The test hook `FAULT_SHARD_ENV`: kill this worker process at the start of that shard (once, with a marker)."""
    target = os.environ.get(FAULT_SHARD_ENV)
    if target is None or int(target) != index:
        return
    marker = os.environ.get(FAULT_ONCE_ENV)
    if marker:
        try:
            os.close(os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY))
        except FileExistsError:
            return
    os._exit(70)


# ---- Ray ----------------------------------------------------------------------------------------------
class RayFuture:
    """A Ray object reference with the `concurrent.futures.Future` methods `verify` uses."""

    def __init__(self, reference: Any) -> None:
        self._reference = reference

    def result(self, timeout: Optional[float] = None) -> Any:
        """The task's return value (blocks; re-raises the task's exception)."""
        import ray

        return ray.get(self._reference, timeout=timeout)

    def done(self) -> bool:
        """Whether the task has finished."""
        import ray

        ready, _ = ray.wait([self._reference], timeout=0)
        return bool(ready)


class RayExecutor:
    """Runs `verify`'s shards as Ray tasks: ``verify(..., executor=RayExecutor(num_cpus=2))``.

    Ray is an optional extra (``pip install toolbox[ray]``); it is imported only here.

    Args:
        num_cpus: CPUs of the local cluster started when Ray is not initialised yet.
        address: address of an existing cluster to connect to instead (e.g. ``"auto"``).
        num_cpus_per_task: CPUs Ray reserves for each shard.
        max_retries: Ray's own resubmissions of a task whose worker died (default 0: `verify`'s ``retries``
            resubmits the shard, so the bound is the same for every executor).
        init_options: further keyword arguments of ``ray.init``.

    Raises:
        ImportError: if Ray is not installed.
    """

    def __init__(self, *, num_cpus: Optional[int] = None, address: Optional[str] = None,
                 num_cpus_per_task: float = 1, max_retries: int = 0, **init_options: Any) -> None:
        ray = _import_ray()
        self._started_ray = False
        if not ray.is_initialized():
            if num_cpus is not None:
                init_options["num_cpus"] = num_cpus
            if address is not None:
                init_options["address"] = address
            ray.init(**init_options)
            self._started_ray = True
        self._task = ray.remote(num_cpus=num_cpus_per_task, max_retries=max_retries)(_call)

    def submit(self, fn: Callable, *args: Any, **kwargs: Any) -> RayFuture:
        """Run ``fn(*args, **kwargs)`` as a Ray task."""
        return RayFuture(self._task.remote(fn, *args, **kwargs))

    def shutdown(self, wait: bool = True) -> None:
        """Shut Ray down if this executor started it."""
        if self._started_ray:
            import ray

            ray.shutdown()
            self._started_ray = False

    def __enter__(self) -> "RayExecutor":
        return self

    def __exit__(self, *exc_info: Any) -> None:
        self.shutdown()


def _call(fn: Callable, *args: Any, **kwargs: Any) -> Any:
    return fn(*args, **kwargs)


def _import_ray():
    try:
        import ray
    except ImportError as error:
        raise ImportError("RayExecutor needs Ray: pip install 'toolbox[ray]' (or pip install 'ray[default]')"
                          ) from error
    return ray


# ---- checks -----------------------------------------------------------------------------------------
def _check_method(method: object) -> str:
    if not isinstance(method, str) or method.lower() not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    return method.lower()


def _check_positive_int(value: object, name: str) -> int:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Integral) or value <= 0:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")
    return int(value)


def _check_nonnegative_int(value: object, name: str) -> int:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Integral) or value < 0:
        raise ValueError(f"{name} must be a non-negative integer, got {value!r}")
    return int(value)


def _check_seed(seed: object) -> int:
    if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, numbers.Integral) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    return int(seed)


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


def _describe(thing: Any) -> str:
    from toolbox.identity import describe

    return describe(thing)
