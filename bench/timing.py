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


def apply_overrides(config, settings: list[str]):
    """``config`` (a dataclass, e.g. ``FitConfig``) with ``KEY=VALUE`` settings applied in
    place and returned: dotted keys reach nested dataclasses (``human.exemplar_starts=0``,
    ``weights.keypoints=2``); values are Python literals (``()``, ``3e-4``, ``False``)."""
    import ast
    import dataclasses

    for item in settings:
        key, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"--set {item!r}: expected KEY=VALUE")
        *path, name = key.strip().split(".")
        obj = config
        for p in path:
            obj = getattr(obj, p)
        if name not in {f.name for f in dataclasses.fields(obj)}:
            raise SystemExit(f"--set {item!r}: {type(obj).__name__} has no field {name!r}")
        try:
            parsed = ast.literal_eval(value.strip())
        except (ValueError, SyntaxError):
            parsed = value.strip()
        setattr(obj, name, parsed)
    return config
