"""DeMR regressor: architecture, losses, training loop, checkpoints, initialiser (CPU, fast)."""

from __future__ import annotations

import dataclasses
import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.data import default_collate

from bodymodels import BodyModel, load_model
from fitting.camera import project_perspective, project_weak_perspective
from regressor.backbone import build_backbone, load_backbone_weights
from regressor.data import SyntheticPool, crop_geometry, paint_mesh, render_synthetic_pool
from regressor.losses import DeMRLoss, LossConfig, project_branch
from regressor.model import CSBN, DeMRNet, ModelConfig, count_parameters
from regressor.train import (
    TrainConfig,
    apply_ablation,
    build_loss,
    load_checkpoint,
    load_regressor,
    save_checkpoint,
)

ROOT = Path(__file__).resolve().parents[1]
CLASSES = ("human", "dog", "horse", "cow")


@pytest.fixture(scope="module")
def models():
    return BodyModel(load_model("builtin_human")), BodyModel(load_model("builtin_quadruped"))


def tiny_cfg(**kw) -> ModelConfig:
    base = dict(backbone="resnet18", width=8, input_size=64, head_hidden=64, dropout=0.0)
    base.update(kw)
    return ModelConfig(**base)


def _tiny_checkpoint(path, h, a):
    """An untrained tiny network saved as a training checkpoint at ``path``."""
    cfg = TrainConfig(model=tiny_cfg())
    save_checkpoint(
        path,
        {
            "config": dataclasses.asdict(cfg),
            "model": DeMRNet(cfg.model, h, a).state_dict(),
            "step": 0,
        },
    )
    return path


@pytest.fixture(scope="module")
def batch(models):
    h, a = models
    pool = render_synthetic_pool({"human": h, "quadruped": a}, CLASSES, 8, 64, 32, seed=3)
    ds = SyntheticPool(pool)
    return default_collate([ds[i] for i in range(len(ds))])


def test_backbone_parameter_counts_match_torchvision():
    # torchvision totals minus the 1000-way fc layer
    expected = {
        "resnet18": 11_689_512 - 513_000,
        "resnet34": 21_797_672 - 513_000,
        "resnet50": 25_557_032 - 2_049_000,
    }
    for name, n in expected.items():
        with torch.device("meta"):
            net = build_backbone(name)
        assert count_parameters(net) == n
    with torch.device("meta"):
        assert build_backbone("resnet50").feature_dim == 2048
    with pytest.raises(ValueError):
        build_backbone("resnet101")


def test_resnet50_demr_near_paper_size(models):
    h, a = models
    with torch.device("meta"):
        net = DeMRNet(ModelConfig(), h, a)
    trunk_smpl = count_parameters(net.backbone) + count_parameters(net.human_head)
    total = count_parameters(net)
    assert 26e6 < trunk_smpl < 28e6  # HMR's 27M
    assert 29e6 < total < 33e6  # paper: 27M + 5M


def test_forward_shapes(models):
    h, a = models
    net = DeMRNet(tiny_cfg(), h, a)
    out = net(torch.rand(3, 3, 64, 64), torch.tensor([True, False, True]))
    assert out.human.rotmats.shape == (3, h.num_joints, 3, 3)
    assert out.animal.rotmats.shape == (3, a.num_joints, 3, 3)
    assert out.human.betas.shape == (3, h.num_betas)
    assert out.animal.betas.shape == (3, a.num_betas)
    assert out.human.cam.shape == out.animal.cam.shape == (3, 3)
    assert out.logits.shape == (3, len(CLASSES))
    r = out.human.rotmats
    eye = torch.eye(3).expand_as(r)
    assert torch.allclose(r @ r.transpose(-1, -2), eye, atol=1e-4)


def test_backbone_weight_loading_maps_torchvision_keys(tmp_path):
    src = build_backbone("resnet18", 8)
    sd = {f"module.{k}": v.clone() + 1 for k, v in src.state_dict().items()}
    sd["fc.weight"] = torch.zeros(1000, 64)
    path = tmp_path / "w.pt"
    torch.save({"state_dict": sd}, path)
    dst = build_backbone("resnet18", 8)
    assert load_backbone_weights(dst, path) == []
    assert torch.equal(dst.conv1.weight, src.conv1.weight + 1)
    with pytest.raises(ValueError, match="shape"):
        load_backbone_weights(build_backbone("resnet18", 16), path)


