"""Sequences: the fitter's sequence stage (one shape, temporal smoothness) against per-frame fits.

Usage:
    python bench/bench_sequence.py [--sequences 8] [--frames 12] [--noise 4] [--threads 1]

Each synthetic sequence is one built-in body moving smoothly (``make_synthetic_sequence``):
the local pose interpolates between two random poses and the body travels sideways; keypoints
get ``--noise`` px of noise per frame, masks are given. Both ways fit the same frames, once as
independent images and once with ``sequence_ids``. Reported: PA-MPJPE (humans: the 22 body
joints; quadrupeds: every joint), the mean joint acceleration in excess of the truth's
(jitter, mm per frame²) and seconds per frame. Appends to bench/results/sequence.txt.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np
import torch
from timing import (  # bench/timing.py (this folder is on sys.path when run)
    append_results,
    run_header,
)

from bodymodels import BodyModel, load_model
from fitting import BodyFitter, FitConfig
from fitting.defaults import default_priors
from fitting.metrics import pa_mpjpe
from fitting.synthetic import make_synthetic_sequence


def _accel_mm(joints: torch.Tensor) -> float:
    return float((joints[:-2] - 2 * joints[1:-1] + joints[2:]).norm(dim=-1).mean()) * 1000


def run(spec: str, layout: str, args, lines: list[str]) -> None:
    model = BodyModel(load_model(spec), torch.float32)
    shape_prior, limits = default_priors(model)
    fitter = BodyFitter(model, FitConfig(), shape_prior, limits)
    n = 22 if model.body_class == "human" else model.num_joints
    cls = None if shape_prior is None else shape_prior.class_index("dog")
    rows = {"per frame": ([], [], 0.0), "sequence": ([], [], 0.0)}
    for k in range(args.sequences):
        syn = make_synthetic_sequence(
            model, layout, args.frames, seed=300 + k, noise_px=args.noise, masks=True,
            class_index=cls, limits=limits,
            betas=None if cls is None else torch.as_tensor(
                shape_prior.sample(cls, 1, np.random.default_rng(300 + k))
            ),
        )  # fmt: skip
        truth = syn.joints[:, :n]
        for name, obs in (
            ("per frame", dataclasses.replace(syn.obs, sequence_ids=None)),
            ("sequence", syn.obs),
        ):
            t0 = time.perf_counter()
            out = fitter.fit(obs)
            dt = time.perf_counter() - t0
            joints = out.joints_3d[:, :n].double()
            pa, acc, secs = rows[name]
            pa += (pa_mpjpe(joints, truth) * 1000).tolist()
            acc.append(_accel_mm(joints) - _accel_mm(truth))
            rows[name] = (pa, acc, secs + dt)
    frames = args.sequences * args.frames
    for name, (pa, acc, secs) in rows.items():
        lines.append(
            f"{spec} ({layout}) {name:9s}: PA-MPJPE mean {np.mean(pa):.1f} median "
            f"{np.median(pa):.1f} mm; excess acceleration {np.mean(acc):.1f} mm/frame^2; "
            f"{secs / frames:.3f} s/frame"
        )


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sequences", type=int, default=8, help="sequences per model")
    ap.add_argument("--frames", type=int, default=12, help="frames per sequence")
    ap.add_argument("--noise", type=float, default=4.0, help="keypoint noise, pixels")
    ap.add_argument("--threads", type=int, default=1, help="torch threads")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cfg = FitConfig()
    lines = [
        run_header(
            f"sequences={args.sequences}x{args.frames} noise={args.noise}px "
            f"temporal={cfg.weights.temporal} sequence_iterations={cfg.sequence_iterations}"
        )
    ]
    for spec, layout in (("builtin_human", "coco17"), ("builtin_quadruped", "stanford_extra24")):
        run(spec, layout, args, lines)
    append_results("sequence.txt", lines)


if __name__ == "__main__":
    main()
