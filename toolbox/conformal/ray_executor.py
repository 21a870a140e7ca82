"""`RayExecutor`: `verify`'s shards as Ray tasks (Ray is an optional extra, imported only when used).

``verify(..., executor=RayExecutor(num_cpus=2))``; `is_ray_worker_death` tells a crashed Ray worker (the
shard is resubmitted, see `toolbox.conformal.shards`) from an error raised by the shard itself.
"""

from __future__ import annotations

from typing import Any, Callable, Optional

__all__ = ["RayExecutor", "RayFuture", "is_ray_worker_death"]

_RAY_WORKER_DEATHS = frozenset({"WorkerCrashedError", "NodeDiedError", "ActorDiedError", "LocalRayletDiedError",
                                "OwnerDiedError", "ObjectLostError", "ObjectReconstructionFailedError"})


def is_ray_worker_death(error: BaseException) -> bool:
    """Whether ``error`` is one of Ray's errors for a worker, node or object lost (not an error of the task itself).

    Read from the exception's class names, so it needs no Ray import.
    """
    return any(cls.__name__ in _RAY_WORKER_DEATHS and cls.__module__.startswith("ray")
               for cls in type(error).__mro__)


class RayFuture:
    """A Ray object reference with the `concurrent.futures.Future` methods `verify` uses.

    Args:
        reference: the ``ObjectRef`` of a submitted task.
    """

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
