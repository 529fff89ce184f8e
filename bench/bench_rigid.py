"""The rigid stage: the fitter's batched multi-start Adam against nlopt's derivative-free global
search, on the same objective.

Usage:
    python bench/bench_rigid.py [--cases 40] [--evals 3000] [--threads 1]

The issue asks for nlopt "where it beats gradient descent". Both solve the rigid problem of
the fitter (root orientation and translation of the mean-shape, zero-pose body against the
trunk and head keypoints, Geman-McClure term, 2 px noise, random poses):

- ours: ``BodyFitter`` with the pose, selection and silhouette stages off, i.e. 8 yaw
  hypotheses, closed-form placement, Adam (10 iterations for quadrupeds, 40 for humans),
  all instances and hypotheses in one batch, the lowest objective kept;
- nlopt: per instance, GN_CRS2_LM (controlled random search) over the rotation vector in
  [-pi, pi]^3 and the translation within +-50% of our depth and +-0.5 depth sideways, then
  LN_BOBYQA from its best point, ``--evals`` objective evaluations in all.

Reported per model: the mean final objective of each, how often each is lower, the flip rate
(fitted forward axis more than 90 degrees from the truth) and seconds per instance. Appends
to bench/results/rigid.txt.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import nlopt
import numpy as np
import torch
from timing import (  # bench/timing.py (this folder is on sys.path when run)
    append_results,
    run_header,
)

from bodymodels import BodyModel, load_model
from bodymodels.layouts import get_layout
from bodymodels.rotations import axis_angle_to_matrix
from fitting import BodyFitter, FitConfig
from fitting.camera import project_perspective
from fitting.defaults import default_priors
from fitting.objective import keypoint_term, torso_weights
from fitting.synthetic import make_synthetic


def rigid_only(cfg: FitConfig) -> FitConfig:
    """The fitter's schedule reduced to its rigid stage (and the choice among hypotheses)."""
    return dataclasses.replace(
        cfg, select_iterations=0, silhouette_iterations=0, mimic_iterations=0,
        human=dataclasses.replace(cfg.human, pose_iterations=0, keep_hypotheses=1),
        quadruped=dataclasses.replace(cfg.quadruped, pose_iterations=0, keep_hypotheses=1),
    )  # fmt: skip


def compare(spec: str, layout: str, args, cfg: FitConfig) -> str:
    """One model's comparison line."""
    model = BodyModel(load_model(spec), torch.float64)
    prior, limits = default_priors(model)
    syn = make_synthetic(model, layout, args.cases, seed=77, noise_px=2.0, masks=False,
                         limits=limits)  # fmt: skip
    obs = syn.obs
    fitter = BodyFitter(model, cfg, prior, limits)
    t0 = time.perf_counter()
    ours = fitter.fit(obs)
    t_ours = (time.perf_counter() - t0) / args.cases
    betas = ours.params.betas  # the (class-mean) start shape, zero pose
    body = torch.eye(3, dtype=torch.float64).expand(args.cases, model.num_joints - 1, 3, 3)
    w = torso_weights(get_layout(layout).names).double()
    conf = obs.confidence * w * model.keypoint_defined(layout).double()
    hw = obs.image_size
    principal = torch.stack([hw[:, 1], hw[:, 0]], -1) / 2
    scale = obs.bbox[:, 2:].max(-1).values

    def energy(i: int, x: np.ndarray) -> float:
        with torch.no_grad():
            t = torch.tensor(np.array(x), dtype=torch.float64)
            rot = torch.cat([axis_angle_to_matrix(t[:3])[None, None], body[i : i + 1]], 1)
            kp, _ = model.keypoints(layout, betas[i : i + 1], rot, t[None, 3:])
            px, _ = project_perspective(kp, obs.focal[i : i + 1], principal[i : i + 1])
            e = keypoint_term(px, obs.keypoints[i : i + 1], conf[i : i + 1],
                              scale[i : i + 1], cfg.gmof_sigma)  # fmt: skip
        return float(e[0])

    e_ours, e_nl, flips_ours, flips_nl, t_nl = [], [], [], [], 0.0
    fwd_true = axis_angle_to_matrix(syn.truth.pose[:, 0])[..., :, 2]
    for i in range(args.cases):
        x_ours = torch.cat([ours.params.pose[i, 0], ours.params.transl[i]]).numpy()
        e_ours.append(energy(i, x_ours))
        tz = float(ours.params.transl[i, 2])
        lo = np.array([-np.pi] * 3 + [-0.5 * tz, -0.5 * tz, 0.5 * tz])
        hi = np.array([np.pi] * 3 + [0.5 * tz, 0.5 * tz, 1.5 * tz])
        t0 = time.perf_counter()
        best = None
        for algo, budget, start in (
            (nlopt.GN_CRS2_LM, int(args.evals * 0.8), (lo + hi) / 2),
            (nlopt.LN_BOBYQA, args.evals - int(args.evals * 0.8), None),
        ):
            opt = nlopt.opt(algo, 6)
            opt.set_lower_bounds(lo)
            opt.set_upper_bounds(hi)
            opt.set_min_objective(lambda x, grad, i=i: energy(i, x))
            opt.set_maxeval(budget)
            x0 = start if best is None else best
            try:
                best = opt.optimize(x0)
            except nlopt.RoundoffLimited:
                best = x0
        t_nl += time.perf_counter() - t0
        e_nl.append(energy(i, best))
        fwd_nl = axis_angle_to_matrix(torch.as_tensor(best[:3]))[:, 2]
        fwd_ours = axis_angle_to_matrix(ours.params.pose[i, 0])[:, 2]
        flips_nl.append(float(fwd_nl @ fwd_true[i]) < 0)
        flips_ours.append(float(fwd_ours @ fwd_true[i]) < 0)
    e_ours, e_nl = np.array(e_ours), np.array(e_nl)
    line = (
        f"{spec} ({layout}): objective ours {e_ours.mean():.4f} vs nlopt {e_nl.mean():.4f} "
        f"(nlopt lower in {np.mean(e_nl < e_ours - 1e-6) * 100:.0f}%, ours lower in "
        f"{np.mean(e_ours < e_nl - 1e-6) * 100:.0f}%); flips ours "
        f"{np.mean(flips_ours) * 100:.0f}% nlopt {np.mean(flips_nl) * 100:.0f}%; "
        f"s/instance ours {t_ours:.3f} (batch {args.cases}) nlopt {t_nl / args.cases:.3f}"
    )
    return line


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--cases", type=int, default=40)
    ap.add_argument("--evals", type=int, default=3000, help="nlopt evaluations per instance")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cfg = rigid_only(FitConfig())
    lines = [run_header(f"nlopt={nlopt.__version__} cases={args.cases} evals={args.evals}")]
    for spec, layout in (("builtin_human", "coco17"), ("builtin_quadruped", "stanford_extra24")):
        lines.append(compare(spec, layout, args, cfg))
        print(lines[-1])
    append_results("rigid.txt", lines, echo=False)


if __name__ == "__main__":
    main()
