"""Plausibility figures of fitted bodies on constructed poses (fitting.plausibility)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from bodymodels import BodyModel, load_model
from bodymodels.rotations import euler_xyz_to_matrix, matrix_to_axis_angle
from fitting.plausibility import paw_plane_rms, plausibility
from fitting.pseudolabel.config import QualityThresholds
from fitting.pseudolabel.quality import decide
from fitting.report import aggregate_metrics
from priors.anatomy import SPINE_JOINTS
from priors.joint_limits import joint_limits_for_model


@pytest.fixture(scope="module")
def quad():
    model = BodyModel(load_model("builtin_quadruped"), torch.float64)
    return model, joint_limits_for_model(model, torch.float64)


def _zeros(model, b: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    return torch.zeros(b, model.num_betas, dtype=torch.float64), torch.zeros(
        b, model.num_joints, 3, dtype=torch.float64
    )


def test_spine_lateral_bend_sums_and_torsion_separates(quad):
    model, lim = quad
    betas, pose = _zeros(model, 2)
    names = model.joint_names
    bends = [5.0, -3.0, 4.0, 2.0, 6.0, 1.0]
    twists = [2.0, 3.0, -1.0, 4.0, 2.0, -2.0]
    for k, n in enumerate(SPINE_JOINTS):
        j = names.index(n)
        dorsal, long_axis = lim.frames[j, :, 1], lim.frames[j, :, 2]
        pose[0, j] = math.radians(bends[k]) * dorsal  # pure lateral bending
        pose[1, j] = math.radians(twists[k]) * long_axis  # pure torsion
    p = plausibility(model, lim, betas, pose)
    assert p[0]["spine_lateral_deg"] == pytest.approx(sum(map(abs, bends)), abs=1e-6)
    assert p[0]["spine_torsion_deg"] == pytest.approx(0.0, abs=1e-6)
    assert p[1]["spine_torsion_deg"] == pytest.approx(sum(map(abs, twists)), abs=1e-6)
    assert p[1]["spine_lateral_deg"] == pytest.approx(0.0, abs=1e-6)
    # the dorsal axis of the body-frame model's spine is +Y (up): lateral = about the vertical
    assert lim.frames[names.index("spine1"), 1, 1] == pytest.approx(1.0, abs=0.01)


def test_paw_plane_rest_is_flat_and_a_lifted_paw_is_measured(quad):
    model, lim = quad
    # a rectangle with one corner lifted by h: RMS to the best plane is h/4 (to O(h^3))
    pts = torch.tensor([[[0.0, 0, 0], [1, 0, 0], [0, 0, 2], [1, 0.02, 2]]], dtype=torch.float64)
    assert float(paw_plane_rms(pts)) == pytest.approx(0.005, rel=1e-3)
    betas, pose = _zeros(model, 2)
    names = model.joint_names
    pose[1, names.index("LLeg3")] = torch.tensor([math.radians(60.0), 0, 0])  # carpus flexed
    p = plausibility(model, lim, betas, pose)
    assert p[0]["paw_plane_pct"] == pytest.approx(0.0, abs=1e-6)
    # independent reference: brute-force search of plane normals on a fine sphere grid
    joints = model(betas, pose).joints[1].numpy()
    paws = joints[[names.index(n) for n in ("LFoot", "RFoot", "LFootBack", "RFootBack")]]
    c = paws - paws.mean(0)
    th, ph = np.meshgrid(np.linspace(0, np.pi, 721), np.linspace(0, 2 * np.pi, 1441))
    normals = np.stack([np.sin(th) * np.cos(ph), np.cos(th), np.sin(th) * np.sin(ph)], -1)
    rms = np.sqrt(((c @ normals.reshape(-1, 3).T) ** 2).mean(0)).min()
    rest = model(betas[:1]).vertices[0, :, 2].numpy()
    expected = 100 * rms / (rest.max() - rest.min())
    assert expected > 0.5  # the flexed carpus lifts that paw
    assert p[1]["paw_plane_pct"] == pytest.approx(expected, rel=1e-3)


def test_elbow_ten_degrees_over_its_limit(quad):
    model, lim = quad
    betas, pose = _zeros(model)
    j = model.joint_names.index("LLeg2")
    f = lim.frames[j]
    over = lim.lower[j, 0] - math.radians(10.0)  # flexion is the negative lateral rotation
    e = euler_xyz_to_matrix(torch.tensor([float(over), 0.0, 0.0], dtype=torch.float64))
    pose[0, j] = matrix_to_axis_angle(f @ e @ f.T)
    p = plausibility(model, lim, betas, pose)[0]
    assert p["limit_worst_deg"] == pytest.approx(10.0, abs=1e-6)
    assert p["limit_worst_joint"] == "LLeg2:sagittal" and p["limit_violations"] == 1
    inside = plausibility(model, lim, *_zeros(model))[0]
    assert inside["limit_violations"] == 0 and inside["limit_worst_deg"] == 0.0


def test_humans_get_violations_and_nan_elsewhere():
    model = BodyModel(load_model("builtin_human"), torch.float64)
    lim = joint_limits_for_model(model, torch.float64)
    betas, pose = (
        torch.zeros(1, model.num_betas, dtype=torch.float64),
        torch.zeros(1, 24, 3, dtype=torch.float64),
    )
    pose[0, model.joint_names.index("left_knee"), 0] = -0.5  # knee bent backwards
    p = plausibility(model, lim, betas, pose)[0]
    assert p["limit_worst_deg"] == pytest.approx(math.degrees(0.4), abs=1e-6)
    assert p["limit_worst_joint"] == "left_knee:x"
    assert all(math.isnan(p[k]) for k in ("spine_lateral_deg", "spine_torsion_deg"))
    assert math.isnan(p["paw_plane_pct"])


def test_pseudo_labels_reject_and_summary_aggregates_plausibility():
    th = QualityThresholds()
    base = {"kp_err_norm": 0.01, "visible_keypoints": 20, "has_mask": False}
    good = base | {"body_class": "quadruped", "limit_worst_deg": 2.0, "spine_lateral_deg": 20.0}
    bad = good | {"limit_worst_deg": 8.0, "spine_lateral_deg": 45.0}
    assert decide("ok", "", good, 20, th) == (True, "")
    acc, why = decide("ok", "", bad, 20, th)
    assert not acc and "limit_worst_deg 8 > 5" in why and "spine_lateral_deg 45 > 30" in why
    assert decide("ok", "", bad | {"body_class": "human"}, 20, th)[0]  # quadrupeds only
    off = QualityThresholds(max_limit_violation_deg=None, max_spine_lateral_deg=None)
    assert decide("ok", "", bad, 20, off)[0]
    sitting = good | {"paw_plane_pct": 9.0}
    strict = QualityThresholds(max_paw_plane_pct=3.0)
    assert not decide("ok", "", sitting, 20, strict)[0]
    assert decide("ok", "", sitting | {"posture": "sit"}, 20, strict)[0]
    recs = [
        {"status": "ok", "metrics": {}, "quality": {"limit_worst_deg": w, "posture": pz}}
        for w, pz in ((1.0, "stand"), (7.0, "sit"), (float("nan"), ""))
    ]
    agg = aggregate_metrics(recs)["plausibility"]
    assert agg["limit_worst_deg"] == {"mean": 4.0, "max": 7.0, "n": 2, "over_5": 1}
    assert agg["posture"] == {"sit": 1, "stand": 1}


def test_swing_twist_axes_are_the_limit_frames(quad):
    # the spine's long axes used for torsion are the rest directions to the next spine joint
    model, lim = quad
    names = model.joint_names
    rest = model.j_template.numpy()
    for a, b in zip(SPINE_JOINTS, [*SPINE_JOINTS[1:], "Neck"], strict=True):
        d = rest[names.index(b)] - rest[names.index(a)]
        d[0] = 0.0
        np.testing.assert_allclose(lim.frames[names.index(a), :, 2].numpy(), d / np.linalg.norm(d))


@pytest.mark.parametrize("down_deg", [-20.0, 0.0, 30.0, 60.0])
def test_ground_elevation_is_the_cameras_angle_above_the_paws_plane(quad, down_deg):
    """An animal standing in its rest pose, seen with its paws' centroid on the optical axis
    and turned about the camera's X axis by ``down_deg``, is seen from that elevation (the
    camera looking down on its ground by that much); turned upside down, from below."""
    from bodymodels.rotations import axis_angle_to_matrix
    from fitting.camera import BODY_TO_CAMERA

    model, lim = quad
    betas, pose = _zeros(model, 3)
    tilt = axis_angle_to_matrix(torch.tensor([math.radians(down_deg), 0.0, 0.0]).double())
    flip = axis_angle_to_matrix(torch.tensor([0.0, 0.0, math.pi]).double())  # about the sight
    roots = torch.stack([tilt, tilt @ flip, torch.eye(3).double()]) @ BODY_TO_CAMERA.double()
    pose[:, 0] = matrix_to_axis_angle(roots)
    names = model.joint_names
    paws = [names.index(n) for n in ("LFoot", "RFoot", "LFootBack", "RFootBack")]
    centre = model(betas, pose).joints[:, paws].mean(1)
    transl = torch.tensor([0.0, 0.0, 5.0], dtype=torch.float64) - centre
    p = plausibility(model, lim, betas, pose, transl)
    rest = p[2]["ground_elevation_deg"]  # the rest paws' own pitch (not quite level: < 1 deg)
    assert abs(rest) < 1.0
    assert p[0]["ground_elevation_deg"] - rest == pytest.approx(down_deg, abs=1e-4)
    # upside down: the body is below its paws' plane, which the camera sees from the other side
    assert p[1]["ground_elevation_deg"] - rest == pytest.approx(-down_deg, abs=1e-4)
    assert math.isnan(plausibility(model, lim, betas, pose)[0]["ground_elevation_deg"])


def test_pseudo_labels_reject_on_the_ground_elevation_except_lying_on_the_side():
    th = QualityThresholds(max_ground_elevation_deg=45.0, min_ground_elevation_deg=-15.0)
    good = {"kp_err_norm": 0.01, "visible_keypoints": 20, "has_mask": False}
    good |= {"body_class": "quadruped", "posture": "sit", "ground_elevation_deg": 20.0}
    assert decide("ok", "", good, 20, th) == (True, "")
    acc, why = decide("ok", "", good | {"ground_elevation_deg": 50.0}, 20, th)
    assert not acc and "ground_elevation_deg 50 > 45" in why
    acc, why = decide("ok", "", good | {"ground_elevation_deg": -30.0}, 20, th)
    assert not acc and "ground_elevation_deg -30 < -15" in why
    side = good | {"posture": "lie_lateral", "ground_elevation_deg": 80.0}
    assert decide("ok", "", side, 20, th)[0]
    assert decide("ok", "", good | {"ground_elevation_deg": 80.0}, 20, QualityThresholds())[0]
    recs = [{"status": "ok", "metrics": {}, "quality": {"ground_elevation_deg": v}}
            for v in (10.0, 46.0, -4.0)]  # fmt: skip
    agg = aggregate_metrics(recs)["plausibility"]["ground_elevation_deg"]
    assert agg == {"mean": pytest.approx(52 / 3), "max": 46.0, "n": 3, "min": -4.0}
