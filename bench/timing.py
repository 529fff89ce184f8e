"""Timing helper shared by the benchmark scripts."""

from __future__ import annotations

import time


def time_fn(fn, repeats: int = 20) -> float:
    """Mean wall-clock seconds per call of ``fn`` over ``repeats`` calls (after one warm-up)."""
    fn()
    t0 = time.perf_counter()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - t0) / repeats
