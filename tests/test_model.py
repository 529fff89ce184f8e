"""BodyModel: pose formats, dtypes, batching, keypoints."""

import numpy as np
import pytest
import torch

from bodymodels.model import BodyModel
from bodymodels.rotations import axis_angle_to_matrix, matrix_to_rot6d
from tests.conftest import make_tiny_model


def test_pose_formats_agree_and_dtypes():
    data = make_tiny_model()
    m64 = BodyModel(data, dtype=torch.float64)
    m32 = BodyModel(data, dtype=torch.float32)
    aa = torch.randn(3, 4, 3, dtype=torch.float64)
    rot = axis_angle_to_matrix(aa)
    ref = m64(torch.randn(3, 3, dtype=torch.float64) * 0, aa).vertices
    for pose in (aa.reshape(3, 12), rot, matrix_to_rot6d(rot)):
        assert torch.allclose(m64(pose=pose).vertices, ref, atol=1e-10)
    out32 = m32(pose=aa.float())
    assert out32.vertices.dtype == torch.float32
    assert torch.allclose(out32.vertices.double(), ref, atol=1e-5)


def test_batch_independence_and_translation():
    m = BodyModel(make_tiny_model(), dtype=torch.float64)
    betas = torch.randn(4, 3, dtype=torch.float64)
    aa = torch.randn(4, 4, 3, dtype=torch.float64)
    tr = torch.randn(4, 3, dtype=torch.float64)
    full = m(betas, aa, tr)
    for i in range(4):
        one = m(betas[i : i + 1], aa[i : i + 1], tr[i : i + 1])
        assert torch.allclose(one.vertices[0], full.vertices[i], atol=1e-12)
    shifted = m(betas, aa, tr + 1.0)
    assert torch.allclose(shifted.joints - full.joints, torch.ones_like(full.joints))


def test_fewer_betas_and_errors():
    m = BodyModel(make_tiny_model(), dtype=torch.float64)
    a = m(torch.zeros(1, 1, dtype=torch.float64)).vertices
    b = m(batch_size=1).vertices
    assert torch.allclose(a, b)
    with pytest.raises(ValueError, match="components"):
        m(torch.zeros(1, 5, dtype=torch.float64))
    with pytest.raises(ValueError, match="batch size"):
        m(torch.zeros(2, 3, dtype=torch.float64), torch.zeros(3, 4, 3, dtype=torch.float64))


def test_keypoints_regression_and_defined_mask():
    data = make_tiny_model()
    k = 17
    jw = np.zeros((k, 4))
    vw = np.zeros((k, 12))
    jw[0, 2] = 1.0
    vw[1, 5] = 1.0
    data.keypoint_regressors = {"coco17": (jw, vw)}
    data.validate()
    m = BodyModel(data, dtype=torch.float64)
    out = m(pose=torch.randn(2, 4, 3, dtype=torch.float64))
    kp = out.keypoints("coco17")
    assert kp.shape == (2, 17, 3)
    assert torch.allclose(kp[:, 0], out.joints[:, 2]) and torch.allclose(
        kp[:, 1], out.vertices[:, 5]
    )
    fast, joints = m.keypoints("coco17", pose=torch.randn(2, 4, 3, dtype=torch.float64))
    assert fast.shape == (2, 17, 3) and joints.shape == (2, 4, 3)
    pose = torch.randn(3, 4, 3, dtype=torch.float64)
    betas = torch.randn(3, 3, dtype=torch.float64)
    full = m(betas, pose)
    fast, joints = m.keypoints("coco17", betas, pose)
    assert torch.allclose(fast, full.keypoints("coco17"), atol=1e-12)
    assert torch.allclose(joints, full.joints, atol=1e-12)
    assert m.keypoint_defined("coco17").tolist() == [True, True] + [False] * 15
    with pytest.raises(KeyError, match="no regressor"):
        out.keypoints("mpii16")
    with pytest.raises(KeyError, match="unknown keypoint layout"):
        out.keypoints("nope")


def test_frame_rotation_composes_into_root():
    data = make_tiny_model(posedirs=False)
    plain = BodyModel(data, dtype=torch.float64)
    rz = axis_angle_to_matrix(torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)).numpy()
    data.frame_rotation = rz
    rotated = BodyModel(data, dtype=torch.float64)
    aa = torch.randn(1, 4, 3, dtype=torch.float64)
    aa[:, 0] = 0
    a, b = plain(pose=aa), rotated(pose=aa)
    root = a.joints[0, 0]
    expect = (a.vertices[0] - root) @ torch.tensor(rz).T + root
    assert torch.allclose(b.vertices[0], expect, atol=1e-12)


@pytest.mark.parametrize("posedirs", [True, False])
def test_fast_keypoints_match_full_forward_dense_regressor(posedirs):
    """Keypoint-space skinning equals regressing the skinned mesh, values and gradients,
    with dense vertex weights, pose correctives, truncated betas and translation."""
    rng = np.random.default_rng(3)
    data = make_tiny_model(posedirs=posedirs)
    v, j = data.v_template.shape[0], len(data.parents)
    jw = rng.normal(size=(17, j)) * 0.3
    vw = rng.normal(size=(17, v)) * (rng.random((17, v)) < 0.5)
    data.keypoint_regressors = {"coco17": (jw, vw)}
    data.validate()
    m = BodyModel(data, dtype=torch.float64)
    betas = torch.randn(3, 2, dtype=torch.float64, requires_grad=True)  # fewer than S
    pose = torch.randn(3, j, 3, dtype=torch.float64, requires_grad=True)
    tr = torch.randn(3, 3, dtype=torch.float64, requires_grad=True)
    fast, joints = m.keypoints("coco17", betas, pose, tr)
    full = m(betas, pose, tr)
    ref = full.keypoints("coco17")
    assert torch.allclose(fast, ref, atol=1e-12)
    assert torch.allclose(joints, full.joints, atol=1e-12)
    w = torch.randn_like(ref)
    g_fast = torch.autograd.grad((fast * w).sum(), (betas, pose, tr))
    g_ref = torch.autograd.grad((ref * w).sum(), (betas, pose, tr))
    for a, b in zip(g_fast, g_ref, strict=True):
        assert torch.allclose(a, b, atol=1e-10)


@pytest.mark.parametrize("spec", ["builtin_human", "builtin_quadruped"])
def test_fast_keypoints_match_full_forward_builtin(spec):
    from bodymodels import load_model

    m = BodyModel(load_model(spec), dtype=torch.float64)
    g = torch.Generator().manual_seed(0)
    betas = torch.randn(2, m.num_betas, generator=g, dtype=torch.float64)
    pose = torch.randn(2, m.num_joints, 3, generator=g, dtype=torch.float64) * 0.3
    tr = torch.randn(2, 3, generator=g, dtype=torch.float64)
    full = m(betas, pose, tr)
    for layout in m.layouts:
        fast, _ = m.keypoints(layout, betas, pose, tr)
        assert torch.allclose(fast, full.keypoints(layout), atol=1e-10), layout
        # regress_keypoints reads only the vertices the layout uses: the dense product
        jw, vw = m._kp_buffers(layout)
        dense = jw @ full.joints + vw @ full.vertices
        torch.testing.assert_close(full.keypoints(layout), dense, rtol=1e-12, atol=1e-12)
