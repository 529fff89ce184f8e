"""LBS/FK: gradients in float64, and agreement with an independent slow reference."""

import math

import numpy as np
import pytest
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


@pytest.mark.parametrize("method", ["levels", "jump"])
def test_fk_gradcheck_and_zero_pose(method):
    parents = [-1, 0, 1, 1, 3]
    rest = torch.randn(1, 5, 3, dtype=torch.float64, requires_grad=True)
    aa = torch.randn(1, 5, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(
        lambda a, r: forward_kinematics(axis_angle_to_matrix(a), r, parents, method), (aa, rest)
    )
    joints, rel = forward_kinematics(
        torch.eye(3, dtype=torch.float64).expand(1, 5, 3, 3), rest, parents, method
    )
    assert torch.allclose(joints, rest) and torch.allclose(
        rel, torch.eye(4, dtype=torch.float64).expand(1, 5, 4, 4)
    )


def _fk_reference(rot, rest, parents):
    """Joint-by-joint 4x4 chain products (independent of both implementations)."""
    b, j = rest.shape[:2]
    g = [None] * j
    for k in range(j):
        local = torch.eye(4, dtype=rot.dtype).repeat(b, 1, 1)
        local[:, :3, :3] = rot[:, k]
        local[:, :3, 3] = rest[:, k] - (rest[:, parents[k]] if parents[k] >= 0 else 0)
        g[k] = local if parents[k] < 0 else g[parents[k]] @ local
    return torch.stack([m[:, :3, 3] for m in g], 1)


@pytest.mark.parametrize("depth_tree", ["chain", "branchy"])
def test_fk_jump_equals_levels_and_reference(depth_tree):
    rng = torch.Generator().manual_seed(1)
    if depth_tree == "chain":  # depth 12: 4 jumping steps must reach the root exactly
        parents = [-1] + list(range(12))
    else:
        parents = [-1, 0, 1, 2, 0, 4, 5, 6, 7, 2, 9, 0, 11, 11, 13, 14, 15, 16, 17]
    j = len(parents)
    rot = axis_angle_to_matrix(torch.randn(3, j, 3, generator=rng, dtype=torch.float64))
    rest = torch.randn(3, j, 3, generator=rng, dtype=torch.float64)
    ref = _fk_reference(rot, rest, parents)
    for method in ("levels", "jump", "auto"):
        joints, rel = forward_kinematics(rot, rest, parents, method)
        assert torch.allclose(joints, ref, atol=1e-12), method
        # rel maps each rest joint to its posed position
        mapped = (rel[..., :3, :3] @ rest[..., None])[..., 0] + rel[..., :3, 3]
        assert torch.allclose(mapped, ref, atol=1e-12), method
    with pytest.raises(ValueError, match="method"):
        forward_kinematics(rot, rest, parents, "fast")


def test_helpers_shapes_and_sparse_regressor():
    data = make_tiny_model()
    v = torch.randn(2, 12, 3, dtype=torch.float64)
    dense = torch.tensor(data.j_regressor, dtype=torch.float64)
    assert torch.allclose(regress_joints(v, dense), regress_joints(v, dense.to_sparse()))
    assert blend_shapes(
        torch.zeros(2, 2, dtype=torch.float64), torch.tensor(data.shapedirs)
    ).shape == (2, 12, 3)
    assert pose_features(torch.eye(3).expand(2, 4, 3, 3)).abs().max() == 0


_TREES = {
    "chain": [-1] + list(range(12)),
    "branchy": [-1, 0, 1, 2, 0, 4, 5, 6, 7, 2, 9, 0, 11, 11, 13, 14, 15, 16, 17],
}


@pytest.mark.parametrize("tree", ["chain", "branchy", "builtin_quadruped", "builtin_human"])
@pytest.mark.parametrize("method", ["levels", "jump"])
@pytest.mark.parametrize("homogeneous", [True, False])
def test_fk_closed_form_gradient_equals_autograd(tree, method, homogeneous):
    """forward_kinematics' hand-written gradient (_ForwardKinematics) equals the reference's
    autograd gradient for rotations and rest joints, taken together and one at a time; the
    values are bit-identical, in float32 too."""
    from bodymodels import load_model
    from bodymodels.lbs import reference_forward_kinematics

    parents = _TREES.get(tree) or [int(p) for p in load_model(tree).parents]
    j = len(parents)
    g = torch.Generator().manual_seed(3)
    for dtype in (torch.float64, torch.float32):
        aa = torch.randn(3, j, 3, generator=g, dtype=torch.float64).to(dtype)
        rot = axis_angle_to_matrix(aa).requires_grad_(True)
        rest = torch.randn(3, j, 3, generator=g, dtype=torch.float64).to(dtype)
        rest.requires_grad_(True)
        fast = forward_kinematics(rot, rest, parents, method, homogeneous)
        slow = reference_forward_kinematics(rot, rest, parents, method, homogeneous)
        assert all(torch.equal(a, b) for a, b in zip(fast, slow, strict=True))
        if dtype == torch.float32:
            continue
        w = [torch.randn(x.shape, generator=g, dtype=dtype) for x in fast]
        for ins in ((rot, rest), (rot,), (rest,)):
            gf = torch.autograd.grad(
                sum((o * k).sum() for o, k in zip(fast, w, strict=True)), ins, retain_graph=True
            )
            gs = torch.autograd.grad(
                sum((o * k).sum() for o, k in zip(slow, w, strict=True)), ins, retain_graph=True
            )
            for a, b in zip(gf, gs, strict=True):
                torch.testing.assert_close(a, b, rtol=1e-11, atol=1e-11)
        # only the posed joints (no transforms) or only the transforms
        (g1,) = torch.autograd.grad(fast[0].sum(), rot, retain_graph=True)
        (g2,) = torch.autograd.grad(slow[0].sum(), rot, retain_graph=True)
        torch.testing.assert_close(g1, g2, rtol=1e-11, atol=1e-11)


def test_fk_gradients_of_matrices_off_the_rotation_group_and_second_derivatives():
    """The closed form assumes W^-1 = W^T; inputs that are not rotations are differentiated by
    the reference (gradcheck passes; with the orthonormality check disabled it fails, so the
    check is what makes it pass), and second derivatives go through the reference."""
    from torch.autograd.gradcheck import GradcheckError

    import bodymodels.lbs as lbs_mod

    parents = _TREES["branchy"]
    g = torch.Generator().manual_seed(5)
    rot = axis_angle_to_matrix(torch.randn(2, len(parents), 3, generator=g, dtype=torch.float64))
    bent = 1.2 * rot + 0.1 * torch.randn(rot.shape, generator=g, dtype=torch.float64)
    bent.requires_grad_(True)
    rest = torch.randn(2, len(parents), 3, generator=g, dtype=torch.float64, requires_grad=True)

    def fk(r, j):
        return forward_kinematics(r, j, parents)

    assert torch.autograd.gradcheck(fk, (bent, rest))
    # a rotation batched with a non-rotation: its gradient is the one it has alone
    mixed = torch.cat([rot[:1], bent[1:].detach()]).requires_grad_(True)
    w = [torch.randn(x.shape, generator=g, dtype=torch.float64) for x in fk(mixed, rest)]
    loss = lambda r, j: sum((o * k[: r.shape[0]]).sum() for o, k in zip(fk(r, j), w, strict=True))  # noqa: E731
    together = torch.autograd.grad(loss(mixed, rest), (mixed, rest))
    alone = rot[:1].clone().requires_grad_(True)
    by_itself = torch.autograd.grad(loss(alone, rest[:1]), (alone, rest))
    assert torch.equal(together[0][0], by_itself[0][0])
    assert torch.equal(together[1][0], by_itself[1][0])
    old = lbs_mod.ORTHONORMAL_TOL_EPS
    try:
        lbs_mod.ORTHONORMAL_TOL_EPS = math.inf
        with pytest.raises(GradcheckError):
            torch.autograd.gradcheck(fk, (bent, rest))
    finally:
        lbs_mod.ORTHONORMAL_TOL_EPS = old
    at_rot = rot[:1].clone().requires_grad_(True)
    assert torch.autograd.gradcheck(fk, (at_rot, rest[:1]))  # every matrix direction
    assert torch.autograd.gradgradcheck(fk, (at_rot, rest[:1]))


@pytest.mark.filterwarnings("ignore:`torch.jit.script` is deprecated:DeprecationWarning")
def test_closed_form_gradients_give_way_to_forward_mode_and_torch_func():
    """Rodrigues' and forward kinematics' hand-written backward passes are reverse mode only:
    forward-mode AD and torch.func transforms (jacrev, jacfwd, grad under vmap) take the
    autograd reference and agree with it."""
    from bodymodels.lbs import reference_forward_kinematics
    from bodymodels.rotations import reference_axis_angle_to_matrix

    g = torch.Generator().manual_seed(8)
    x = torch.randn(4, 3, generator=g, dtype=torch.float64, requires_grad=True)
    fast, slow = axis_angle_to_matrix, reference_axis_angle_to_matrix
    torch.testing.assert_close(torch.func.jacrev(fast)(x.detach()), torch.func.jacrev(slow)(x))
    torch.testing.assert_close(torch.func.jacfwd(fast)(x), torch.func.jacfwd(slow)(x))
    with torch.autograd.forward_ad.dual_level():
        dual = torch.autograd.forward_ad.make_dual(x, torch.ones_like(x))
        tf = torch.autograd.forward_ad.unpack_dual(fast(dual)).tangent
        ts = torch.autograd.forward_ad.unpack_dual(slow(dual)).tangent
    torch.testing.assert_close(tf, ts)
    parents = _TREES["branchy"]
    rot = axis_angle_to_matrix(torch.randn(3, len(parents), 3, generator=g, dtype=torch.float64))
    rest = torch.randn(3, len(parents), 3, generator=g, dtype=torch.float64)

    def energy(fk):
        return lambda r, j: sum(o.square().sum() for o in fk(r[None], j[None], parents))

    per_sample = torch.func.vmap(torch.func.grad(energy(forward_kinematics), argnums=(0, 1)))
    ref = torch.func.vmap(torch.func.grad(energy(reference_forward_kinematics), argnums=(0, 1)))
    for a, b in zip(per_sample(rot, rest), ref(rot, rest), strict=True):
        torch.testing.assert_close(a, b)
