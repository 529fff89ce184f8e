"""Realistic views of known poses and the benchmark's scores (fitting.mocap_views)."""

from __future__ import annotations

import math

import pytest
import torch

from bodymodels import BodyModel, load_model
from bodymodels.rotations import axis_angle_to_matrix
from fitting.metrics import pa_mpjpe
from fitting.mocap_views import (
    LIMB_ORDER,
    facing_flips,
    look_down_cameras,
    observe_posed_bodies,
    torso_facing,
    trunk_tilt_deg,
)


def test_pa_mpjpe_hand_computed():
    # symmetric case: the best similarity is the identity rotation with scale
    # s = sum(p.g) / sum(|p|^2) = 6 / 10; aligned errors 0.4, 0.4, 0.2, 0.2 -> mean 0.3
    gt = torch.tensor([[[1.0, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0]]], dtype=torch.float64)
    pred = torch.tensor([[[1.0, 0, 0], [-1, 0, 0], [0, 2, 0], [0, -2, 0]]], dtype=torch.float64)
    assert float(pa_mpjpe(pred, gt)) == pytest.approx(0.3, abs=1e-12)
    rot = axis_angle_to_matrix(torch.tensor([0.3, -1.2, 0.5], dtype=torch.float64))
    moved = 3.0 * pred @ rot.T + torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)
    assert float(pa_mpjpe(moved, gt)) == pytest.approx(0.3, abs=1e-9)


def test_look_down_cameras_geometry():
    rot, dist = look_down_cameras(200, torch.Generator().manual_seed(0))
    eye = torch.eye(3, dtype=torch.float64).expand(200, 3, 3)
    torch.testing.assert_close(rot @ rot.transpose(-1, -2), eye)
    torch.testing.assert_close(torch.det(rot), torch.ones(200, dtype=torch.float64))
    up_cam = rot @ torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)  # world up, camera frame
    tilt = torch.rad2deg(torch.asin(-rot[:, 2, 1]))  # downward component of the optical axis
    assert tilt.min() >= 0.0 and tilt.max() <= 25.0 and tilt.max() > 20.0
    assert (up_cam[:, 1] < 0).all()  # up is up in the image (y down)
    assert up_cam[:, 0].abs().max() < 1e-12  # no roll
    assert dist.min() >= 3.0 and dist.max() <= 8.0
    yaw = torch.atan2(rot[:, 2, 0], rot[:, 2, 2])  # the camera's heading spans the circle
    assert torch.histc(yaw, bins=4, min=-math.pi, max=math.pi).min() > 30


def _rest_limbs(yaw: float) -> torch.Tensor:
    """(1,12,3) rest limb joints of the built-in human turned by ``yaw`` about +Y."""
    model = BodyModel(load_model("human"), torch.float64)
    pose = torch.zeros(1, 24, 3, dtype=torch.float64)
    pose[0, 0, 1] = yaw
    idx = [model.joint_names.index(n) for n in LIMB_ORDER]
    return model(pose=pose).joints[:, idx]


def test_torso_facing_and_flips_on_constructed_cases():
    torch.testing.assert_close(
        torso_facing(_rest_limbs(0.0)), torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64),
        atol=0.05, rtol=0,
    )  # fmt: skip
    ref = _rest_limbs(0.0)
    for deg, flipped in ((0, False), (80, False), (100, True), (180, True), (-120, True)):
        got = facing_flips(_rest_limbs(math.radians(deg)), ref)
        assert got.tolist() == [flipped], deg
    # a body mirrored left/right (labels swapped) faces the other way
    swap = [LIMB_ORDER.index(n.replace("left", "X").replace("right", "left").replace("X", "right"))
            for n in LIMB_ORDER]  # fmt: skip
    assert facing_flips(ref[:, swap], ref).tolist() == [True]


def test_observe_posed_bodies_centres_and_labels():
    model = BodyModel(load_model("human"), torch.float32)
    pose = torch.zeros(3, 24, 3, dtype=torch.float64)
    pose[:, 0, 1] = math.pi  # facing -Z: towards a camera that looks along +Z
    # camera looking along world +Z, upright: x = world -X, y = world -Y (down), z = +Z
    rot = torch.diag(torch.tensor([-1.0, -1.0, 1.0], dtype=torch.float64)).expand(3, 3, 3)
    dist = torch.tensor([3.0, 5.0, 0.9], dtype=torch.float64)
    gen = torch.Generator().manual_seed(0)
    keep = ("left_hip", "right_hip", "left_wrist")
    obs, truth, joints = observe_posed_bodies(model, pose, "h36m17", rot, dist, gen,
                                              noise_px=0.0, keep=keep)  # fmt: skip
    torch.testing.assert_close(joints[:, 0], torch.stack([0 * dist, 0 * dist, dist], -1))
    names = ["pelvis", "right_hip", "right_knee", "right_ankle", "left_hip"]
    assert [bool(obs.confidence[0, k]) for k in range(5)] == [n in keep for n in names]
    # facing the camera, the subject's left hip is on the image's right
    li, ri = 4, 1
    assert obs.keypoints[0, li, 0] > 500 > obs.keypoints[0, ri, 0]
    # 0.9 m away the wrists (0.63 m out) leave the 1000 px image: unlabelled
    assert obs.confidence[2, 13] == 0 and obs.confidence[0, 13] == 1
    assert truth.focal.tolist() == [1500.0] * 3 and obs.masks == [None] * 3


def test_trunk_tilt_is_the_lean_between_trunk_axes():
    """A body leaned by a known angle about the camera's x axis (towards the camera) or
    turned about its own vertical: the tilt is the lean, and a turn about the trunk's own
    axis is no tilt."""
    ref = _rest_limbs(0.0)
    for deg in (0.0, 10.0, 35.0, 90.0):
        aa = torch.tensor([math.radians(deg), 0.0, 0.0], dtype=torch.float64)
        lean = axis_angle_to_matrix(aa)
        got = trunk_tilt_deg(ref @ lean.T, ref)
        assert float(got[0]) == pytest.approx(deg, abs=1e-6), deg
    # turning about the vertical leaves a vertical trunk vertical (up to the rest pose's
    # slight forward lean)
    assert float(trunk_tilt_deg(_rest_limbs(math.radians(70)), ref)[0]) < 3.0
