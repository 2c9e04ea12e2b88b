"""Wall-clock timing for the benchmarks: the median of repeated calls."""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np


def median_seconds(step: Callable[[], object], repeats: int, warm_up: bool = True) -> float:
    """Median wall seconds of ``repeats`` calls of ``step`` (after one untimed call with ``warm_up``)."""
    if warm_up:
        step()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        step()
        times.append(time.perf_counter() - start)
    return float(np.median(times))
