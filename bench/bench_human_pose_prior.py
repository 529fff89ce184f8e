"""Human pose priors learned from motion capture: held-out likelihood, and the 3D error of fits.

Usage:
    python bench/bench_human_pose_prior.py DATASET.npz --priors gmm=G.npz,flow=F.npz \
        [--fit --split val|heldout --n 60 --weights 1e-3 --layouts coco17,limbs12 --set K=V]

``DATASET.npz`` is a retargeted dataset (``scripts/build_priors.py human-mocap``: ``poses``,
``clip``, ``split``, ``source_points``, ``limb_joints``, ``model_name``).

1. Likelihood (always): for each prior the mean / median energy (``prior(pose, "nll")``,
   nats) of the frames of the ``heldout`` clips and of as many random poses (every limited
   component uniform within the SMPL joint-limit table), and the ranking rate (the fraction of
   (held-out, random) pairs where the held-out pose scores lower).
2. Fits (``--fit``; needs :mod:`fitting.mocap_views`): ``--n`` frames of the ``--split`` clips
   (``val``: the training clips no prior was fitted to, ``MocapPriorConfig.val_clips``, the
   place to choose the weight; ``heldout``: the held-out clips, to report), spread over the
   clips, posed on the model with the mean shape and seen by realistic cameras (yaw uniform,
   0-25 degrees down, 3-8 m, f = 1.5 max(H, W), 1000x1000, 2 px noise); keypoint-only fits
   (no silhouette) with each prior (``none``: the L2 prior) at each ``learned_pose_prior``
   weight (``--finals``: and final weight, ``ClassSettings.learned_pose_prior_final``).
   PA-MPJPE over the 12 limb joints against the motion-capture points
   (``source_points``), flips (torso facing > 90 degrees away), keypoint error, time per pose.

Appends to bench/results/human_pose_prior.txt.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from timing import (  # bench/timing.py (on sys.path when run)
    append_results,
    apply_overrides,
    run_header,
)

from bodymodels import BodyModel, load_model
from fitting import BodyFitter, FitConfig
from fitting.defaults import default_priors
from fitting.metrics import pa_mpjpe
from priors.build_mocap import heldout_scores, random_limit_poses, training_rows
from priors.config import MocapPriorConfig
from priors.io import load_pose_prior_for_model

INPUTS = {"coco17": ("coco17", None), "limbs12": ("h36m17", "limbs"), "body25": ("body25", None)}
IMAGE_SIZE = (1000, 1000)
NOISE_PX = 2.0


def _priors(spec: str, model) -> dict:
    out = {}
    for item in [s for s in spec.split(",") if s]:
        name, _, path = item.partition("=")
        out[name] = None if name == "none" else load_pose_prior_for_model(path or name, model)
    return out


def likelihood(ds, priors: dict, lines: list[str]) -> None:
    held = ds["poses"][ds["split"] == "heldout"].astype(np.float64)
    rnd = random_limit_poses(len(held), [str(n) for n in ds["joint_names"]], seed=1)
    lines.append(f"likelihood: {len(held)} held-out frames vs {len(rnd)} random poses in limits")
    for name, prior in priors.items():
        if prior is None:
            continue
        a, b = heldout_scores(prior, held), heldout_scores(prior, rnd)
        rank = float(np.mean(a[:, None] < b[None, :2000]))
        lines.append(
            f"  {name}: held-out NLL mean {a.mean():.2f} median {np.median(a):.2f} nats; random "
            f"mean {b.mean():.3g} median {np.median(b):.3g}; held-out lower in {rank * 100:.2f}% "
            "of pairs"
        )


def _frames(ds, split: str, n: int, seed: int) -> np.ndarray:
    if split == "val":
        _, rows = training_rows(ds["clip"], ds["split"].astype(str), MocapPriorConfig())
    else:
        rows = np.nonzero(ds["split"].astype(str) == "heldout")[0]
    rng = np.random.default_rng(seed)
    clips = np.unique(ds["clip"][rows])
    left = {c: list(rng.permutation(rows[ds["clip"][rows] == c])) for c in clips}
    out, k = [], 0
    while len(out) < min(n, len(rows)):
        c = clips[k % len(clips)]
        if left[c]:
            out.append(int(left[c].pop()))
        k += 1
    return np.sort(np.array(out))


def fits(ds, model, priors: dict, args, lines: list[str]) -> None:
    from fitting.mocap_views import LIMB_ORDER, facing_flips, look_down_cameras
    from fitting.mocap_views import observe_posed_bodies as observe

    rows = _frames(ds, args.split, args.n, args.seed)
    limbs = [model.joint_names.index(n) for n in LIMB_ORDER]
    pose = torch.as_tensor(ds["poses"][rows], dtype=torch.float64)
    mocap = torch.as_tensor(ds["source_points"][rows][:, limbs], dtype=torch.float64)
    n = len(rows)
    rot, dist = look_down_cameras(n, torch.Generator().manual_seed(10_000 + args.seed))
    mocap_cam = torch.einsum("bij,bkj->bki", rot, mocap)
    shape, limits = default_priors(model)
    lines.append(f"fits: {n} frames of {len(np.unique(ds['clip'][rows]))} {args.split} clips")
    for layout_name in [s for s in args.layouts.split(",") if s]:
        layout, keep = INPUTS[layout_name]
        obs, _, _ = observe(
            model, pose, layout, rot, dist, torch.Generator().manual_seed(20_000 + args.seed),
            IMAGE_SIZE, noise_px=NOISE_PX, keep=LIMB_ORDER if keep else None,
        )  # fmt: skip
        for name, prior in priors.items():
            grid = [(float(w), float(r), _final(f)) for w in args.weights.split(",")
                    for r in args.robust.split(",") for f in args.finals.split(",")]  # fmt: skip
            for w, r, f in grid if prior is not None else [(0.0, 0.0, None)]:
                cfg = FitConfig(silhouette_iterations=0)
                cfg.human.learned_pose_prior = w
                cfg.human.learned_pose_robust = r
                cfg.human.learned_pose_prior_final = f
                cfg.human.final_iterations = args.final_iterations
                cfg.human.anneal_compete = not args.no_compete
                apply_overrides(cfg, args.set)
                fitter = BodyFitter(model, cfg, shape, limits, prior)
                t0 = time.perf_counter()
                out = fitter.fit(obs)
                dt = time.perf_counter() - t0
                fj = out.joints_3d[:, limbs].double()
                err = pa_mpjpe(fj, mocap_cam) * 1000
                flips = facing_flips(fj, mocap_cam).double()
                kp = np.nanmean([q.kp_err_px for q in out.quality])
                lines.append(
                    f"  {layout_name} prior={name} weight={w:g} robust={r:g} final="
                    f"{'same' if f is None else f'{f:g}'} x{args.final_iterations}"
                    f"{' alone' if args.no_compete else ''}"
                    f"{' set=' + ','.join(args.set) if args.set else ''}: PA-MPJPE mean "
                    f"{err.mean():.1f} median {err.median():.1f} mm; flips "
                    f"{flips.mean() * 100:.1f}%; kp err {kp:.2f} px; {dt / n:.3f} s/pose"
                )
                print(lines[-1], flush=True)


def _final(text: str) -> float | None:
    """A ``--finals`` item: ``same`` (one weight throughout) or a weight."""
    return None if text == "same" else float(text)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dataset", help="retargeted dataset .npz")
    ap.add_argument("--priors", default="none", help="name=file,... ('none': the L2 prior)")
    ap.add_argument("--fit", action="store_true", help="also fit (needs fitting.mocap_views)")
    ap.add_argument("--split", choices=("val", "heldout"), default="val")
    ap.add_argument("--n", type=int, default=60)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--weights", default="1e-3", help="learned_pose_prior weights (comma list)")
    ap.add_argument("--robust", default="0", help="learned_pose_robust scales (comma list)")
    ap.add_argument(
        "--finals",
        default="same",
        help="learned_pose_prior_final weights (comma list; 'same': the weight)",
    )
    ap.add_argument(
        "--final-iterations",
        type=int,
        default=FitConfig().human.final_iterations,
        help="final_iterations of the annealed fits (default: %(default)s)",
    )
    ap.add_argument(
        "--no-compete",
        action="store_true",
        help="annealed fits without the competing final-weight problems (anneal_compete off)",
    )
    ap.add_argument("--layouts", default="coco17,limbs12")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="FitConfig setting applied to every fit after the grid's, repeatable "
                         "(e.g. weights.shape_prior=3e-4)")  # fmt: skip
    ap.add_argument("--human-model", default="builtin_human")
    args = ap.parse_args()
    torch.set_num_threads(1)
    model = BodyModel(load_model(args.human_model), torch.float32)
    with np.load(args.dataset, allow_pickle=False) as z:
        ds = {k: z[k] for k in z.files}
    priors = _priors(args.priors, model)
    lines = [run_header(f"bench_human_pose_prior dataset={args.dataset} priors={args.priors}")]
    likelihood(ds, priors, lines)
    print("\n".join(lines), flush=True)
    if args.fit:
        fits(ds, model, priors, args, lines)
    append_results("human_pose_prior.txt", lines)


if __name__ == "__main__":
    main()
