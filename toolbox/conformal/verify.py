"""Conformal safety verification of a filter: DirectCP (paper Prop. 1) and JIST (Thm. 1, Algorithm 1).

`verify` samples N initial states i.i.d. from P_0 restricted to the method's region (Ω_δ or Ω_δ|h,
`toolbox.conformal.regions`), rolls the filtered closed loop out from each, counts the k unsafe
trials (J = min_t g(z_t) < 0, eq. 6) and returns the `Certificate` with ε from (N, k, β).

N is fixed in advance and every trial is counted: there is no early stopping, which would void
the binomial-tail guarantee.

Reproducibility: the states depend only on ``(seed, n)`` (see `sample_region`); shard ``i`` is
``states[i·S:(i+1)·S]`` for the shard size S, and shards are submitted and gathered in order. So
for a given S the certificate is bit-identical with no executor, a thread pool, a process pool or
Ray, for any number of workers. Across different S it is bit-identical whenever the batched
numerics are row-wise exact (closed-form V, CasADi-lowered dynamics); a torch matrix product may
round a row differently at another batch size, so with network values keep S fixed to compare.
Opponents must be deterministic functions of (z, θ*) for this to hold.
"""

from __future__ import annotations

import hashlib
import numbers
import pickle
import threading
import time
from concurrent.futures import Executor, ThreadPoolExecutor
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable, Optional, Union

import numpy as np

from toolbox.conformal.bounds import _check_open_unit
from toolbox.conformal.certificate import METHODS, Certificate, certify

if TYPE_CHECKING:
    import torch

    from toolbox.filters.protocol import SafetyFilter
    from toolbox.rollout.closed_loop import RolloutResult
    from toolbox.scenarios.base import InitialStates, InteractionScenario

# torch, the regions and the rollouts are imported inside the functions that use them: this module is
# imported by `toolbox.conformal` (and so by its pytest plugin), which must not need the layers below.

__all__ = ["RayExecutor", "RayFuture", "verify", "rollout_in_shards", "check_safety_scores"]

_DEFAULT_SHARD_SIZE = 2000


