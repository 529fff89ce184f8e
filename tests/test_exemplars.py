"""Pose exemplars (priors.exemplars) and the exemplar starts of the fitter
(fitting.exemplar_starts): heading removal, mirroring, sampling, file round trip, the 2D
similarity score against a slow reference, recovery of a known pose's heading and pose from
its own projection, and fits that start from them."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from bodymodels import BodyModel, load_model
from bodymodels.rotations import axis_angle_to_matrix, matrix_to_axis_angle
from fitting import BodyFitter, FitConfig
from fitting.camera import project_perspective, world_to_camera
from fitting.defaults import model_priors
from fitting.exemplar_starts import (
    YAW_STEPS,
    ExemplarSearch,
    default_exemplars,
)
from fitting.metrics import pa_mpjpe
from fitting.problem import Observations
from priors.exemplars import (
    ExemplarConfig,
    PoseExemplars,
    build_exemplars,
    load_exemplars,
    load_exemplars_for_model,
    mirror_poses,
    remove_heading,
    save_exemplars,
    select_exemplars,
)
from priors.io import DEFAULT_HUMAN_EXEMPLARS_FILE
from priors.shape import PriorModelMismatchError
from tests.official_like import write_official_like

NONE = torch.zeros(0, dtype=torch.long)


@pytest.fixture(scope="module")
def human():
    return BodyModel(load_model("builtin_human"), torch.float64)


@pytest.fixture(scope="module")
def shipped(human):
    return default_exemplars(human)


def _ry(a: float) -> torch.Tensor:
    return axis_angle_to_matrix(torch.tensor([0.0, a, 0.0], dtype=torch.float64))


def test_remove_heading_keeps_the_lean_whatever_the_heading():
    rng = np.random.default_rng(0)
    lean = rng.normal(size=(6, 3)) * 0.4
    lean[:, 1] = 0.0  # leans about horizontal axes
    base = axis_angle_to_matrix(torch.as_tensor(remove_heading(lean)))
    for psi in (0.7, -2.0, 3.0):
        turned = _ry(psi) @ axis_angle_to_matrix(torch.as_tensor(lean))
        out = axis_angle_to_matrix(torch.as_tensor(remove_heading(matrix_to_axis_angle(turned))))
        torch.testing.assert_close(out, base, atol=1e-9, rtol=0)
    fwd = base[:, :, 2]
    assert torch.allclose(fwd[:, 0], torch.zeros(6, dtype=torch.float64), atol=1e-9)
    assert (fwd[:, 2] >= 0).all()


def test_mirrored_pose_is_the_reflected_body(human):
    rng = np.random.default_rng(1)
    poses = rng.normal(size=(5, human.num_joints, 3)) * 0.3
    names = tuple(human.joint_names)
    mp = mirror_poses(poses, names)
    np.testing.assert_allclose(mirror_poses(mp, names), poses)
    j = human(pose=torch.as_tensor(poses), vertex_ids=NONE).joints.numpy()
    jm = human(pose=torch.as_tensor(mp), vertex_ids=NONE).joints.numpy()
    swap = [names.index(n.replace("left_", "R").replace("right_", "left_").replace("R", "right_"))
            if n.startswith(("left_", "right_")) else k for k, n in enumerate(names)]  # fmt: skip
    ref = j[:, swap] * np.array([-1.0, 1.0, 1.0])
    # the built-in rest skeleton is symmetric to ~0.1 mm
    np.testing.assert_allclose(jm, ref, atol=2e-4)


def test_farthest_point_sampling_takes_one_of_each_cluster_first():
    rng = np.random.default_rng(2)
    centres = np.array([[0, 0, 0], [5, 0, 0], [0, 5, 0], [0, 0, 5]], dtype=float)
    label = rng.integers(4, size=200)
    pts = (centres[label] + rng.normal(size=(200, 3)) * 0.1)[:, None, :]
    picks = select_exemplars(pts, 4, seed=3)
    assert sorted(label[picks].tolist()) == [0, 1, 2, 3]
    assert len(set(select_exemplars(pts, 50).tolist())) == 50
    assert len(select_exemplars(pts, 500)) == 200


def test_file_round_trip_and_clear_errors(tmp_path, human):
    rng = np.random.default_rng(3)
    ex = PoseExemplars(
        rng.normal(size=(7, 3)), rng.normal(size=(7, human.num_joints - 1, 3)),
        tuple(human.joint_names), "test",
    )  # fmt: skip
    path = tmp_path / "ex.npz"
    save_exemplars(path, ex)
    back = load_exemplars(path)
    np.testing.assert_allclose(back.root, ex.root, atol=1e-6)
    np.testing.assert_allclose(back.body, ex.body, atol=1e-6)
    assert back.joint_names == ex.joint_names and back.source == "test"
    bad = tmp_path / "bad.npz"
    np.savez(bad, root=np.zeros((2, 3)))
    with pytest.raises(ValueError, match="bad.npz.*not a DeMR pose-exemplar file"):
        load_exemplars(bad)
    quad = BodyModel(load_model("builtin_quadruped"))
    with pytest.raises(PriorModelMismatchError, match="ex.npz"):
        load_exemplars_for_model(path, quad)


def test_shipped_exemplars_load_for_builtin_and_official_smpl(tmp_path, human, shipped):
    assert DEFAULT_HUMAN_EXEMPLARS_FILE.is_file()
    assert shipped is not None and len(shipped) >= 1000
    assert default_exemplars(BodyModel(load_model("builtin_quadruped"))) is None
    written = write_official_like("smpl", tmp_path / "SMPL_NEUTRAL.pkl")
    off = BodyModel(load_model(str(written.path)), torch.float64)
    ex_off = default_exemplars(off)
    np.testing.assert_allclose(ex_off.body, shipped.body)  # SMPL's joint frames are the body's
    # the same pose on both models: the same joints
    p = torch.as_tensor(np.concatenate([shipped.root[:3, None], shipped.body[:3]], 1))
    a = human(pose=p, vertex_ids=NONE).joints
    b = off(pose=p, vertex_ids=NONE).joints
    torch.testing.assert_close(a, b, atol=1e-4, rtol=0)


def _slow_residual(p: np.ndarray, q: np.ndarray, w: np.ndarray) -> float:
    """Weighted least squares of q ~ s p + t (s >= 0) by lstsq, over the weighted spread."""
    sw = np.sqrt(w)
    a = np.zeros((2 * len(p), 3))
    a[0::2, 0], a[1::2, 0] = p[:, 0], p[:, 1]
    a[0::2, 1], a[1::2, 2] = 1.0, 1.0
    a *= np.repeat(sw, 2)[:, None]
    y = q.reshape(-1) * np.repeat(sw, 2)
    x, *_ = np.linalg.lstsq(a, y, rcond=None)
    if x[0] < 0:  # a mirrored match is no match: the best shift alone
        x = np.array([0.0, *(w @ q / w.sum())])
    r = a @ x - y
    qc = q - w @ q / w.sum()
    return float(r @ r / (w * (qc * qc).sum(-1)).sum())


def test_similarity_score_matches_a_slow_reference(human, shipped):
    search = ExemplarSearch(human, dataclasses.replace(
        shipped, root=shipped.root[:5], body=shipped.body[:5]))  # fmt: skip
    rng = np.random.default_rng(4)
    k = 17  # coco17
    q = torch.as_tensor(rng.normal(size=(2, k, 2)) * 100 + 300)
    w = torch.as_tensor(rng.uniform(0.2, 1.0, size=(2, k)))
    w[0, :3] = 0.0
    s = search.scores("coco17", q, w)  # (B,V,N)
    xy = search._projections("coco17").double().numpy()
    for b in range(2):
        for v, n in ((0, 0), (7, 3), (30, 4), (47, 1)):
            ref = _slow_residual(xy[v, n], q[b].numpy(), w[b].numpy())
            assert float(s[b, v, n]) == pytest.approx(ref, abs=2e-5)


def _view(human, root_world, body, yaw, tilt, dist=5.0, f=1500.0):
    """coco17 pixels of a pose seen perspectively by the camera (yaw, tilt)."""
    cam = world_to_camera(
        torch.tensor([yaw], dtype=torch.float64), torch.tensor([tilt], dtype=torch.float64)
    )[0]
    rot = torch.cat([(cam @ root_world)[None], axis_angle_to_matrix(body)], 0)[None]
    kp, joints = human.keypoints("coco17", torch.zeros(1, human.num_betas, dtype=torch.float64),
                                 rot, torch.zeros(1, 3, dtype=torch.float64))  # fmt: skip
    kp = kp - joints[:, :1] + torch.tensor([0.0, 0.0, dist], dtype=torch.float64)
    px, _ = project_perspective(kp, torch.tensor([f], dtype=torch.float64),
                                torch.tensor([[500.0, 500.0]], dtype=torch.float64))  # fmt: skip
    return px, cam @ root_world


@pytest.mark.parametrize(
    ("k", "tilt_deg"), [(11, 10.0), (600, 10.0), (1500, 10.0), (600, 42.0), (1500, 38.0)]
)
def test_search_recovers_a_known_pose_and_heading_from_its_own_view(human, shipped, k, tilt_deg):
    """Eye level to a raised camera: (k, tilt) pairs near 40 degrees down need the raised
    tilt of the grid (TILTS_DEG)."""
    search = ExemplarSearch(human, shipped)
    root = axis_angle_to_matrix(torch.as_tensor(shipped.root[k]))
    body = torch.as_tensor(shipped.body[k])
    yaw = 2 * math.pi * 5 / YAW_STEPS + 0.05  # between grid headings
    px, root_cam = _view(human, root, body, yaw, math.radians(tilt_deg), dist=8.0)
    conf = torch.ones(1, px.shape[1], dtype=torch.float64)
    roots, bodies, score = search.starts("coco17", px, conf, 4)
    assert roots.shape == (1, 4, 3, 3) and bodies.shape == (1, 4, human.num_joints - 1, 3)
    assert (score[0, 1:] >= score[0, :-1]).all() and float(score[0, 0]) < 0.01
    # the best start: the heading within a grid step, the pose close to the truth's
    rel = roots[0, 0].double() @ root_cam.T
    angle = math.degrees(float(torch.arccos(((rel.diagonal().sum() - 1) / 2).clamp(-1, 1))))
    assert angle < 360.0 / YAW_STEPS
    j_true = human(pose=torch.cat([torch.zeros(1, 3), body]).double()[None], vertex_ids=NONE)
    j_start = human(pose=torch.cat([torch.zeros(1, 3), bodies[0, 0]]).double()[None],
                    vertex_ids=NONE)  # fmt: skip
    assert float(pa_mpjpe(j_start.joints, j_true.joints)) < 0.03
    if tilt_deg > 15.0:  # seen steeply from above, the axes' x-z parts no longer give heading
        return
    # the other starts face other ways (their cameras 30 degrees of heading apart or more; the
    # bodies' forward axes differ by a little more or less, with each exemplar's own lean)
    fwd = roots[0, :, :, 2].double()
    cos = (fwd[:, [0, 2]] / fwd[:, [0, 2]].norm(dim=-1, keepdim=True)) @ (
        fwd[0, [0, 2]] / fwd[0, [0, 2]].norm()
    )
    assert (cos[1:] < math.cos(math.radians(25.0))).all()


def test_fit_from_exemplar_starts_recovers_a_real_pose(human, shipped):
    """Fit real poses (two exemplars) from their keypoints: with the exemplar starts both are
    found; the rest-pose starts alone land far from the second."""
    shape, limits, pose_prior = model_priors(human, None, None)
    cfg = dataclasses.replace(FitConfig(), silhouette_iterations=0)
    gen = torch.Generator().manual_seed(0)
    ks = [1500, 1900]
    pxs, truths = [], []
    for i, k in enumerate(ks):
        root = axis_angle_to_matrix(torch.as_tensor(shipped.root[k]))
        body = torch.as_tensor(shipped.body[k])
        px, _ = _view(human, root, body, 1.0 + 2.0 * i, math.radians(12.0))
        pxs.append(px + torch.randn(px.shape, generator=gen, dtype=torch.float64))
        truths.append(human(pose=torch.cat([torch.zeros(1, 3), body])[None], vertex_ids=NONE)
                      .joints)  # fmt: skip
    px = torch.cat(pxs)
    lo, hi = px.amin(1), px.amax(1)
    obs = Observations(
        layout="coco17", keypoints=px, confidence=torch.ones(2, 17, dtype=torch.float64),
        image_size=torch.tensor([[1000.0, 1000.0]] * 2), bbox=torch.cat([lo, hi - lo], -1),
        masks=[None, None],
    )  # fmt: skip
    out = BodyFitter(human, cfg, shape, limits, pose_prior).fit(obs)
    assert [q.posture for q in out.quality] == ["exemplar", "exemplar"]
    truth = torch.cat(truths)
    fitted = out.joints_3d.double()
    err = pa_mpjpe(fitted - fitted[:, :1], truth - truth[:, :1]) * 1000
    cfg0 = dataclasses.replace(cfg, human=dataclasses.replace(cfg.human, exemplar_starts=0))
    out0 = BodyFitter(human, cfg0, shape, limits, pose_prior).fit(obs)
    assert all(q.posture != "exemplar" for q in out0.quality)
    f0 = out0.joints_3d.double()
    err0 = pa_mpjpe(f0 - f0[:, :1], truth - truth[:, :1]) * 1000
    # measured: 23.8 / 17.8 mm with the exemplar starts, 23.5 / 108.5 mm without
    assert float(err.max()) < 30.0 and float(err0.max()) > 3 * float(err.max())


def test_build_exemplars_from_a_dataset(human):
    from priors.build_mocap import MocapPoses

    rng = np.random.default_rng(5)
    poses = rng.normal(size=(40, human.num_joints, 3)) * 0.3
    split = np.array(["train"] * 30 + ["heldout"] * 10)
    ds = MocapPoses(poses, np.repeat(np.arange(4), 10), split, human.name,
                    list(human.joint_names), "toy.npz")  # fmt: skip
    ex = build_exemplars(ds, human, ExemplarConfig(count=10, mirror=False))
    assert len(ex) == 10 and "10 of 30 train frames" in ex.source
    # heading removed, the rest of the pose kept exactly: every one is a train frame
    train = poses[:30, 1:]
    for b in ex.body:
        assert np.abs(train - b).max(axis=(1, 2)).min() < 1e-12
    mirrored = build_exemplars(ds, human, ExemplarConfig(count=60, mirror=True))
    assert len(mirrored) == 60 and "mirror" in mirrored.source
    quad = BodyModel(load_model("builtin_quadruped"))
    with pytest.raises(PriorModelMismatchError, match="toy.npz"):
        build_exemplars(ds, quad)


def test_shipped_exemplars_are_not_taken_for_a_broken_prior_file(caplog):
    from priors.io import shipped_priors

    with caplog.at_level("WARNING", logger="priors.io"):
        for kind in ("shape", "pose"):
            assert DEFAULT_HUMAN_EXEMPLARS_FILE not in shipped_priors(kind).values()
    assert "unreadable" not in caplog.text
