"""Tail and ear alternatives (fitting.parts): directions in the body frame, frame invariance,
and the fitter taking a move that uncovers a hidden tail."""

import dataclasses

import numpy as np
import pytest
import torch

from bodymodels import BodyModel, load_model
from bodymodels.rotations import axis_angle_to_matrix
from fitting.parts import EAR_MOVES_DEG, TAIL_MOVES_DEG, part_moves
from priors.joint_limits import SMAL_NATIVE_TO_BODY


@pytest.fixture(scope="module")
def quad():
    return BodyModel(load_model("builtin_quadruped"), torch.float64)


def _posed(model, move_part, move):
    rot = torch.eye(3, dtype=torch.float64).expand(1, model.num_joints, 3, 3)
    rot = move_part.apply(rot, torch.tensor([move]))
    return model(pose=rot)


def test_moves_exist_only_for_tails_and_ears(quad):
    parts = {p.name: p for p in part_moves(quad)}
    assert set(parts) == {"tail", "ears"}
    assert parts["tail"].rotations.shape == (len(TAIL_MOVES_DEG), 3, 3, 3)
    assert parts["ears"].rotations.shape == (len(EAR_MOVES_DEG), 2, 3, 3)
    human = BodyModel(load_model("builtin_human"))
    assert part_moves(human) == []


def test_tail_pitch_raises_and_tucks(quad):
    tail = next(p for p in part_moves(quad) if p.name == "tail")
    lay = "stanford_extra24"
    from bodymodels.layouts import get_layout

    te = get_layout(lay).index("tail_end")
    rest = quad(batch_size=1).keypoints(lay)[0, te]
    up = _posed(quad, tail, 1).keypoints(lay)[0, te]  # +100 degrees pitch
    down = _posed(quad, tail, 3).keypoints(lay)[0, te]  # -50 degrees: tucked
    assert up[1] > rest[1] + 0.1  # body frame: +Y up
    assert down[2] > rest[2] + 0.05  # tucked: towards the head (+Z)
    side = _posed(quad, tail, 4).keypoints(lay)[0, te]
    assert abs(float(side[0])) > 0.1 and abs(float(rest[0])) < 1e-6  # swung sideways


def test_ear_moves_are_mirror_symmetric_and_droop(quad):
    ears = next(p for p in part_moves(quad) if p.name == "ears")
    from bodymodels.layouts import get_layout

    lay = get_layout("stanford_extra24")
    li, ri = lay.index("left_ear_tip"), lay.index("right_ear_tip")
    rest = quad(batch_size=1).keypoints("stanford_extra24")[0]
    for k in range(len(EAR_MOVES_DEG)):
        kp = _posed(quad, ears, k).keypoints("stanford_extra24")[0]
        mirrored = kp[ri] * torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64)
        assert torch.allclose(kp[li], mirrored, atol=1e-9), k
    droop = _posed(quad, ears, 1).keypoints("stanford_extra24")[0]  # -70 degrees roll
    assert droop[li, 1] < rest[li, 1] - 0.01


def test_moves_mean_the_same_in_a_native_frame(quad):
    """An official-style file in SMAL's native frame (head +X, left +Y, up +Z) gets the same
    posed bodies from the same moves."""
    data = load_model("builtin_quadruped")
    f = np.asarray(SMAL_NATIVE_TO_BODY, dtype=np.float64)  # native -> body
    native = dataclasses.replace(
        data,
        v_template=np.asarray(data.v_template) @ f,  # rows: v_n = F^T v_b
        shapedirs=np.einsum("ij,vis->vjs", f, np.asarray(data.shapedirs)),
        frame_rotation=f,
    )
    mn = BodyModel(native, torch.float64)
    pb = {p.name: p for p in part_moves(quad)}
    pn = {p.name: p for p in part_moves(mn)}
    root = axis_angle_to_matrix(torch.tensor([[0.2, 0.5, -0.1]], dtype=torch.float64))
    for name in ("tail", "ears"):
        for k in range(pb[name].rotations.shape[0]):
            rot = torch.eye(3, dtype=torch.float64).repeat(1, quad.num_joints, 1, 1)
            rot[:, 0] = root
            ob = quad(pose=pb[name].apply(rot, torch.tensor([k])))
            on = mn(pose=pn[name].apply(rot, torch.tensor([k])))
            # the frame turns about the native root joint, so compare root-relative bodies
            vb = ob.vertices - ob.joints[:, :1]
            vn = on.vertices - on.joints[:, :1]
            assert torch.allclose(vb, vn, atol=1e-6), (name, k)  # data stored in float32
