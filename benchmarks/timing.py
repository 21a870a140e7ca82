"""What the benchmarks share: the median wall time of repeated calls (this machine is noisy; medians and
ratios are reported, never single timings)."""

import statistics
import time


def median_seconds(fn, repeats: int) -> float:
    """The median wall time, in seconds, of ``repeats`` calls of ``fn()``."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)