def verify(
    scenario: InteractionScenario,
    safety_filter: SafetyFilter,
    *,
    method: str,
    n: int,
    confidence: float,
    seed: int,
    level: Optional[float] = None,
    value: Optional[Callable[[torch.Tensor], torch.Tensor]] = None,
    opponent: Optional[Callable[[torch.Tensor, torch.Tensor], torch.Tensor]] = None,
    inference_score: Optional[Callable[[torch.Tensor], torch.Tensor]] = None,
    horizon: Optional[int] = None,
    executor: Optional[Executor] = None,
    shard_size: int = _DEFAULT_SHARD_SIZE,
    max_draws: Optional[int] = None,
    progress: bool = True,
    return_rollouts: bool = False,
) -> Union[Certificate, tuple[Certificate, RolloutResult]]:
    """Certify a safety filter: P(unsafe) ≤ ε from z_0 in the method's region, with probability ≥ 1 − β.

    Steps: (1) N initial states i.i.d. from P_0 restricted to Ω_δ = {V ≥ δ} (DirectCP) or
    Ω_δ|h = {V ≥ δ, h_L ≥ 0} (JIST); (2) N closed-loop rollouts of the filtered task policy
    against the opponent over T steps, in shards; (3) k = #{J < 0}; (4) ε = violation_bound(N, k, β).

    Args:
        scenario: the system, P_0, the margin g and the task policy.
        safety_filter: φ, a `toolbox.filters.SafetyFilter`.
        method: ``"directcp"`` (Prop. 1) or ``"jist"`` (Thm. 1), case-insensitive.
        n: N, the number of rollouts, fixed in advance (a positive integer).
        confidence: β in (0, 1); the certificate holds with probability at least 1 − β.
        seed: non-negative integer seed of the initial-state sampler.
        level: δ of the region; defaults to ``safety_filter.level``.
        value: V defining the region; defaults to ``safety_filter.value``.
        opponent: π_o(z, θ*), deterministic; defaults to ``scenario.adversary``.
        inference_score: h_L (JIST only); defaults to ``scenario.inference_score``.
        horizon: T in steps; defaults to ``scenario.horizon``.
        executor: anything with ``submit(fn, *args)`` returning a future with ``result()`` (a
            `concurrent.futures.Executor`, `RayExecutor`, …); ``None`` runs the shards in this
            process. Except for a ThreadPoolExecutor, the scenario, filter and opponent are sent
            as one serialised payload (pickle, or cloudpickle when pickle cannot), deserialised
            once per worker.
        shard_size: S, rollouts per shard (a positive integer).
        max_draws: cap on P_0 draws of the region sampler; defaults to 200 × N.
        progress: show tqdm bars (region sampling, then steps or shards).
        return_rollouts: also return the per-trial `RolloutResult` (trajectories not recorded).

    Returns:
        The `Certificate`, or ``(certificate, rollouts)`` with ``return_rollouts=True``.

    Raises:
        ValueError: a bad argument (the message names it): N ≤ 0, β outside (0, 1), an unknown
            method, JIST without an inference score, a filter without ``level`` or ``value``, a
            non-positive shard size or horizon, a negative seed.
        TypeError: the executor has no ``submit``, or the payload cannot be serialised for it.
        FloatingPointError: a rollout produced a NaN safety score (never silently counted).
        RegionSamplingError: the region is too rare under P_0 to reach N within ``max_draws``.
    """
    from toolbox.conformal.regions import region_for, sample_region

    start = time.perf_counter()
    method_name = _check_method(method)
    N = _check_positive_int(n, "n")
    beta = _check_open_unit(confidence, "confidence")
    seed_value = _check_seed(seed)
    S = _check_positive_int(shard_size, "shard_size")
    T = scenario.horizon if horizon is None else _check_positive_int(horizon, "horizon")
    if executor is not None and not callable(getattr(executor, "submit", None)):
        raise TypeError(f"executor must have a submit(fn, *args) method, got {type(executor).__name__}")
    delta = _filter_attribute(safety_filter, "level") if level is None else level
    V = _filter_attribute(safety_filter, "value") if value is None else value
    h_L = None
    if method_name == "jist":
        h_L = _scenario_attribute(scenario, "inference_score") if inference_score is None else inference_score
    pi_o = _scenario_attribute(scenario, "adversary") if opponent is None else opponent
    region = region_for(method_name, V, delta, h_L)

    sample = sample_region(scenario, region, N, seed_value, max_draws=max_draws, progress=progress)
    rollouts = rollout_in_shards(scenario, safety_filter, pi_o, sample.initial, horizon=T, shard_size=S,
                                 executor=executor, progress=progress)
    check_safety_scores(rollouts)

    unsafe = rollouts.unsafe
    inference_failed = rollouts.inference_failed
    certificate = certify(
        method_name, region.level, N, int(unsafe.sum()), beta,  # ε = violation_bound(N, k, β)   (Prop. 1 / Thm. 1)
        seed=seed_value,
        horizon=T,
        acceptance_rate=sample.acceptance_rate,
        n_inference_failures=int(inference_failed.sum()),
        n_failures_with_inference_failure=int((unsafe & inference_failed).sum()),
        n_solver_failures=int((rollouts.solver_failures > 0).sum()),
        wall_time_s=time.perf_counter() - start,
        scenario=str(getattr(scenario, "name", type(scenario).__name__)),
        filter=_describe(safety_filter),
        opponent=_describe(pi_o),
    )
    return (certificate, rollouts) if return_rollouts else certificate


# ---- sharded rollouts -------------------------------------------------------------------------------
def rollout_in_shards(scenario, safety_filter, opponent, initial: InitialStates, *, horizon: int, shard_size: int,
                      executor=None, progress: bool = True, confine_to_inferred_bound: bool = False
                      ) -> RolloutResult:
    """`rollout` over fixed-size shards of ``initial``, in this process or on ``executor``, in order.

    Shard i is ``initial[i·S:(i+1)·S]`` whatever the executor, so results are identical for any number of
    workers. ``confine_to_inferred_bound`` is passed to `rollout`.
    """
    from toolbox.rollout.closed_loop import RolloutResult

    confine = bool(confine_to_inferred_bound)
    bounds = [(i, min(i + shard_size, len(initial))) for i in range(0, len(initial), shard_size)]
    shards = [_shard_arrays(initial, a, b) for a, b in bounds]
    like = initial.states
    if executor is None:
        from tqdm.auto import tqdm

        with tqdm(total=len(shards) * horizon, desc="rollouts", unit="step", disable=not progress) as bar:
            parts = [_rollout_shard(scenario, safety_filter, opponent, states, types, horizon, confine, bar.update)
                     for states, types in shards]
        return RolloutResult.concatenate([_result_from_arrays(p, like) for p in parts])

    if isinstance(executor, ThreadPoolExecutor):
        futures = [executor.submit(_rollout_shard, scenario, safety_filter, opponent, states, types, horizon, confine)
                   for states, types in shards]
    else:
        payload = _Payload.of(scenario, safety_filter, opponent, executor)
        futures = [executor.submit(_rollout_shard_from_payload, payload, states, types, horizon, confine)
                   for states, types in shards]
    from tqdm.auto import tqdm

    parts = []
    with tqdm(total=len(futures), desc="rollout shards", unit="shard", disable=not progress) as bar:
        for future in futures:  # gathered in submission order
            parts.append(future.result())
            bar.update(1)
    return RolloutResult.concatenate([_result_from_arrays(p, like) for p in parts])