def test_csbn_keeps_separate_statistics(models):
    bn = CSBN(4, momentum=1.0)
    x = torch.cat([torch.randn(6, 4) + 5, torch.randn(6, 4) - 5])
    sel = torch.tensor([True] * 6 + [False] * 6)
    bn.train()
    y = bn(x, sel)
    assert torch.allclose(bn.running_mean, x[:6].mean(0), atol=1e-5)
    assert y[:6].mean().abs() < 1e-4  # the selected class is normalised to zero mean
    assert y[6:].mean() < -3  # the other class keeps its offset under these statistics
    h, a = models
    net = DeMRNet(tiny_cfg(), h, a)
    net.train()
    is_h = torch.tensor([True, True, False, False])
    imgs = torch.cat([torch.ones(2, 3, 64, 64), torch.zeros(2, 3, 64, 64)])
    net(imgs, is_h)
    assert not torch.allclose(net.bn_human.running_mean, net.bn_animal.running_mean)
    naive = DeMRNet(tiny_cfg(csbn=False), h, a)
    assert not hasattr(naive, "bn_human") and hasattr(naive, "bn_shared")


def test_training_steps_decrease_loss(models, batch):
    torch.manual_seed(0)
    h, a = models
    cfg = apply_ablation(TrainConfig(model=tiny_cfg()))
    net = DeMRNet(cfg.model, h, a)
    loss_fn = build_loss(cfg, h, a)
    opt = torch.optim.AdamW(net.parameters(), lr=1e-3)
    losses = []
    for _ in range(5):
        total, comp = loss_fn(net(batch["image"], batch["is_human"]), batch)
        opt.zero_grad()
        total.backward()
        opt.step()
        losses.append(float(total.detach()))
    assert all(math.isfinite(v) for v in losses)
    assert losses[-1] < losses[0]
    assert comp["sub_h"] > 0 and comp["sub_a"] > 0 and comp["sil"] > 0


def test_loss_terms_follow_switches(models, batch):
    h, a = models
    net = DeMRNet(tiny_cfg(), h, a).eval()
    pred = net(batch["image"])
    base = build_loss(apply_ablation(TrainConfig(model=tiny_cfg())), h, a)
    _, comp = base(pred, batch)
    naive = build_loss(apply_ablation(TrainConfig(model=tiny_cfg(), ablation="naive")), h, a)
    _, comp0 = naive(pred, batch)
    assert comp0["sub_h"] == 0 and comp0["sub_a"] == 0
    assert comp0["full_h"] == pytest.approx(comp["full_h"])
    # class-selective prior: relabelling the animals changes L_sh^a
    b2 = dict(batch)
    cls = batch["class_index"].clone()
    cls[~batch["is_human"]] = (cls[~batch["is_human"]] % 3) + 1
    b2["class_index"] = cls
    _, comp2 = base(pred, b2)
    assert comp2["shape_a"] != pytest.approx(comp["shape_a"])
    # the full keypoint loss is zero when the targets are the model's own projections
    out_h, kps = project_branch(h, pred.human, ["coco17"])
    b3 = dict(batch)
    kp = batch["keypoints"].clone()
    kp[:, :17] = kps["coco17"].detach()
    b3["keypoints"] = kp
    loss = DeMRLoss(LossConfig(), h, a, CLASSES)
    _, comp3 = loss(pred, b3)
    assert comp3["full_h"] == pytest.approx(0.0, abs=1e-10)


def test_silhouette_term_skips_degenerate_cameras(models, batch):
    """A runaway or negative animal camera gets no silhouette term (instead of a very slow
    rasterisation of a mesh many crops wide); sane cameras keep theirs."""
    import dataclasses

    h, a = models
    net = DeMRNet(tiny_cfg(), h, a).eval()
    pred = net(batch["image"])
    loss = build_loss(apply_ablation(TrainConfig(model=tiny_cfg())), h, a)
    _, comp = loss(pred, batch)
    assert comp["sil"] > 0
    for bad in (-1.0, 1e4):
        cam = pred.animal.cam.detach().clone()
        cam[:, 0] = bad
        broken = dataclasses.replace(pred, animal=dataclasses.replace(pred.animal, cam=cam))
        _, comp_bad = loss(broken, batch)
        assert comp_bad["sil"] == 0.0


def test_checkpoint_round_trip(models, tmp_path):
    h, a = models
    cfg = TrainConfig(model=tiny_cfg())
    net = DeMRNet(cfg.model, h, a).eval()
    path = tmp_path / "ck.pt"
    save_checkpoint(path, {"config": dataclasses.asdict(cfg), "model": net.state_dict(), "step": 3})
    net2, mcfg, _, _ = load_regressor(path)
    assert mcfg == cfg.model
    x = torch.rand(2, 3, 64, 64)
    assert torch.allclose(net(x).human.cam, net2(x).human.cam)
    assert load_checkpoint(path)["step"] == 3


