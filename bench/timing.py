"""Helpers shared by the benchmark scripts: timing and the results files."""

from __future__ import annotations

import time
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"


def time_fn(fn, repeats: int = 20) -> float:
    """Mean wall-clock seconds per call of ``fn`` over ``repeats`` calls (after one warm-up)."""
    fn()
    t0 = time.perf_counter()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - t0) / repeats


def append_results(name: str, lines: list[str], echo: bool = True) -> None:
    """Append ``lines`` as one block to ``bench/results/<name>`` (and print them)."""
    text = "\n".join(lines)
    if echo:
        print(text)
    RESULTS.mkdir(exist_ok=True)
    with (RESULTS / name).open("a") as fh:
        fh.write(text + "\n")
