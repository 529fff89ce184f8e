"""LBS forward+backward timing for batch 1 and 64 on each available model.

Usage: python bench/bench_lbs.py   (appends to bench/results/lbs.txt)
"""

from __future__ import annotations

import platform
from datetime import UTC, datetime

import torch
from timing import append_results, time_fn  # bench/timing.py (this folder is on sys.path when run)

from bodymodels import BodyModel, ModelNotFoundError, load_model


def main() -> None:
    stamp = datetime.now(UTC).isoformat(timespec="seconds")
    cpu = platform.processor() or platform.machine()
    lines = [f"# {stamp} {cpu} threads={torch.get_num_threads()} torch={torch.__version__}"]
    for spec in ("builtin_human", "builtin_quadruped", "smpl", "smal"):
        try:
            model = BodyModel(load_model(spec))
        except (ModelNotFoundError, FileNotFoundError):
            continue
        for b in (1, 64):
            betas = torch.zeros(b, model.num_betas, requires_grad=True)
            pose = (torch.randn(b, model.num_joints, 3) * 0.2).requires_grad_(True)

            def fwd(model=model, betas=betas, pose=pose):
                with torch.no_grad():
                    model(betas, pose)

            def fwd_bwd(model=model, betas=betas, pose=pose):
                model(betas, pose).vertices.sum().backward()

            f, fb = time_fn(fwd), time_fn(fwd_bwd)
            lines.append(
                f"{spec:18s} V={model.num_vertices:5d} J={model.num_joints:2d} B={b:3d}  "
                f"forward {f * 1e3:8.2f} ms  forward+backward {fb * 1e3:8.2f} ms"
            )
    append_results("lbs.txt", lines)


if __name__ == "__main__":
    main()
