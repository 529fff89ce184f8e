"""LBS/FK: gradients in float64, and agreement with an independent slow reference."""

import numpy as np
import torch

from bodymodels.lbs import blend_shapes, forward_kinematics, lbs, pose_features, regress_joints
from bodymodels.model import BodyModel
from bodymodels.rotations import axis_angle_to_matrix
from tests.conftest import make_tiny_model


def rodrigues_np(r: np.ndarray) -> np.ndarray:
    t = np.linalg.norm(r)
    if t < 1e-12:
        return np.eye(3)
    k = r / t
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(t) * kx + (1 - np.cos(t)) * kx @ kx


def reference_body(data, betas, aa, transl):
    """Per-vertex loop over explicit world transforms (no shared code with bodymodels.lbs)."""
    v = data.v_template + np.tensordot(data.shapedirs[..., : len(betas)], betas, axes=([2], [0]))
    jrest = np.asarray(data.j_regressor) @ v
    rots = [rodrigues_np(a) for a in aa]
    if data.posedirs is not None:
        feat = np.concatenate([(rots[j] - np.eye(3)).ravel() for j in range(1, len(rots))])
        v = v + np.tensordot(data.posedirs, feat, axes=([2], [0]))
    world_r, world_t = [], []
    for j, p in enumerate(data.parents):
        if p < 0:
            world_r.append(rots[j])
            world_t.append(jrest[j])
        else:
            world_r.append(world_r[p] @ rots[j])
            world_t.append(world_r[p] @ (jrest[j] - jrest[p]) + world_t[p])
    out = np.zeros_like(v)
    for i in range(len(v)):
        for j in range(len(rots)):
            out[i] += data.weights[i, j] * (world_r[j] @ (v[i] - jrest[j]) + world_t[j])
    return out + transl, np.array(world_t) + transl


def test_model_matches_slow_reference_float64():
    data = make_tiny_model(num_joints=6, num_vertices=30)
    model = BodyModel(data, dtype=torch.float64)
    rng = np.random.default_rng(3)
    for _ in range(3):
        betas, aa, tr = rng.normal(size=3), rng.normal(size=(6, 3)), rng.normal(size=3)
        out = model(torch.tensor(betas)[None], torch.tensor(aa)[None], torch.tensor(tr)[None])
        ref_v, ref_j = reference_body(data, betas, aa, tr)
        np.testing.assert_allclose(out.vertices[0].numpy(), ref_v, atol=1e-12)
        np.testing.assert_allclose(out.joints[0].numpy(), ref_j, atol=1e-12)


def test_lbs_gradcheck_float64():
    data = make_tiny_model(num_joints=4, num_vertices=8)
    t = {
        k: torch.tensor(np.asarray(getattr(data, k)), dtype=torch.float64)
        for k in ("v_template", "shapedirs", "weights", "posedirs")
    }
    jreg = torch.tensor(data.j_regressor, dtype=torch.float64)

    def f(betas, aa, template):
        v, j = lbs(
            betas,
            axis_angle_to_matrix(aa),
            template,
            t["shapedirs"],
            jreg,
            t["weights"],
            data.parents,
            t["posedirs"],
        )
        return v, j

    betas = torch.randn(2, 3, dtype=torch.float64, requires_grad=True)
    aa = torch.randn(2, 4, 3, dtype=torch.float64, requires_grad=True)
    tpl = t["v_template"].clone().requires_grad_(True)
    assert torch.autograd.gradcheck(f, (betas, aa, tpl))


def test_fk_gradcheck_and_zero_pose():
    parents = [-1, 0, 1, 1, 3]
    rest = torch.randn(1, 5, 3, dtype=torch.float64, requires_grad=True)
    aa = torch.randn(1, 5, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(
        lambda a, r: forward_kinematics(axis_angle_to_matrix(a), r, parents), (aa, rest)
    )
    joints, rel = forward_kinematics(
        torch.eye(3, dtype=torch.float64).expand(1, 5, 3, 3), rest, parents
    )
    assert torch.allclose(joints, rest) and torch.allclose(
        rel, torch.eye(4, dtype=torch.float64).expand(1, 5, 4, 4)
    )


def test_helpers_shapes_and_sparse_regressor():
    data = make_tiny_model()
    v = torch.randn(2, 12, 3, dtype=torch.float64)
    dense = torch.tensor(data.j_regressor, dtype=torch.float64)
    assert torch.allclose(regress_joints(v, dense), regress_joints(v, dense.to_sparse()))
    assert blend_shapes(
        torch.zeros(2, 2, dtype=torch.float64), torch.tensor(data.shapedirs)
    ).shape == (2, 12, 3)
    assert pose_features(torch.eye(3).expand(2, 4, 3, 3)).abs().max() == 0
