"""The process pool rollout shards run in, and how many workers the machine offers.

Outside the layers and importing none of them (like `toolbox.checks`), so every layer may use it: the CLI,
the studies and `toolbox verify` run their shards in `spawn_pool`, whose size defaults to `available_cores`.
"""

from __future__ import annotations

import os
from concurrent.futures import ProcessPoolExecutor

from toolbox.checks import check_nonnegative_int, check_positive_int

__all__ = ["available_cores", "worker_count", "one_torch_thread", "spawn_pool"]


def available_cores() -> int:
    """The CPU cores this process may run on (its affinity mask where the OS has one, else ``os.cpu_count()``), ≥ 1.

    The default number of worker processes of every command that rolls out in shards.
    """
    try:
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # no affinity masks (macOS, Windows)
        cores = os.cpu_count() or 1
    return max(1, cores)


def worker_count(workers: int | None) -> int:
    """The worker processes a command rolls out in: ``available_cores()`` for None, else ``workers`` (0: in
    this process).

    Raises:
        ValueError: ``workers`` is not a non-negative integer.
    """
    return available_cores() if workers is None else check_nonnegative_int(workers, "workers")


def one_torch_thread() -> None:
    """A pool worker's initializer: one torch thread per process (on a few shared cores, torch's intra-op
    pool otherwise stalls)."""
    import torch

    torch.set_num_threads(1)


def spawn_pool(workers: int) -> ProcessPoolExecutor:
    """A ``ProcessPoolExecutor`` of ``workers`` spawned processes (not forked: torch and CasADi state is not
    fork-safe), each with one torch thread.

    Args:
        workers: the number of worker processes, a positive integer.

    Raises:
        ValueError: if ``workers`` is not a positive integer.
    """
    import multiprocessing

    return ProcessPoolExecutor(check_positive_int(workers, "workers"), mp_context=multiprocessing.get_context("spawn"),
                               initializer=one_torch_thread)