def _script(name: str):
    spec = importlib.util.spec_from_file_location(name, ROOT / "scripts" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_train_script_smoke_and_resume(tmp_path):
    train_mod = _script("train_regressor")
    args = [
        "--out-dir",
        str(tmp_path / "run"),
        "--model-backbone",
        "resnet18",
        "--model-width",
        "8",
        "--model-input-size",
        "64",
        "--model-head-hidden",
        "32",
        "--batch-size",
        "4",
        "--log-every",
        "1",
        "--data-synthetic-size",
        "8",
        "--data-mask-size",
        "32",
        "--threads",
        "1",
    ]
    assert train_mod.main(args + ["--steps", "1"]) == 0
    ck = load_checkpoint(tmp_path / "run" / "checkpoint.pt")
    assert ck["step"] == 1 and ck["config"]["model"]["width"] == 8
    assert train_mod.main(args + ["--steps", "2", "--export", str(tmp_path / "small.pt")]) == 0
    ck = load_checkpoint(tmp_path / "run" / "checkpoint.pt")
    assert ck["step"] == 2 and [r["step"] for r in ck["history"]] == [1, 2]
    assert (tmp_path / "run" / "losses.csv").read_text().count("\n") == 3
    assert (tmp_path / "run" / "losses.png").stat().st_size > 0
    small = load_checkpoint(tmp_path / "small.pt")
    assert all(v.dtype != torch.float32 for v in small["model"].values())
    net, _, _, _ = load_regressor(tmp_path / "small.pt")
    assert net.cfg.width == 8


def test_initializer_camera_frame(models, tmp_path):
    from regressor.data import crop_image
    from regressor.initializer import RegressorInitializer

    h, a = models
    torch.manual_seed(1)
    cfg = TrainConfig(model=tiny_cfg())
    net = DeMRNet(cfg.model, h, a).eval()
    path = tmp_path / "ck.pt"
    save_checkpoint(path, {"config": dataclasses.asdict(cfg), "model": net.state_dict(), "step": 0})
    hgt, wid = 120, 200
    img = np.random.default_rng(0).integers(0, 255, (hgt, wid, 3), dtype=np.uint8)
    box = (120.0, 10.0, 60.0, 80.0)  # off-centre: the crop rotation matters
    # (focal factor, bodies): the quadruped's mean pose faces the camera, so its depth extent
    # makes weak perspective a poor approximation at a normal focal length; a long focal
    # makes both cameras agree for any body.
    for factor, bodies in ((1.5, ("human",)), (20.0, ("human", "quadruped"))):
        init = RegressorInitializer(path, focal_factor=factor)
        (pred,) = init.predict_images([img], [box])
        assert pred.class_probs.shape == (4,) and abs(float(pred.class_probs.sum()) - 1) < 1e-6
        cx, cy, side = crop_geometry(box, init.crop_scale)
        x = torch.from_numpy(crop_image(img, cx, cy, side, 64)).permute(2, 0, 1)[None] / 255.0
        out = net(x.float())
        for body in bodies:
            model, br, lay = (
                (h, out.human, "coco17") if body == "human" else (a, out.animal, "animal_pose20")
            )
            p = pred.params_for(body)
            assert p.betas.shape == (1, model.num_betas)
            assert p.pose.shape == (1, model.num_joints, 3)
            assert p.transl.shape == (1, 3) and p.transl[0, 2] > 0
            assert float(p.focal[0]) == pytest.approx(factor * wid)
            # perspective projection of the converted body == the network's weak-perspective
            # keypoints mapped from the crop to the image
            kp_cam = model(p.betas.float(), p.pose.float(), p.transl.float()).keypoints(lay)
            px, _ = project_perspective(
                kp_cam.double(), p.focal, torch.tensor([[wid / 2, hgt / 2]])
            )
            _, kps = project_branch(model, br, [lay])
            wp = kps[lay][0].double() * side / 2 + torch.tensor([cx, cy])
            assert (px[0] - wp).norm(dim=-1).max() < 0.03 * side


def test_weak_perspective_of_synthetic_truth(models, batch):
    """Synthetic 2D labels are consistent with the crop-frame 3D truth (sanity of the data)."""
    h, _ = models
    i = int(torch.nonzero(batch["is_human"])[0])
    out = h(
        batch["gt_betas"][i : i + 1, : h.num_betas], batch["gt_pose"][i : i + 1, : h.num_joints]
    )
    kp = out.keypoints("coco17")
    j = batch["gt_joints"][i : i + 1, : h.num_joints]
    shift = j[:, 0] - out.joints[:, 0]
    # perspective projection of the true keypoints reproduces the stored labels
    f = torch.tensor([1.5 * 64.0])
    px, _ = project_perspective(
        (kp + shift[:, None]).double(), f.double(), torch.tensor([[32.0, 32.0]]).double()
    )
    lab = (batch["keypoints"][i, :17] + 1) * 32
    vis = batch["kp_vis"][i, :17] > 0
    assert (px[0][vis] - lab[vis].double()).norm(dim=-1).max() < 0.5
    assert project_weak_perspective(kp, torch.ones(1), torch.zeros(1, 2)).shape == (1, 17, 2)


def test_paint_mesh_draws_inside_silhouette(models):
    h, _ = models
    out = h(torch.zeros(1, h.num_betas))
    v = out.vertices[0].double() * torch.tensor([1.0, -1.0, -1.0]).double()
    v[:, 2] += 4.0
    px, d = project_perspective(
        v[None], torch.tensor([60.0]).double(), torch.tensor([[32.0, 32.0]]).double()
    )
    img = paint_mesh(
        np.zeros((64, 64, 3), np.uint8),
        px[0].numpy(),
        d[0].numpy(),
        h.faces.numpy(),
        v.numpy(),
        (1.0, 1.0, 1.0),
    )
    assert img[32, 32].max() > 50 and img[2, 2].max() == 0


@pytest.fixture(scope="module")
def example_instances(models, tmp_path_factory):
    from fitting.examples import make_examples
    from fitting.readers import read_annotations
    from priors.io import default_shape_prior

    h, a = models
    out = tmp_path_factory.mktemp("examples")
    ann = make_examples(
        out,
        {"human": h, "quadruped": a},
        {"human": None, "quadruped": default_shape_prior(a.name)},
        image_size=(96, 128),
        names=("person", "dog"),
    )
    return read_annotations(ann)


def test_real_crops_transform_keypoints_and_masks(example_instances):
    from regressor.data import LAYOUT_NAMES, RealCropDataset

    ds = RealCropDataset(example_instances, CLASSES, 64, mask_size=32)
    assert len(ds) == 2
    for i, inst in enumerate(ds.items):
        s = ds[i]
        assert s["image"].shape == (3, 64, 64) and bool(s["has_mask"])
        assert LAYOUT_NAMES[int(s["layout_id"])] == inst.layout
        assert CLASSES[int(s["class_index"])] == (
            "human" if inst.body_class == "human" else inst.family
        )
        cx, cy, side = crop_geometry(inst.bbox, 1.2)
        k = inst.num_keypoints
        back = s["keypoints"][:k].double() * side / 2 + torch.tensor([cx, cy])
        vis = s["kp_vis"][:k] > 0
        assert vis.sum() > 5
        assert torch.allclose(back[vis], torch.tensor(np.array(inst.keypoints))[vis], atol=1e-3)
        # the crop mask covers about the same area fraction as the box region of the image
        m = inst.load_mask()
        frac_img = m.sum() / side**2
        assert float(s["mask"].mean()) == pytest.approx(frac_img, rel=0.15)
    skipped = RealCropDataset(example_instances, ("human", "horse"), 64)
    assert len(skipped) == 1


def test_initializer_on_instances(models, example_instances, tmp_path):
    from regressor.initializer import RegressorInitializer

    h, a = models
    path = _tiny_checkpoint(tmp_path / "ck.pt", h, a)
    preds = RegressorInitializer(path).predict(example_instances)
    assert len(preds) == 2
    for p in preds:
        assert p.human.pose.shape == (1, h.num_joints, 3)
        assert p.quadruped.pose.shape == (1, a.num_joints, 3)
        assert p.body_class in ("human", "quadruped") and p.class_name in CLASSES
        assert float(p.human.focal[0]) == pytest.approx(1.5 * 128)


def test_evaluate_script_writes_table(models, tmp_path):
    import json

    torch.manual_seed(0)
    h, a = models
    path = _tiny_checkpoint(tmp_path / "tiny.pt", h, a)
    ev = _script("evaluate")
    md, js = tmp_path / "t.md", tmp_path / "m.json"
    assert (
        ev.main(
            [str(path), "--synthetic", "6", "--out", str(md), "--json", str(js), "--threads", "1"]
        )
        == 0
    )
    lines = md.read_text().splitlines()
    assert lines[0].startswith("| Model | # Params | MPJPE") and len(lines) == 3
    res = json.loads(js.read_text())["tiny [synthetic]"]
    assert res["all"]["n"] == 6
    for cname, row in res.items():
        if cname == "all":
            continue
        assert 0 <= row["accuracy"] <= 100
        if cname == "human":
            assert 0 < row["pa_mpjpe"] <= 1.1 * row["mpjpe"]
        else:
            assert 0 <= row["pck"] <= 100


def test_shipped_checkpoint_loads_and_predicts():
    from regressor.initializer import DEFAULT_CHECKPOINT, RegressorInitializer

    if not DEFAULT_CHECKPOINT.is_file():
        pytest.skip(f"{DEFAULT_CHECKPOINT} not present")
    assert DEFAULT_CHECKPOINT.stat().st_size < 25e6
    init = RegressorInitializer()
    assert init.cfg.input_size == 128 and init.class_names == CLASSES
    img = np.full((100, 150, 3), 128, np.uint8)
    (p,) = init.predict_images([img], [(40.0, 20.0, 50.0, 60.0)])
    assert torch.isfinite(p.human.pose).all() and torch.isfinite(p.quadruped.transl).all()
    assert p.quadruped.transl[0, 2] > 0


def test_initializer_hooks_are_picklable_and_batch_rows(tmp_path):
    import pickle
    from pathlib import Path

    from fitting.readers import read_annotations
    from regressor.hooks import FitInitializer, PseudoLabelInitializer
    from regressor.initializer import DEFAULT_CHECKPOINT

    if not DEFAULT_CHECKPOINT.is_file():
        import pytest

        pytest.skip("no shipped regressor checkpoint")
    ann = Path(__file__).resolve().parents[1] / "examples" / "annotations.json"
    insts = [i for i in read_annotations(ann) if i.body_class == "quadruped"]
    fit_init = pickle.loads(pickle.dumps(FitInitializer()))
    res = fit_init(insts, "quadruped")
    p = res.params
    assert len(res.families) == len(insts) and len(res.family_probs) == len(insts)
    assert all(f is None or f in ("dog", "horse", "cow") for f in res.families)
    assert p.betas.shape[0] == p.pose.shape[0] == p.transl.shape[0] == len(insts)
    assert p.pose.shape[1:] == (35, 3) and (p.transl[:, 2] > 0).all()
    assert fit_init(insts, "human").params.pose.shape[1:] == (24, 3)  # loaded once, reused
    assert pickle.loads(pickle.dumps(fit_init))._reg is None  # the network is not pickled
    pl = PseudoLabelInitializer()(insts)
    assert len(pl) == len(insts) and pl[0].params.pose.shape[-2:] == (35, 3)
    assert res.model.name == "demr_quadruped_v1" and pl[0].model.name == "demr_quadruped_v1"


def test_fit_and_pseudo_label_take_a_regressor_checkpoint(tmp_path, monkeypatch):
    """``--regressor FILE`` (e.g. a network trained for official model files) replaces the
    shipped checkpoint; a missing file stops the run with a message instead of fitting without."""
    import shutil
    from pathlib import Path

    import pytest

    import regressor.initializer as ri

    if not ri.DEFAULT_CHECKPOINT.is_file():
        pytest.skip("no shipped regressor checkpoint")
    mine = tmp_path / "mine.pt"
    shutil.copy(ri.DEFAULT_CHECKPOINT, mine)
    loaded = []
    orig = ri.RegressorInitializer.__init__

    def spy(self, checkpoint_path=None, *a, **k):
        loaded.append(checkpoint_path)
        orig(self, checkpoint_path, *a, **k)

    monkeypatch.setattr(ri.RegressorInitializer, "__init__", spy)
    ann = Path(__file__).resolve().parents[1] / "examples" / "annotations.json"
    common = ["--mesh-formats", "", "--no-progress", "--threads", "1"]
    fast = ["--fit-silhouette-iterations", "5", "--fit-select-iterations", "5"]
    fit = _script("fit")
    assert fit.main([str(ann), "--out", str(tmp_path / "fits"), "--regressor", str(mine),
                     "--no-overlays", "--no-mimic", *common, *fast]) == 0  # fmt: skip
    assert loaded and all(Path(p) == mine for p in loaded)
    missing = str(tmp_path / "nope.pt")
    assert fit.main([str(ann), "--out", str(tmp_path / "f2"), "--regressor", missing, *common]) == 2
    loaded.clear()
    label = _script("pseudo_label")
    args = ["--no-progress", "--no-report", "--workers", "1", *fast]
    rc = label.main([str(ann), "--out", str(tmp_path / "labels"), "--regressor", str(mine), *args])
    assert rc == 0
    assert loaded and all(Path(p) == mine for p in loaded)
    assert label.main([str(ann), "--out", str(tmp_path / "l2"), "--regressor", missing]) == 2