def _shard_arrays(initial: InitialStates, start: int, stop: int) -> tuple[np.ndarray, np.ndarray]:
    """A shard as numpy arrays (exact copies), so any executor can ship it without torch's shared memory."""
    return (initial.states[start:stop].detach().cpu().numpy().copy(),
            initial.true_types[start:stop].detach().cpu().numpy().copy())


_RESULT_FIELDS = ("safety_score", "completed", "inference_failed", "interventions", "solver_failures", "nan_values",
                  "empty_bounds")


def _rollout_shard(scenario, safety_filter, opponent, states: np.ndarray, true_types: np.ndarray, horizon: int,
                   confine: bool = False, progress: Optional[Callable[[int], None]] = None) -> dict[str, np.ndarray]:
    """Roll out one shard; the per-trial results as numpy arrays (picklable, exact)."""
    import torch

    from toolbox.rollout.closed_loop import rollout
    from toolbox.scenarios.base import InitialStates

    initial = InitialStates(
        states=torch.tensor(states, dtype=scenario.dtype, device=scenario.device),  # copies: Ray's arrays are read-only
        true_types=torch.tensor(true_types, dtype=torch.long, device=scenario.device),
        n_drawn=len(states),
    )
    result = rollout(scenario, safety_filter, opponent, initial, horizon=horizon, progress=progress,
                     confine_to_inferred_bound=confine)
    return {name: getattr(result, name).detach().cpu().numpy() for name in _RESULT_FIELDS}


def _result_from_arrays(arrays: dict[str, np.ndarray], like: torch.Tensor) -> RolloutResult:
    import torch

    from toolbox.rollout.closed_loop import RolloutResult

    return RolloutResult(**{name: torch.tensor(arrays[name], device=like.device) for name in _RESULT_FIELDS})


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


def _rollout_shard_from_payload(payload: _Payload, states: np.ndarray, true_types: np.ndarray,
                                horizon: int, confine: bool = False) -> dict[str, np.ndarray]:
    with _WORKER_LOCK:
        objects = _WORKER_OBJECTS.get(payload.digest)
        if objects is None:
            objects = pickle.loads(payload.data)  # cloudpickle output loads with plain pickle
            if len(_WORKER_OBJECTS) >= _WORKER_CACHE_SIZE:
                _WORKER_OBJECTS.pop(next(iter(_WORKER_OBJECTS)))
            _WORKER_OBJECTS[payload.digest] = objects
    scenario, safety_filter, opponent = objects
    return _rollout_shard(scenario, safety_filter, opponent, states, true_types, horizon, confine)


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
        init_options: further keyword arguments of ``ray.init``.

    Raises:
        ImportError: if Ray is not installed.
    """

    def __init__(self, *, num_cpus: Optional[int] = None, address: Optional[str] = None,
                 num_cpus_per_task: float = 1, **init_options: Any) -> None:
        ray = _import_ray()
        self._started_ray = False
        if not ray.is_initialized():
            if num_cpus is not None:
                init_options["num_cpus"] = num_cpus
            if address is not None:
                init_options["address"] = address
            ray.init(**init_options)
            self._started_ray = True
        self._task = ray.remote(num_cpus=num_cpus_per_task)(_call)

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
    describe = getattr(thing, "describe", None)
    if callable(describe):
        try:
            return str(describe())
        except Exception:  # noqa: BLE001 (a description must never break a verification)
            pass
    return type(thing).__name__
