"""Helpers shared by the benchmark scripts: timing and the results files."""

from __future__ import annotations

import platform
import time
from datetime import UTC, datetime
from pathlib import Path

import torch

RESULTS = Path(__file__).resolve().parent / "results"


def time_fn(fn, repeats: int = 20) -> float:
    """Mean wall-clock seconds per call of ``fn`` over ``repeats`` calls (after one warm-up)."""
    fn()
    t0 = time.perf_counter()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - t0) / repeats


def run_header(details: str) -> str:
    """The first line of a results block: UTC time, machine, torch threads and version, then
    ``details`` (the run's settings)."""
    stamp = datetime.now(UTC).isoformat(timespec="seconds")
    return (
        f"# {stamp} {platform.machine()} threads={torch.get_num_threads()} "
        f"torch={torch.__version__} {details}"
    )


def append_results(name: str, lines: list[str], echo: bool = True) -> None:
    """Append ``lines`` as one block to ``bench/results/<name>`` (and print them)."""
    text = "\n".join(lines)
    if echo:
        print(text)
    RESULTS.mkdir(exist_ok=True)
    with (RESULTS / name).open("a") as fh:
        fh.write(text + "\n")
