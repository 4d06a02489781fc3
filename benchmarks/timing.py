"""The one timing helper of the benchmark scripts (run as ``python benchmarks/NAME.py``, so this imports as ``timing``)."""

from __future__ import annotations

import time
from collections.abc import Callable


def best_of(fn: Callable[[], object], repeats: int, warm_up: bool = False) -> float:
    """Fastest of ``repeats`` calls, in seconds (after one untimed call when ``warm_up``)."""
    if warm_up:
        fn()
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best
