"""Start parameters carried from one body model to another (fitting.transfer): the regressor
predicts for the built-in models, fits may run on official SMPL/SMAL files."""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest
import torch

from bodymodels import BodyModel, load_model
from bodymodels.loaders import load_model_file
from fitting.problem import BodyParams, Initialisation
from fitting.synthetic import make_synthetic
from fitting.transfer import start_params, transfer_params
from tests.official_like import write_official_like


def _official(kind: str, path, num_betas: int | None = None):
    """An official-format stand-in (optionally with fewer shape coefficients, like SMPL's 10)."""
    written = write_official_like(kind, path)
    if num_betas is not None:
        raw = pickle.loads(written.path.read_bytes())
        raw["shapedirs"] = raw["shapedirs"][..., :num_betas]
        written.path.write_bytes(pickle.dumps(raw, protocol=2))
    return BodyModel(load_model_file(written.path), torch.float64), written.position


def _random_params(model: BodyModel, b: int, seed: int, betas: bool) -> BodyParams:
    g = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.randn(*s, generator=g, dtype=torch.float64)  # noqa: E731
    return BodyParams(
        r(b, model.num_betas) if betas else torch.zeros(b, model.num_betas, dtype=torch.float64),
        r(b, model.num_joints, 3) * 0.3,
        r(b, 3) + torch.tensor([0.0, 0.0, 6.0], dtype=torch.float64),
        torch.full((b,), 500.0, dtype=torch.float64),
    )


@pytest.mark.parametrize("kind", ["smpl", "smal"])
def test_a_pose_carried_to_the_same_body_in_another_file_poses_it_identically(kind, tmp_path):
    """The stand-in is the built-in body in the official layout (SMAL: in SMAL's native joint
    frames), so a carried-over pose must give the very same posed mesh; with a shape, the root
    joint stays where it was."""
    src = BodyModel(load_model(f"builtin_{'human' if kind == 'smpl' else 'quadruped'}"),
                    torch.float64)  # fmt: skip
    dst, position = _official(kind, tmp_path / f"{kind}.pkl", 10 if kind == "smpl" else None)
    p = _random_params(src, 3, seed=1, betas=False)
    q = transfer_params(p, src, dst)
    assert q.betas.shape == (3, dst.num_betas) and q.betas.abs().max() == 0
    a = src(p.betas, p.pose, p.transl)
    b = dst(q.betas, q.pose, q.transl)
    torch.testing.assert_close(b.vertices[:, position], a.vertices, atol=1e-5, rtol=0)
    torch.testing.assert_close(q.focal, p.focal)
    shaped = _random_params(src, 3, seed=2, betas=True)
    q = transfer_params(shaped, src, dst)
    a = src(shaped.betas, shaped.pose, shaped.transl)
    b = dst(q.betas, q.pose, q.transl)
    torch.testing.assert_close(b.joints[:, 0], a.joints[:, 0], atol=1e-6, rtol=0)


def test_a_pose_carries_onto_the_33_joint_smal_tree(tmp_path):
    """35 -> 33 joints (``smal_CVPR2017.pkl`` has no ear joints): the shared joints carry over;
    with the source's ears at rest the whole mesh matches (the ears then move with the head in
    both models)."""
    src = BodyModel(load_model("builtin_quadruped"), torch.float64)
    written = write_official_like("smal", tmp_path / "smal_CVPR2017.pkl", smal_joints=33)
    dst = BodyModel(load_model_file(written.path), torch.float64)
    assert dst.num_joints == 33
    p = _random_params(src, 2, seed=3, betas=False)
    p.pose[:, 33:] = 0.0
    q = transfer_params(p, src, dst)
    assert q.pose.shape == (2, 33, 3)
    a, b = src(p.betas, p.pose, p.transl), dst(q.betas, q.pose, q.transl)
    torch.testing.assert_close(b.vertices[:, written.position], a.vertices, atol=1e-5, rtol=0)


def test_transfer_refusals(tmp_path):
    human = BodyModel(load_model("builtin_human"), torch.float64)
    quad = BodyModel(load_model("builtin_quadruped"), torch.float64)
    with pytest.raises(ValueError, match="cannot start a quadruped"):
        transfer_params(_random_params(human, 1, 0, False), human, quad)
    smpl, _ = _official("smpl", tmp_path / "smpl.pkl", 10)
    with pytest.raises(ValueError, match="do not fit model smpl_neutral"):
        start_params(_random_params(human, 1, 0, False), smpl)  # plain params, other model
    p = _random_params(human, 2, 0, True)
    assert start_params(p, human) is p  # the fit's own model: unchanged
    init = Initialisation(p, [None, None], [float("nan")] * 2, model=human)
    assert start_params(init, human) is p
    assert start_params(init, smpl).betas.shape == (2, 10)


def test_a_run_on_official_smpl_takes_an_initialiser_made_for_the_builtin_human(
    tmp_path, monkeypatch
):
    """The regression: ``scripts/fit.py`` with an official SMPL file (10 shape coefficients)
    and the shipped regressor (16, built-in human) crashed the whole run on a shape mismatch."""
    import cv2

    from fitting.run import RunConfig, run_fit

    smpl_path = tmp_path / "SMPL_NEUTRAL.pkl"
    _official("smpl", smpl_path, 10)
    monkeypatch.setenv("DEMR_SMPL_MODEL", str(smpl_path))
    human = BodyModel(load_model("builtin_human"))
    syn = make_synthetic(human, "coco17", 2, seed=4, noise_px=2.0, masks=False)
    kps = [[[float(x), float(y), 1.0] for x, y in syn.obs.keypoints[i]] for i in range(2)]
    records = []
    for i in range(2):
        cv2.imwrite(str(tmp_path / f"p{i}.png"), np.zeros((256, 256, 3), np.uint8))
        records.append({
            "image": f"p{i}.png", "width": 256, "height": 256, "coordinates": "image_frame",
            "instances": [{"id": f"p{i}", "layout": "coco17", "class": "person",
                           "keypoints": kps[i]}],
        })  # fmt: skip
    ann = tmp_path / "ann.json"
    ann.write_text(json.dumps(records))
    seen = []

    def init(instances, body_class):  # the truth, as the built-in human's parameters
        seen.extend(i.id for i in instances)
        idx = [int(i.id[1:]) for i in instances]
        return Initialisation(syn.truth.index(idx), [None] * len(idx), [float("nan")] * len(idx),
                              model=human)  # fmt: skip

    cfg = RunConfig(mesh_formats=(), overlays=False, mimic=False)
    s = run_fit(ann, tmp_path / "out", cfg=cfg, progress=False, initializer=init)
    assert sorted(seen) == ["p0", "p1"]
    assert [r["status"] for r in s.records] == ["ok", "ok"]
    for r in s.records:
        rec = json.loads((tmp_path / "out" / "instances" / f"{r['id']}.json").read_text())
        assert rec["model"] == "smpl_neutral" and len(rec["params"]["betas"]) == 10
        assert rec["quality"]["kp_err_px"] < 4.0  # measured 1.1 / 1.4 px (2 px noise)
