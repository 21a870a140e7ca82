"""Rollouts in fixed-size shards, in this process or on an executor, gathered in order; retries of dead workers.

Shard ``i`` holds trials ``i·S … (i+1)·S − 1`` for the shard size S whatever runs it, and every network is
evaluated in canonical row blocks (`toolbox.networks.BLOCK_ROWS`), so a trial's outcome does not depend on
the shard it ran in or on the executor (none, a thread pool, a process pool, Ray): see
``tests/test_determinism.py``. A one-row shard is padded to two rows (a one-row batch would take the
filters' one-state path, whose CasADi arithmetic rounds differently).

Executors: anything with ``submit(fn, *args)`` returning a future with ``result()``. Except for a
ThreadPoolExecutor, the scenario, filter and opponent go as one serialised `Payload` (pickle, or
cloudpickle when pickle cannot), deserialised once per worker process (`rollout_shard_from_payload`), and
each shard as numpy arrays. At most a window of shards is in flight.

Faults: a finished shard is saved in the checkpoint (if any) and read back instead of rerun. A shard whose
worker process died (a broken process pool, a crashed Ray worker) is resubmitted up to ``retries`` times; a
broken ``ProcessPoolExecutor`` is replaced by a new one with its arguments. After that `ShardFailedError`
names the shards: no shard is ever silently lost.
"""

from __future__ import annotations

import collections
import hashlib
import pickle
import threading
import warnings
from concurrent.futures import Future, ProcessPoolExecutor, ThreadPoolExecutor
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable, Iterable, Iterator, Optional

import numpy as np

from toolbox.checks import check_nonnegative_int, check_positive_int
from toolbox.conformal.ray_executor import is_ray_worker_death

if TYPE_CHECKING:
    import torch

    from toolbox.conformal.checkpoint import CheckpointStore
    from toolbox.rollout.closed_loop import RolloutResult
    from toolbox.scenarios.base import InitialStates

__all__ = ["DEFAULT_RETRIES", "RESULT_FIELDS", "Payload", "ShardFailedError", "check_safety_scores",
           "join_arrays", "result_from_arrays", "rollout_bar", "rollout_in_shards", "rollout_shard",
           "rollout_shard_from_payload", "run_shards"]

DEFAULT_RETRIES = 2
"""Resubmissions of a shard whose worker process died, by default."""

RESULT_FIELDS = ("safety_score", "completed", "inference_failed", "interventions", "solver_failures", "nan_values",
                 "empty_bounds", "completion_step", "progress")
"""The per-trial fields of a `toolbox.rollout.RolloutResult` a shard returns (``progress``: absent if the scenario
has none)."""

Shard = tuple[int, np.ndarray, np.ndarray]  # (index, states, true types)


class ShardFailedError(RuntimeError):
    """Shards whose worker died more often than the retries allow; they were not computed, so no result is given."""


