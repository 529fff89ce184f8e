"""Learned (regressor) initialisation against keypoint-only initialisation.

Usage:
    python bench/bench_init.py [--cases 96] [--checkpoint PATH] [--threads 1] [--no-real]

Synthetic held-out scenes are rendered like the regressor's training data (painted bodies over
random backgrounds, `regressor.data.render_synthetic_pool`, a seed no training run uses) at
256 px with full-resolution masks; the fitter gets the keypoints with 2 px noise and the masks.
Each scene is fitted three ways: from the regressor's prediction competing with the yaw
hypotheses (the fit.py default), from the regressor's prediction alone (no hypotheses:
``FitConfig(init_with_hypotheses=False)``) and from keypoints alone. Reported per class: the
regressor's own error, the fitted error (PA-MPJPE for humans, PA-MPVPE / body length for
quadrupeds), IoU, flips (fitted body facing > 90 degrees away from the truth), optimiser
iterations, how often the regressor's start won the hypothesis selection, and time. With
../shared present the StanfordExtra sample is fitted both ways too (ear tips, tail end and
chin held out).

Appends to bench/results/init.txt.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch
from timing import append_results, run_header  # bench/timing.py (on sys.path when run)

from bodymodels import BodyModel, load_model
from bodymodels.layouts import get_layout
from bodymodels.rotations import axis_angle_to_matrix
from fitting import BodyFitter, FitConfig, Observations
from fitting.defaults import default_priors
from fitting.metrics import pa_mpjpe, pa_mpvpe
from regressor.data import LAYOUT_NAMES, render_synthetic_pool
from regressor.initializer import DEFAULT_CHECKPOINT, RegressorInitializer
from regressor.model import is_human_class

ROOT = Path(__file__).resolve().parents[1]
SEED = 987_654  # held out: training pools use small seeds
SIZE = 256
NOISE_PX = 2.0


def forward_axis(pose_root: torch.Tensor) -> torch.Tensor:
    return axis_angle_to_matrix(pose_root.double())[..., :, 2]


def fit_group(model, fitter, pool, idx, layout, preds, class_index, gen):
    """Fit the scenes ``idx`` (one body class and layout) from the regressor and from keypoints."""
    k = get_layout(layout).num_keypoints
    kp = (pool["keypoints"][idx, :k].double() + 1.0) * (SIZE / 2)
    kp = kp + torch.randn(kp.shape, generator=gen, dtype=torch.float64) * NOISE_PX
    conf = pool["kp_vis"][idx, :k].double()
    masks = [pool["mask"][i].numpy() > 0.5 for i in idx.tolist()]
    boxes = []
    for m in masks:
        ys, xs = np.nonzero(m)
        boxes.append([xs.min(), ys.min(), xs.max() - xs.min() + 1, ys.max() - ys.min() + 1])
    obs = Observations(
        layout=layout, keypoints=kp, confidence=conf,
        image_size=torch.tensor([[SIZE, SIZE]] * len(idx), dtype=torch.float64),
        bbox=torch.tensor(boxes, dtype=torch.float64), masks=masks,
        focal=torch.full((len(idx),), 1.5 * SIZE, dtype=torch.float64),
        class_index=class_index,
    )  # fmt: skip
    body = model.body_class
    init = [preds[i].params_for(body) for i in idx.tolist()]
    init = type(init[0])(
        *(torch.cat([getattr(p, f) for p in init]) for f in ("betas", "pose", "transl", "focal"))
    )
    nj, ns = model.num_joints, model.num_betas
    truth_pose = pool["gt_pose"][idx, :nj].double()
    truth_betas = pool["gt_betas"][idx, :ns].double()
    with torch.no_grad():
        truth = model(truth_betas.float(), truth_pose.float())
        rest = model(truth_betas.float())

    def error(betas, pose):
        with torch.no_grad():
            out = model(betas.float(), pose.float())
        if body == "human":
            return pa_mpjpe(out.joints[:, :22].double(), truth.joints[:, :22].double()) * 1000
        length = (rest.vertices[..., 2].amax(1) - rest.vertices[..., 2].amin(1)).double()
        return pa_mpvpe(out.vertices.double(), truth.vertices.double()) / length * 100

    rows = {"regressor alone": dict(err=error(init.betas, init.pose))}
    fwd_t = forward_axis(truth_pose[:, 0])
    rows["regressor alone"]["flip"] = (forward_axis(init.pose[:, 0]) * fwd_t).sum(-1) < 0
    only = BodyFitter(model, FitConfig(init_with_hypotheses=False), fitter.shape_prior,
                      fitter.joint_limits)  # fmt: skip
    runs = (("fit from regressor", fitter, init), ("regressor start only", only, init),
            ("fit from keypoints", fitter, None))  # fmt: skip
    for name, f, start in runs:
        t0 = time.perf_counter()
        out = f.fit(obs, init=start)
        dt = time.perf_counter() - t0
        q = out.quality
        rows[name] = dict(
            err=error(out.params.betas, out.params.pose),
            flip=(forward_axis(out.params.pose[:, 0]) * fwd_t).sum(-1) < 0,
            iou=torch.tensor([x.iou for x in q]),
            iters=torch.tensor([float(x.iterations) for x in q]),
            won=torch.tensor([x.hypothesis == 0 for x in q]) if f is fitter and start else None,
            time=dt / len(idx),
        )
    return rows


def synthetic(args, lines):
    human = BodyModel(load_model("builtin_human"), torch.float32)
    quad = BodyModel(load_model("builtin_quadruped"), torch.float32)
    models = {"human": human, "quadruped": quad}
    priors = {k: default_priors(m) for k, m in models.items()}
    reg = RegressorInitializer(args.checkpoint)
    classes = reg.class_names
    t0 = time.perf_counter()
    pool = render_synthetic_pool(
        models, classes, args.cases, SIZE, mask_size=SIZE, seed=SEED,
        shape_prior=priors["quadruped"][0], limits={k: p[1] for k, p in priors.items()},
    )  # fmt: skip
    lines.append(f"rendered {args.cases} scenes in {time.perf_counter() - t0:.0f} s")
    images = [(pool["image"][i].permute(1, 2, 0).numpy() * 255).astype(np.uint8)
              for i in range(args.cases)]  # fmt: skip
    boxes = []
    for i in range(args.cases):
        ys, xs = np.nonzero(pool["mask"][i].numpy() > 0.5)
        boxes.append((xs.min(), ys.min(), xs.max() - xs.min() + 1, ys.max() - ys.min() + 1))
    t0 = time.perf_counter()
    preds = reg.predict_images(images, boxes)
    t_reg = (time.perf_counter() - t0) / args.cases
    true_cls = [classes[int(c)] for c in pool["class_index"]]
    acc = np.mean([p.class_name == c for p, c in zip(preds, true_cls, strict=True)])
    lines.append(f"regressor {reg.path.name}: {t_reg * 1000:.0f} ms/crop, class accuracy "
                 f"{acc * 100:.1f}%")  # fmt: skip
    gen = torch.Generator().manual_seed(1)
    layouts = pool["layout_id"]
    for body, model in models.items():
        sp, lim = priors[body]
        fitter = BodyFitter(model, FitConfig(), sp, lim)
        for lid in sorted(set(layouts.tolist())):
            layout = LAYOUT_NAMES[lid]
            sel = [i for i in range(args.cases) if int(layouts[i]) == lid
                   and is_human_class(true_cls[i]) == (body == "human")]  # fmt: skip
            if not sel:
                continue
            idx = torch.tensor(sel)
            cidx = None
            if sp is not None:
                cidx = torch.tensor([sp.class_index(true_cls[i]) for i in sel])
            rows = fit_group(model, fitter, pool, idx, layout, preds, cidx, gen)
            unit = "PA-MPJPE mm" if body == "human" else "PA-MPVPE % body length"
            fams = sorted({true_cls[i] for i in sel})
            lines.append(f"{body} {'/'.join(fams)} ({layout}), {len(sel)} scenes, {unit}:")
            for name, r in rows.items():
                s = (
                    f"  {name:20s} error mean {r['err'].mean():6.2f} median "
                    f"{r['err'].median():6.2f}; flips {r['flip'].double().mean() * 100:4.1f}%"
                )
                if "iou" in r:
                    s += (
                        f"; IoU {r['iou'].mean():.3f}; iterations {r['iters'].mean():.0f}; "
                        f"{r['time']:.2f} s/scene"
                    )
                if r.get("won") is not None:
                    s += f"; regressor start chosen {r['won'].double().mean() * 100:.0f}%"
                lines.append(s)  # fmt: skip


def real(args, lines):
    from fitting.run import RunConfig, run_fit
    from regressor.hooks import FitInitializer

    ann = ROOT.parent / "shared" / "data" / "stanford_extra_sample"
    ann = ann / "StanfordExtra_sample_dev.json"
    if not ann.is_file():
        lines.append("StanfordExtra sample not found (../shared): skipped")
        return
    hold = ("tail_end", "chin", "left_ear_tip", "right_ear_tip")
    import tempfile

    for name, init in (("regressor", FitInitializer(args.checkpoint)), ("keypoints", None)):
        with tempfile.TemporaryDirectory() as d:
            cfg = RunConfig(mimic=False, overlays=False, mesh_formats=(), holdout=hold)
            t0 = time.perf_counter()
            s = run_fit(ann, Path(d), cfg=cfg, progress=False, initializer=init)
            dt = time.perf_counter() - t0
        ok = [r for r in s.records if r["status"] == "ok"]
        it = np.mean([r["quality"]["iterations"] for r in ok]) if ok and "quality" in ok[0] \
            else float("nan")  # fmt: skip
        won = np.mean([r["quality"]["hypothesis"] == 0 for r in ok]) if init else float("nan")
        a = s.aggregate
        lines.append(
            f"StanfordExtra sample, init {name}: IoU {a['iou']:.3f}, PCK@0.15 {a['pck@0.15']:.3f},"
            f" held-out PCK@0.15 {a['holdout_pck@0.15']:.3f}; iterations {it:.0f};"
            f" regressor start chosen {won * 100:.0f}%; {dt:.1f} s for {len(ok)} dogs"
        )


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--cases", type=int, default=96)
    ap.add_argument("--checkpoint", default=str(DEFAULT_CHECKPOINT))
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--no-real", action="store_true", help="skip the StanfordExtra sample")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    lines = [run_header(f"checkpoint={args.checkpoint}")]
    synthetic(args, lines)
    if not args.no_real:
        real(args, lines)
    append_results("init.txt", lines)


if __name__ == "__main__":
    main()
