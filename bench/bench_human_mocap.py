"""Realistic human benchmark: held-out motion-capture poses, realistic cameras, keypoint-only.

Usage:
    python bench/bench_human_mocap.py [--n 100] [--seed 0] [--human-model FILE]
        [--human-pose-prior FILE] [--layouts coco17,limbs12,body25]

Poses: frames of held-out clips of the CMU motion capture in ``../shared/mocap`` (the split of
``scripts/build_priors.py human-mocap``: every 5th clip of the positions npz in name order,
and every BVH clip, a second source), half from each source, spread round-robin over the
clips. Each is retargeted onto the human model (``priors.mocap``: bone directions at the mean
shape), and the truth body is that pose with the shape of its clip fitted to the mocap's limb
joints (``priors.mocap.shape_fit``; ``--truth-shape mean`` keeps the mean shape); a camera
looks at it from a uniform yaw, 0-25 degrees down (``--tilt-deg``), 3-8 m away, f =
1.5·max(H, W) on a 1000x1000 image (:mod:`fitting.mocap_views`); keypoints get 2 px noise;
no masks. Inputs: COCO-17, the 12 limb joints (``h36m17`` keypoints of hips, knees, ankles,
shoulders, elbows, wrists; the others unlabelled) and BODY-25, all projected from the truth
body; and ``limbs12-mocap``: the 12 limb joints projected from the MOCAP joint positions
themselves (no body model in the input: its proportions are CMU's skeleton's, which the
fitter's body can only approach; :func:`fitting.mocap_views.observe_points`). Each is fitted
with the standard fitter and fit.py's default priors (``fitting.defaults.model_priors``; keypoint
initialisation, since there is no image for the regressor), or with --human-pose-prior.

Scores, per input (mean and median over poses):
- PA-MPJPE (Procrustes with scale) over the 12 limb joints against the MOCAP joint positions
  (the source's joints mapped by the joint map);
- the floor: the truth body's own PA-MPJPE against the mocap on the same joints (what a
  perfect fit of the body model would score; also given for the mean shape);
- the same with the fit's (and the floor's truth body's) limb joints regressed from the mesh
  onto the mocap skeleton's joint definitions (:mod:`priors.mocap.joint_regressor`; what
  Human3.6M evaluations do with ``J_regressor_h36m``): one regressor per skeleton (joint map),
  learned from clips other than the evaluated ones: the positions clips' from the train split,
  the BVH clips' (all held out) in 3 folds by clip name, each fold scored with the regressor of
  the other two (``--regressor-frames 0``: off);
- PA-MPJPE against the truth body's limb joints;
- flips: the fit's torso (hips and shoulders) faces more than 90 degrees away from the
  mocap's, in the camera frame (:func:`fitting.mocap_views.facing_flips`);
- trunk tilt: the angle between the fit's and the mocap's trunk axes (hip midpoint to shoulder
  midpoint) in the camera frame, not aligned (:func:`fitting.mocap_views.trunk_tilt_deg`):
  the whole-body lean that the Procrustes alignment of PA-MPJPE removes.
``--set KEY=VALUE`` (repeatable) changes a FitConfig setting of the fits; the previous
release's human settings: ``--set human.exemplar_starts=0 --set human.pose_iterations=130
--set human.learned_pose_prior_final=1e-4 --set human.learned_pose_robust=0.0 --set
'human.limb_flips=("upper_arm","forearm")'``.
Appends to bench/results/human_mocap.txt.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import numpy as np
import torch
from timing import (  # bench/timing.py (this folder is on sys.path)
    append_results,
    apply_overrides,
    run_header,
)

from bodymodels import BodyModel, load_model
from fitting import BodyFitter, FitConfig
from fitting.defaults import model_priors
from fitting.metrics import pa_mpjpe
from fitting.mocap_views import (
    LIMB_ORDER,
    facing_flips,
    look_down_cameras,
    observe_points,
    observe_posed_bodies,
    trunk_tilt_deg,
)
from priors.mocap import RetargetConfig, load_sources, retarget_clips, split_clips
from priors.mocap.joint_regressor import regressor_from_clips
from priors.mocap.shape_fit import fit_clip_betas

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "mocap"
DEFAULT_SOURCES = (str(SHARED / "cmu_positions_train.npz"), str(SHARED / "cmu_bvh"))
#: Input name -> (layout, keypoints kept or None for all the model defines).
INPUTS = {
    "coco17": ("coco17", None),
    "limbs12": ("h36m17", LIMB_ORDER),
    "body25": ("body25", None),
    "limbs12-mocap": ("h36m17", LIMB_ORDER),  # projected from the mocap joints themselves
}
IMAGE_SIZE = (1000, 1000)  # (H, W) pixels
NOISE_PX = 2.0
#: folds (by clip name) of a skeleton whose clips are all held out, for its joint regressors
REGRESSOR_FOLDS = 3


def skeleton_regressors(model, clips, every: int, heldout_sources, frames: int, seed: int):
    """Joint regressors onto each skeleton's limb joints (the clips of one joint map), learned
    from clips other than those scored with them.

    Returns:
        (R,12,V) float64 regressor weights, and ``{(source, clip name): regressor index}``
        for every held-out clip: a skeleton with train clips gets one regressor from them; one
        without (every clip held out, as the BVH clips) gets :data:`REGRESSOR_FOLDS`, each
        learned from the other folds' clips and used on its own.
    """
    split = split_clips([c.name for c in clips], [c.source for c in clips],
                        [c.kind for c in clips], every, heldout_sources)  # fmt: skip
    groups: dict[str, list] = {}
    for c, s in zip(clips, split, strict=True):
        groups.setdefault(c.joint_map.name, []).append((c, s))
    weights, which = [], {}

    def learn(train, scored) -> None:
        reg = regressor_from_clips(model, train, LIMB_ORDER, frames, seed)
        weights.append(reg.weights)
        which.update({(c.source, c.name): len(weights) - 1 for c in scored})

    for members in groups.values():
        train = [c for c, s in members if s == "train"]
        held = [c for c, s in members if s == "heldout"]
        if train:
            learn(train, held)
            continue
        ordered = sorted(held, key=lambda c: (c.name, c.source))
        for f in range(min(REGRESSOR_FOLDS, len(ordered))):
            fold = ordered[f::REGRESSOR_FOLDS]
            rest = [c for c in ordered if c not in fold]
            if rest:
                learn(rest, fold)
    if not weights:
        return torch.zeros(0, len(LIMB_ORDER), model.v_template.shape[0], dtype=torch.float64), {}
    return torch.as_tensor(np.stack(weights)), which


def heldout_frames(clips, n: int, seed: int, every: int, heldout_sources) -> list:
    """Sub-clips holding ``n`` frames of the held-out clips: half from the positions clips,
    half from the BVH clips (all from one kind when the other has none), visiting the clips of
    a kind in turn and drawing a frame of each at random without replacement."""
    split = split_clips([c.name for c in clips], [c.source for c in clips],
                        [c.kind for c in clips], every, heldout_sources)  # fmt: skip
    held = [c for c, s in zip(clips, split, strict=True) if s == "heldout"]
    kinds = sorted({c.kind for c in held})
    if not kinds:
        raise SystemExit("no held-out clips in the sources")
    rng = np.random.default_rng(seed)
    share = {k: n // len(kinds) + (i < n % len(kinds)) for i, k in enumerate(kinds)}
    picked: dict[int, list[int]] = {}
    for kind in kinds:
        group = sorted(
            (i for i, c in enumerate(held) if c.kind == kind), key=lambda i: held[i].name
        )
        left = {i: list(rng.permutation(len(held[i].positions))) for i in group}
        k = 0
        while sum(len(picked.get(i, [])) for i in group) < share[kind]:
            i = group[k % len(group)]
            if left[i]:
                picked.setdefault(i, []).append(int(left[i].pop()))
            k += 1
            if not any(left.values()):
                break
    out = []
    for i, frames in sorted(picked.items()):
        c = held[i]
        f = np.sort(frames)
        out.append(dataclasses.replace(c, positions=c.positions[f], frames=c.frames[f]))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sources", nargs="+", default=list(DEFAULT_SOURCES),
                    help="motion-capture sources (default: ../shared/mocap)")  # fmt: skip
    ap.add_argument("--heldout-every", type=int, default=5, help="split rule (build_priors)")
    ap.add_argument("--heldout-source", action="append", default=None,
                    help="sources held out whole (default: cmu_bvh)")  # fmt: skip
    ap.add_argument("--n", type=int, default=100, help="poses (default: %(default)s)")
    ap.add_argument("--seed", type=int, default=0, help="pose and camera draw")
    ap.add_argument("--batch", type=int, default=30, help="fits per batch")
    ap.add_argument("--layouts", default=",".join(INPUTS), help="inputs to fit (comma list)")
    ap.add_argument("--human-model", default="builtin_human", help="human model spec or file")
    ap.add_argument("--human-pose-prior", default=None, help="pose prior file for the fitter")
    ap.add_argument("--tilt-deg", default="0,25",
                    help="downward tilt range of the cameras, degrees (LO,HI)")  # fmt: skip
    ap.add_argument(
        "--truth-shape",
        choices=("fitted", "mean"),
        default="fitted",
        help="truth body shape: fitted per clip to the mocap limbs, or the mean",
    )
    ap.add_argument("--regressor-frames", type=int, default=1500,
                    help="training frames of each skeleton joint regressor (0: no regressed "
                         "scores; default: %(default)s)")  # fmt: skip
    ap.add_argument("--threads", type=int, default=1, help="torch threads")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="FitConfig setting for the fits, repeatable (e.g. "
                         "human.exemplar_starts=0)")  # fmt: skip
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    t_start = time.perf_counter()
    held_src = tuple(args.heldout_source or ("cmu_bvh",))
    model = BodyModel(load_model(args.human_model), torch.float32)
    all_clips = load_sources(args.sources)
    clips = heldout_frames(all_clips, args.n, args.seed, args.heldout_every, held_src)
    ds = retarget_clips(clips, model, RetargetConfig(), every=0)
    t_retarget = time.perf_counter() - t_start
    reg_w = None
    if args.regressor_frames > 0:
        reg_w, which = skeleton_regressors(model, all_clips, args.heldout_every, held_src,
                                           args.regressor_frames, args.seed)  # fmt: skip
        keys = [
            (str(s), str(c))
            for s, c in zip(
                ds["clip_sources"][ds["clip"]], ds["clip_names"][ds["clip"]], strict=True
            )
        ]
        lacking = sorted({c for k in keys if k not in which for c in k[1:]})
        if lacking:  # a skeleton with a single clip and no train clips: nothing to learn from
            print(f"no regressed scores: no other clip of the skeleton of {lacking}")
            reg_w = None
        else:
            reg_w = reg_w[torch.as_tensor([which[k] for k in keys])]  # (n,12,V)
    t_regress = time.perf_counter() - t_start - t_retarget
    limbs = [model.joint_names.index(n) for n in LIMB_ORDER]
    pose = torch.as_tensor(ds["poses"], dtype=torch.float64)
    mocap = torch.as_tensor(ds["source_points"][:, limbs], dtype=torch.float64)  # source frame
    kind = ds["clip_kinds"][ds["clip"]]
    n = len(pose)
    limb_w = np.zeros(model.num_joints)
    limb_w[limbs] = 1.0
    betas = torch.zeros(n, model.num_betas, dtype=torch.float64)
    if args.truth_shape == "fitted":
        per_clip = fit_clip_betas(model, ds["poses"], ds["source_points"], limb_w, ds["clip"])
        betas = torch.as_tensor(per_clip[ds["clip"]])
    no_verts = torch.zeros(0, dtype=torch.long)
    with torch.no_grad():
        mean_j = model(pose=pose.float(), vertex_ids=no_verts).joints[:, limbs].double()
        truth_j = model(betas.float(), pose.float(), vertex_ids=no_verts).joints[:, limbs]
    floor_mean = pa_mpjpe(mean_j, mocap) * 1000
    floor = pa_mpjpe(truth_j.double(), mocap) * 1000
    if reg_w is not None:
        with torch.no_grad():
            truth_v = model(betas.float(), pose.float()).vertices.double()
        floor_reg = pa_mpjpe(_regress(reg_w, truth_v), mocap) * 1000
    gen = torch.Generator().manual_seed(10_000 + args.seed)
    tilt = tuple(float(t) for t in args.tilt_deg.split(","))
    rot, dist = look_down_cameras(n, gen, tilt)
    mocap_cam = torch.einsum("bij,bkj->bki", rot, mocap)
    shape, limits, pose_prior = model_priors(model, None, args.human_pose_prior)
    cfg = apply_overrides(dataclasses.replace(FitConfig(), silhouette_iterations=0), args.set)
    fitter = BodyFitter(model, cfg, shape, limits, pose_prior)
    lines = [
        run_header(
            f"bench_human_mocap n={n} seed={args.seed} model={model.name} "
            f"pose_prior={args.human_pose_prior or 'default'} set={','.join(args.set) or '-'} "
            f"image={IMAGE_SIZE[1]}x"
            f"{IMAGE_SIZE[0]} noise={NOISE_PX}px yaw=uniform tilt={tilt[0]:g}-{tilt[1]:g}deg "
            "dist=3-8m f=1.5max(H,W)"
        ),
        f"poses: {n} held-out frames ({int((kind == 'positions').sum())} positions-npz, "
        f"{int((kind == 'bvh').sum())} BVH) from {len(ds['clip_names'])} clips; retargeting "
        f"{t_retarget:.1f} s",
        f"floor (truth body vs mocap, 12 limb joints, PA; truth shape {args.truth_shape}): mean "
        f"{floor.mean():.1f} median {floor.median():.1f} mm (mean shape: mean "
        f"{floor_mean.mean():.1f} median {floor_mean.median():.1f} mm)",
    ]
    if reg_w is not None:
        lines.append(
            f"floor with the limb joints regressed onto the mocap skeleton ({len(which)} held-out "
            f"clips, {args.regressor_frames} training frames per regressor, "
            f"{t_regress:.0f} s): mean {floor_reg.mean():.1f} median {floor_reg.median():.1f} mm "
            f"(by source: {_by_kind(floor_reg, kind)})"
        )
    for name in [s for s in args.layouts.split(",") if s]:
        layout, keep = INPUTS[name]
        obs, truth, _ = observe_posed_bodies(
            model, pose, layout, rot, dist, torch.Generator().manual_seed(20_000 + args.seed),
            IMAGE_SIZE, noise_px=NOISE_PX, keep=keep, betas=betas,
        )  # fmt: skip
        if name.endswith("-mocap"):  # the mocap's root on the optical axis at the distance
            at = torch.stack([torch.zeros_like(dist), torch.zeros_like(dist), dist], -1)
            obs = observe_points(
                mocap_cam + at[:, None], layout, LIMB_ORDER,
                torch.Generator().manual_seed(20_000 + args.seed), IMAGE_SIZE, noise_px=NOISE_PX,
            )  # fmt: skip
        t0 = time.perf_counter()
        fit_j, fit_r, kp_err = [], [], []
        for s in range(0, n, args.batch):
            idx = torch.arange(s, min(n, s + args.batch))
            out = fitter.fit(obs.index(idx))
            fit_j.append(out.joints_3d[:, limbs].double())
            kp_err += [q.kp_err_px for q in out.quality]
            if reg_w is not None:
                p = out.params
                with torch.no_grad():
                    v = model(p.betas.float(), p.pose.float(), p.transl.float()).vertices
                fit_r.append(_regress(reg_w[idx], v.double()))
        dt = time.perf_counter() - t0
        fit_j = torch.cat(fit_j)
        with torch.no_grad():
            tb = model(truth.betas.float(), truth.pose.float(), truth.transl.float(),
                       vertex_ids=no_verts)  # fmt: skip
        err = pa_mpjpe(fit_j, mocap_cam) * 1000
        err_truth = pa_mpjpe(fit_j, tb.joints[:, limbs].double()) * 1000
        flips = facing_flips(fit_j, mocap_cam).double()
        tilt = trunk_tilt_deg(fit_j, mocap_cam)
        per_kind = _by_kind(err, kind)
        regressed = ""
        if reg_w is not None:
            err_r = pa_mpjpe(torch.cat(fit_r), mocap_cam) * 1000
            by = _by_kind(err_r, kind)
            regressed = (f"; regressed onto the mocap skeleton mean {err_r.mean():.1f} median "
                         f"{err_r.median():.1f} mm (by source: {by})")  # fmt: skip
        lines.append(
            f"{name} ({layout}, {int(obs.confidence[0].gt(0).sum())} keypoints labelled of "
            f"{obs.confidence.shape[1]}): PA-MPJPE vs mocap mean {err.mean():.1f} median "
            f"{err.median():.1f} mm (by source: {per_kind}){regressed}; vs truth body mean "
            f"{err_truth.mean():.1f} median {err_truth.median():.1f} mm; flips "
            f"{flips.mean() * 100:.1f}% ({int(flips.sum())}/{n}); trunk tilt vs mocap (camera "
            f"frame, not aligned) mean {tilt.mean():.1f} median {tilt.median():.1f} deg, >15 deg "
            f"{(tilt > 15).double().mean() * 100:.0f}%; kp err "
            f"{np.nanmean(kp_err):.2f} px; {dt / n:.3f} s/pose (batch {args.batch})"
        )
    lines.append(f"total {time.perf_counter() - t_start:.0f} s")
    append_results("human_mocap.txt", lines)


def _regress(weights: torch.Tensor, vertices: torch.Tensor) -> torch.Tensor:
    """(n,12,3) limb joints of (n,V,3) vertices under per-pose regressors (n,12,V)."""
    return torch.einsum("nkv,nvc->nkc", weights, vertices)


def _by_kind(err: torch.Tensor, kind: np.ndarray) -> str:
    """Mean error per source kind (positions npz, BVH)."""
    return "; ".join(f"{k} {err[torch.as_tensor(kind == k)].mean():.1f}"
                     for k in ("positions", "bvh") if (kind == k).any())  # fmt: skip


if __name__ == "__main__":
    main()
