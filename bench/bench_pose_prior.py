"""Real dogs with a pose prior learned from the other dogs, leave-one-out.

Usage:
    python bench/bench_pose_prior.py [--joints LEar,REar --keypoints left_ear_tip,right_ear_tip]
                                     [--annotations FILE --images DIR]

The StanfordExtra sample's protocol (tail end, chin and ear tips held out and only evaluated,
PCK@0.15 with sqrt(mask area)) run three ways on the same dogs:

1. **default**: ``scripts/fit.py``'s defaults (the L2 pose prior on every joint);
2. **poses of full-keypoint fits**: every dog is fitted with all its keypoints; for each dog a
   Gaussian over ``--joints`` is fitted (``priors.build.fit_pose_prior``) to the *other* dogs'
   fitted rotations, and the dog is fitted with its keypoints held out and that prior
   (``RunConfig.quadruped_pose_prior``);
3. **part prior learned from held-out fits** (:func:`fitting.part_prior.learn_part_prior`, run
   on the *other* dogs only): their held-out fits' part joints are fitted to the held-out
   ``--keypoints`` (everything else fixed) and a per-joint Gaussian is taken over those
   rotations (round 1); round 2 refits them with that prior and relearns it.

No dog's own held-out keypoints reach its prior. Writes per-keypoint hits, the per-image mean
held-out PCK (``scripts/fit.py``'s figure) and the priors' means to
bench/results/pose_prior.txt (appended).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from timing import append_results, run_header  # bench/timing.py

from bodymodels import BodyModel, load_model
from bodymodels.layouts import get_layout
from fitting.metrics import pck, pck_norm_mask_area
from fitting.part_prior import PartConfig, learn_part_prior, resolve_part_joints
from fitting.readers import read_annotations
from fitting.run import RunConfig, run_fit
from priors.build_pose import fit_pose_prior, poses_from_fit_results
from priors.io import load_prior_record, save_prior

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT.parent / "shared" / "data" / "stanford_extra_sample"
HELD_OUT = ("tail_end", "chin", "left_ear_tip", "right_ear_tip")  # the protocol


def held_out_hits(records: dict[str, dict], insts, layout: str) -> dict[str, list[bool]]:
    """Per held-out keypoint, whether each labelled one is a PCK@0.15 hit (sqrt mask area,
    :mod:`fitting.metrics`); a failed fit misses all of its labelled ones."""
    idx = [get_layout(layout).names.index(n) for n in HELD_OUT]
    hits: dict[str, list[bool]] = {n: [] for n in HELD_OUT}
    for inst in insts:
        rec = records[inst.id]
        labelled = torch.as_tensor(inst.confidence[idx] > 0)[None]
        if rec.get("status") == "ok":
            pred = torch.as_tensor(rec["keypoints_2d"], dtype=torch.float64)[None, idx]
            gt = torch.tensor(inst.keypoints, dtype=torch.float64)[None, idx]
            norm = pck_norm_mask_area(torch.as_tensor(inst.mask.load())[None])
            one = [
                pck(pred[:, [j]], gt[:, [j]], labelled[:, [j]], 0.15, norm) for j in range(len(idx))
            ]
        for j, n in enumerate(HELD_OUT):
            if labelled[0, j]:
                hits[n].append(rec.get("status") == "ok" and bool(one[j][0] == 1))
    return hits


def summarise(label: str, records: dict[str, dict], insts, layout: str) -> str:
    hits = held_out_hits(records, insts, layout)
    per_image = [
        records[i.id]["metrics"].get("holdout_pck@0.15")
        for i in insts
        if records[i.id].get("status") == "ok"
    ]
    pooled = sum(sum(v) for v in hits.values()) / max(1, sum(len(v) for v in hits.values()))
    parts = ", ".join(f"{n} {sum(v)}/{len(v)}" for n, v in hits.items())
    ious = [records[i.id]["metrics"].get("iou") for i in insts if records[i.id]["status"] == "ok"]
    return (
        f"{label}: held-out PCK@0.15 per-image mean {np.nanmean(per_image):.3f}, pooled "
        f"{pooled:.3f} ({parts}); IoU {np.nanmean(ious):.3f}"
    )


def fit_records(annotations: Path, images: Path, out: Path, cfg: RunConfig) -> dict[str, dict]:
    summary = run_fit(annotations, out, images, cfg, progress=False)
    return {r["id"]: r for r in summary.records}


def leave_one_out(insts, records_in, images, tmp: Path, name: str, cfg: RunConfig, prior_of):
    """Fit every dog alone with its keypoints held out and the prior ``prior_of(inst)`` (a
    :class:`~priors.io.PriorRecord` learned without that dog)."""
    out: dict[str, dict] = {}
    for k, inst in enumerate(insts):
        prior = tmp / f"{name}_{k}.npz"
        save_prior(prior, prior_of(inst))
        one = tmp / f"{name}_{k}.json"
        one.write_text(json.dumps([records_in[inst.source.index]]))
        run = dataclasses.replace(cfg, quadruped_pose_prior=str(prior))
        out.update(fit_records(one, images, tmp / name, run))
    return out


def reuse_fits(src: Path, dst: Path, leave_out: str) -> None:
    """Copy the default held-out fits but ``leave_out``'s into a learning round's folder:
    they are the fits round 1 would make (same settings), so run_fit skips them."""
    dst.mkdir(parents=True, exist_ok=True)
    for f in src.iterdir():
        if f.stem != leave_out and f.suffix in (".json", ".npz"):
            shutil.copy2(f, dst / f.name)


def means_text(rec, names) -> str:
    m = rec.means[0, 0]
    return "; ".join(
        f"{names[j]} {np.round(m[3 * i : 3 * i + 3], 3).tolist()}"
        for i, j in enumerate(rec.joints.tolist())
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--annotations", default=str(SAMPLE / "StanfordExtra_sample_dev.json"))
    ap.add_argument("--images", default=str(SAMPLE / "images"))
    ap.add_argument("--joints", default="LEar,REar", help="joints of the learned prior")
    ap.add_argument(
        "--keypoints",
        default="left_ear_tip,right_ear_tip",
        help="the held-out keypoints those joints are fitted to (part rotations)",
    )
    ap.add_argument("--rounds", type=int, default=2, help="learning rounds of the part prior")
    args = ap.parse_args()
    torch.set_num_threads(1)  # as RunConfig.threads (the header reports it)
    ann_path, images = Path(args.annotations), Path(args.images)
    if not ann_path.is_file():
        raise SystemExit(f"{ann_path} not found (the StanfordExtra sample lives in ../shared)")
    records_in = json.loads(ann_path.read_text())
    insts, _ = read_annotations(ann_path, images, errors="collect")
    layout = insts[0].layout
    model = BodyModel(load_model("builtin_quadruped"), torch.float64)
    names = list(model.joint_names)
    joints = resolve_part_joints(model, args.joints.split(","))
    base = RunConfig(quadruped_model="builtin_quadruped", overlays=False, mesh_formats=())
    held = dataclasses.replace(base, holdout=HELD_OUT)
    lines = [
        run_header(
            f"joints={args.joints} keypoints={args.keypoints} rounds={args.rounds} "
            f"dogs={len(insts)}"
        )
    ]
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        default = fit_records(ann_path, images, tmp / "default", held)
        # (a) poses of fits with every keypoint
        fit_records(ann_path, images, tmp / "full", base)
        poses, ids, _, _ = poses_from_fit_results(tmp / "full" / "instances", None, model.name)

        def from_full(inst):
            rows = [i for i, sid in enumerate(ids) if sid != inst.id]
            return fit_pose_prior(poses[rows], joints, None, names, model.kind, model.name)

        full = leave_one_out(insts, records_in, images, tmp, "full_loo", held, from_full)
        # (b) part priors learned with fitting.part_prior.learn_part_prior, without the dog
        kps = args.keypoints.split(",")
        learned = {}  # dog id -> (round-1 prior, round-2 prior)
        for k, inst in enumerate(insts):
            others = [r for r, x in zip(records_in, insts, strict=True) if x.id != inst.id]
            train = tmp / f"train_{k}.json"
            train.write_text(json.dumps(others))
            work = tmp / f"learn_{k}"
            reuse_fits(tmp / "default" / "instances", work / "round1" / "instances", inst.id)
            rec2, _ = learn_part_prior(
                train, work, joints, kps, held, images, PartConfig(rounds=args.rounds)
            )
            learned[inst.id] = (load_prior_record(work / "round1" / "part_prior.npz"), rec2)
        parts = {
            r: leave_one_out(
                insts,
                records_in,
                images,
                tmp,
                f"part{r}",
                held,
                lambda inst, r=r: learned[inst.id][r - 1],
            )  # fmt: skip
            for r in sorted({1, args.rounds})
        }
        all_full = fit_pose_prior(poses, joints, None, names)
    lines.append(summarise("default (L2 pose prior)", default, insts, layout))
    lines.append(summarise("poses of full-keypoint fits, leave-one-out", full, insts, layout))
    lines.append(f"  prior means over all dogs (rad): {means_text(all_full, names)}")
    for r, recs in parts.items():
        label = f"part prior learned from held-out fits, {r} round(s), leave-one-out"
        lines.append(summarise(label, recs, insts, layout))
        lines.append(f"  prior means without the first dog (rad): "
                     f"{means_text(learned[insts[0].id][r - 1], names)}")  # fmt: skip
    lines.append(f"  total {time.perf_counter() - t0:.1f} s")
    append_results("pose_prior.txt", lines)


if __name__ == "__main__":
    main()