# ---- one shard ----------------------------------------------------------------------------------------------
def rollout_shard(scenario, safety_filter, opponent, states: np.ndarray, true_types: np.ndarray, horizon: int,
                  confine: bool = False, progress: Optional[Callable[[int], None]] = None) -> dict[str, np.ndarray]:
    """Roll out one shard; the per-trial results (`RESULT_FIELDS`) as numpy arrays (picklable, exact).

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
    return {name: value.detach().cpu().numpy()[:rows] for name in RESULT_FIELDS
            if (value := getattr(result, name)) is not None}


@dataclass(frozen=True)
class Payload:
    """The scenario, filter and opponent, serialised once for executors that run in other processes.

    Attributes:
        data: the pickle (or cloudpickle) bytes of ``(scenario, safety_filter, opponent)``.
        digest: their SHA-256, the key of a worker's cache.
    """

    data: bytes
    digest: str

    @classmethod
    def of(cls, scenario, safety_filter, opponent, executor) -> "Payload":
        """Serialise the three objects, with pickle or else cloudpickle.

        Raises:
            TypeError: if neither can serialise them (the message names ``executor``'s type).
        """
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


def rollout_shard_from_payload(payload: Payload, index: int, states: np.ndarray, true_types: np.ndarray,
                               horizon: int, confine: bool = False) -> dict[str, np.ndarray]:
    """`rollout_shard` in a worker process: the payload is deserialised once per process (cached by its digest).

    ``index`` (the shard's) is unused here; it names the shard to whatever wraps this function.
    """
    with _WORKER_LOCK:
        objects = _WORKER_OBJECTS.get(payload.digest)
        if objects is None:
            objects = pickle.loads(payload.data)  # cloudpickle output loads with plain pickle
            if len(_WORKER_OBJECTS) >= _WORKER_CACHE_SIZE:
                _WORKER_OBJECTS.pop(next(iter(_WORKER_OBJECTS)))
            _WORKER_OBJECTS[payload.digest] = objects
    scenario, safety_filter, opponent = objects
    return rollout_shard(scenario, safety_filter, opponent, states, true_types, horizon, confine)


# ---- per-trial arrays ---------------------------------------------------------------------------------------
def result_from_arrays(arrays: dict[str, np.ndarray], like: torch.Tensor, horizon: int) -> RolloutResult:
    """A `RolloutResult` of per-trial arrays, as tensors on ``like``'s device."""
    import torch

    from toolbox.rollout.closed_loop import RolloutResult

    return RolloutResult(**{name: torch.tensor(arrays[name], device=like.device) for name in RESULT_FIELDS
                            if name in arrays}, horizon=horizon)


def join_arrays(parts: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """The shards' arrays concatenated per field (a field only some shards have is dropped)."""
    names = [n for n in RESULT_FIELDS if parts and all(n in p for p in parts)]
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


def _shard_arrays(initial: InitialStates, start: int, stop: int) -> tuple[np.ndarray, np.ndarray]:
    """A shard as numpy arrays (exact copies), so any executor can ship it without torch's shared memory."""
    return (initial.states[start:stop].detach().cpu().numpy().copy(),
            initial.true_types[start:stop].detach().cpu().numpy().copy())


def rollout_bar(progress: bool, total: int):
    """A tqdm bar of rollouts, with their rate in rollouts per second (disabled without ``progress``)."""
    from tqdm.auto import tqdm

    return tqdm(total=total, desc="rollouts", unit="rollout", unit_scale=True, disable=not progress,
                smoothing=0.1, bar_format="{l_bar}{bar}| {n_fmt}/{total_fmt} [{elapsed}<{remaining}, {rate_fmt}]")


# ---- many shards --------------------------------------------------------------------------------------------
def rollout_in_shards(scenario, safety_filter, opponent, initial: InitialStates, *, horizon: int, shard_size: int,
                      executor=None, progress: bool = True, confine_to_inferred_bound: bool = False,
                      checkpoint: Optional[CheckpointStore] = None, retries: int = DEFAULT_RETRIES,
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
    S = check_positive_int(shard_size, "shard_size")
    shards = ((j, *_shard_arrays(initial, i, min(i + S, len(initial))))
              for j, i in enumerate(range(0, len(initial), S)))
    parts: list[dict[str, np.ndarray]] = []  # NaN safety scores are the caller's check (check_safety_scores)
    with rollout_bar(progress, len(initial)) as bar:
        run_shards(scenario, safety_filter, opponent, shards, horizon=horizon, executor=executor,
                   confine=bool(confine_to_inferred_bound), on_part=lambda index, arrays: parts.append(arrays),
                   checkpoint=checkpoint, retries=check_nonnegative_int(retries, "retries"),
                   window=max_in_flight, bar=bar)
    return result_from_arrays(join_arrays(parts), initial.states, horizon)


def run_shards(scenario, safety_filter, opponent, shards: Iterable[Shard], *, horizon: int, executor,
               confine: bool, on_part: Callable[[int, dict], None], checkpoint: Optional[CheckpointStore],
               retries: int, window: Optional[int], bar) -> None:
    """Roll out ``shards`` (lazily, in order) and call ``on_part(index, arrays)`` for each, in order.

    Finished shards found in ``checkpoint`` are read instead of rolled out; new ones are saved there. On an
    executor, at most ``window`` shards are in flight; a shard whose worker died is resubmitted (a broken
    process pool is replaced by a new one of the same size) up to ``retries`` times, then `ShardFailedError`.
    """
    def finish(index: int, arrays: dict, computed: bool) -> None:
        if computed and checkpoint is not None:
            checkpoint.save_shard(index, arrays)
        if not (computed and executor is None):  # in this process, the rollout's steps advanced the bar
            bar.update(len(arrays["safety_score"]))
        on_part(index, arrays)

    if executor is None:
        for index, states, types in shards:
            if checkpoint is not None and checkpoint.has_shard(index):
                finish(index, checkpoint.load_shard(index), computed=False)
                continue
            step = (lambda _, rows=len(states): bar.update(rows / horizon))
            finish(index, rollout_shard(scenario, safety_filter, opponent, states, types, horizon, confine, step),
                   computed=True)
        return
    work = (scenario, safety_filter, opponent, horizon, confine)
    _ShardWindow(work, executor, checkpoint, retries, window).run(iter(shards), finish)


class _ShardWindow:
    """The shards in flight on an executor, gathered in order; dead workers' shards resubmitted."""

    def __init__(self, work: tuple, executor, checkpoint: Optional[CheckpointStore], retries: int,
                 window: Optional[int]) -> None:
        self.work, self.checkpoint, self.retries = work, checkpoint, retries
        scenario, safety_filter, opponent, _, _ = work
        self.threads = isinstance(executor, ThreadPoolExecutor)
        self.payload = None if self.threads else Payload.of(scenario, safety_filter, opponent, executor)
        self.limit = window or max(4, 2 * _workers(executor))
        self.current = executor
        self.owned: Optional[ProcessPoolExecutor] = None  # a replacement pool, shut down at the end
        self.pending: collections.deque = collections.deque()  # [index, states, types, future | arrays, deaths]

    def run(self, shards: Iterator[Shard], finish: Callable[[int, dict, bool], None]) -> None:
        try:
            self._fill(shards)
            while self.pending:
                entry = self.pending[0]
                index, _, _, job, _ = entry
                if isinstance(job, dict):  # read from the checkpoint
                    self.pending.popleft()
                    finish(index, job, False)
                    self._fill(shards)
                    continue
                try:
                    arrays = job.result()
                except Exception as error:  # noqa: BLE001 (only a worker death is retried; the rest re-raises)
                    if not _is_worker_death(error):
                        raise
                    self._resubmit(entry, error)
                    continue
                self.pending.popleft()
                finish(index, arrays, True)
                self._fill(shards)
        finally:
            if self.owned is not None:
                self.owned.shutdown(wait=True, cancel_futures=True)

    def _submit(self, index: int, states: np.ndarray, types: np.ndarray):
        scenario, safety_filter, opponent, horizon, confine = self.work
        try:
            if self.threads:
                return self.current.submit(rollout_shard, scenario, safety_filter, opponent, states, types, horizon,
                                           confine)
            return self.current.submit(rollout_shard_from_payload, self.payload, index, states, types, horizon,
                                       confine)
        except Exception as error:  # noqa: BLE001 (only a broken pool is turned into a failed future)
            if not _is_broken_pool(error):
                raise
            # a worker died before this shard was handed over: the shard fails like the ones inside the
            # pool, and the loop resubmits it to a fresh pool (or reports it)
            failed: Future = Future()
            failed.set_exception(error)
            return failed

    def _fill(self, shards: Iterator[Shard]) -> None:
        while len(self.pending) < self.limit:
            item = next(shards, None)
            if item is None:
                return
            index, states, types = item
            if self.checkpoint is not None and self.checkpoint.has_shard(index):
                self.pending.append([index, None, None, self.checkpoint.load_shard(index), 0])
            else:
                self.pending.append([index, states, types, self._submit(index, states, types), 0])

    def _resubmit(self, entry: list, error: BaseException) -> None:
        """Resubmit the shards a worker death took (all unreturned ones of a broken pool), or `ShardFailedError`."""
        broken_pool = _is_broken_pool(error)
        # a broken pool runs nothing more: every shard in it that has not returned is resubmitted
        failed = [e for e in self.pending if not isinstance(e[3], dict)
                  and (e is entry or (broken_pool and not _returned(e[3])))]
        for e in failed:
            e[4] += 1
        lost = [e[0] for e in failed if e[4] > self.retries]
        if lost:
            raise ShardFailedError(
                f"shards {lost} were not computed: their worker process died {self.retries + 1} times "
                f"(last error: {type(error).__name__}: {error}); no certificate is issued") from error
        warnings.warn(f"a worker died running shard {entry[0]} ({type(error).__name__}); resubmitting "
                      f"{len(failed)} shard(s) (retry {max(e[4] for e in failed)} of {self.retries})",
                      RuntimeWarning, stacklevel=2)
        if broken_pool:
            if self.owned is not None:
                self.owned.shutdown(wait=False, cancel_futures=True)
            self.current = self.owned = _fresh_pool(self.current, error)
        for e in failed:
            e[3] = self._submit(e[0], e[1], e[2])


# ---- executors ----------------------------------------------------------------------------------------------
def _is_broken_pool(error: BaseException) -> bool:
    from concurrent.futures.process import BrokenProcessPool

    return isinstance(error, BrokenProcessPool)


def _is_worker_death(error: BaseException) -> bool:
    """A worker process died (a broken process pool or a crashed Ray worker), as opposed to an error in the shard."""
    return _is_broken_pool(error) or is_ray_worker_death(error)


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


def _workers(executor: Any) -> int:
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
