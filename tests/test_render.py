"""Tests of fitting.render: soft silhouette, IoU loss, hard rasteriser and overlay shading."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import trimesh
from scipy import ndimage

from fitting.render import (
    build_edge_topology,
    coverage_mask,
    coverage_mask_triangles,
    rasterize_hard,
    shade_overlay,
    silhouette_iou_loss,
    soft_silhouette,
)


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """Run these (small, latency-bound) tests single-threaded: on a busy 2-core machine, waking
    a second intra-op thread for every small parallel kernel costs milliseconds each."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


def project_perspective(
    verts_cam: torch.Tensor, focal: torch.Tensor, principal: torch.Tensor
) -> torch.Tensor:
    """Pinhole projection: verts_cam (B, V, 3) metres (+Z forward, +Y down), focal (B,) pixels,
    principal (B, 2) pixels -> (B, V, 2) pixel coordinates (x right, y down)."""
    xy = verts_cam[..., :2] / verts_cam[..., 2:3]
    return focal[:, None, None] * xy + principal[:, None, :]


def _rot(angle: float, axis: tuple[float, float, float]) -> np.ndarray:
    return trimesh.transformations.rotation_matrix(angle, axis)[:3, :3]


def _view(
    mesh: trimesh.Trimesh,
    size: int,
    dist: float = 4.0,
    focal: float | None = None,
    rot: np.ndarray | None = None,
    dtype=torch.float64,
):
    """Camera-frame vertices (1, V, 3), pixels (1, V, 2), depth (1, V), faces (F, 3)."""
    v = np.asarray(mesh.vertices, dtype=np.float64)
    if rot is not None:
        v = v @ rot.T
    vc = torch.tensor(v + np.array([0.0, 0.0, dist]), dtype=dtype)[None]
    f = torch.tensor([focal if focal is not None else 1.1 * size], dtype=dtype)
    c = torch.tensor([[size / 2.0, size / 2.0]], dtype=dtype)
    vpx = project_perspective(vc, f, c)
    return vc, vpx, vc[..., 2], torch.as_tensor(np.asarray(mesh.faces), dtype=torch.int64)


def _two_spheres() -> trimesh.Trimesh:
    """A large sphere with a smaller one in front of it: the small sphere's outline is an
    occluded fold inside the silhouette."""
    big = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    small = trimesh.creation.icosphere(subdivisions=3, radius=0.4)
    small.apply_translation([0.25, 0.1, -1.0])
    side = trimesh.creation.icosphere(subdivisions=2, radius=0.35)
    side.apply_translation([1.1, -0.5, 0.0])
    return trimesh.util.concatenate([big, small, side])


def _slow_reference(vpx: np.ndarray, depth: np.ndarray, faces: np.ndarray, h: int, w: int):
    """Per-pixel, per-triangle z-buffer written independently (2x2 solve for barycentrics)."""
    face_index = np.full((h, w), -1, dtype=np.int64)
    zbuf = np.zeros((h, w))
    for i in range(h):
        for j in range(w):
            p = np.array([j + 0.5, i + 0.5])
            best = math.inf
            for fi, (a, b, c) in enumerate(faces):
                m = np.stack([vpx[b] - vpx[a], vpx[c] - vpx[a]], axis=1)
                if abs(np.linalg.det(m)) < 1e-12:
                    continue
                l1, l2 = np.linalg.solve(m, p - vpx[a])
                lam = np.array([1.0 - l1 - l2, l1, l2])
                if (lam < -1e-9).any():
                    continue
                z = 1.0 / (lam / depth[[a, b, c]]).sum()
                if z < best:
                    best = z
                    face_index[i, j] = fi
                    zbuf[i, j] = z
    return face_index, zbuf


# ----------------------------------------------------------------------------- hard rasteriser


def test_rasterize_hard_matches_slow_reference():
    rng = np.random.default_rng(0)
    h, w = 11, 14
    for _ in range(3):
        n_v, n_f = 12, 9
        vpx = rng.uniform(-3.0, 17.0, size=(n_v, 2))
        depth = rng.uniform(1.0, 5.0, size=n_v)
        faces = rng.integers(0, n_v, size=(n_f, 3))
        faces[0] = [0, 0, 1]  # degenerate
        ref_idx, ref_z = _slow_reference(vpx, depth, faces, h, w)
        idx, z = rasterize_hard(
            torch.tensor(vpx)[None], torch.tensor(depth)[None], torch.tensor(faces), (h, w)
        )
        assert (ref_idx >= 0).sum() > 20
        np.testing.assert_array_equal(idx[0].numpy(), ref_idx)
        np.testing.assert_allclose(z[0].numpy(), ref_z, rtol=1e-9, atol=1e-12)


def test_rasterize_hard_batch_near_and_mask():
    mesh = trimesh.creation.icosphere(subdivisions=2)
    _, vpx, depth, faces = _view(mesh, 32)
    vpx2 = torch.cat([vpx, vpx + 40.0])  # second sample entirely off-screen
    depth2 = torch.cat([depth, depth])
    idx, z = rasterize_hard(vpx2, depth2, faces, (32, 32))
    assert idx.shape == (2, 32, 32) and idx.dtype == torch.int64
    assert (idx[0] >= 0).sum() > 200 and (idx[1] < 0).all()
    assert (z[1] == 0).all() and (z[0][idx[0] >= 0] > 2.9).all()
    # Visible surface is the front half of the unit sphere at distance 4: depths in [3, 4].
    zf = z[0][idx[0] >= 0]
    assert float(zf.min()) > 3.0 - 1e-6 and float(zf.max()) < 4.0
    # Triangles behind the near plane and masked triangles are dropped.
    idx_near, _ = rasterize_hard(vpx, depth, faces, (32, 32), near=10.0)
    assert (idx_near < 0).all()
    mask = torch.ones(faces.shape[0], dtype=torch.bool)
    mask[:40] = False
    idx_m, _ = rasterize_hard(vpx, depth, faces, (32, 32), face_mask=mask)
    assert not ((idx_m >= 0) & (idx_m < 40)).any()


def test_coverage_mask_matches_rasterizer():
    mesh = _two_spheres()
    _, vpx, depth, faces = _view(mesh, 64, rot=_rot(0.4, (0, 1, 0)))
    idx, _ = rasterize_hard(vpx, depth, faces, (64, 64), max_pairs=1000)  # exercise chunking
    assert (idx >= 0).sum() > 1000
    assert torch.equal(coverage_mask_triangles(vpx, faces, (64, 64)), idx >= 0)
    assert torch.equal(coverage_mask(vpx, faces, (64, 64)), idx >= 0)


# --------------------------------------------------------------------------- soft silhouette


@pytest.mark.parametrize("name", ["sphere", "torus", "two_spheres"])
def test_soft_matches_hard_at_small_sigma(name):
    meshes = {
        "sphere": trimesh.creation.icosphere(subdivisions=4),
        "torus": trimesh.creation.torus(1.0, 0.35, major_sections=48, minor_sections=24),
        "two_spheres": _two_spheres(),
    }
    size = 192
    _, vpx, depth, faces = _view(
        meshes[name], size, rot=_rot(1.0, (1, 0.2, 0)), dtype=torch.float32
    )
    hard = (rasterize_hard(vpx, depth, faces, (size, size))[0] >= 0).float()
    soft = soft_silhouette(vpx, faces, (size, size), sigma=0.25)
    assert soft.shape == (1, size, size) and soft.dtype == torch.float32
    assert float(soft.min()) >= 0.0 and float(soft.max()) <= 1.0
    iou = 1.0 - float(silhouette_iou_loss(soft, hard)[0])
    assert iou >= 0.98
    # The hard coverage of the soft renderer (winding numbers) agrees with the rasteriser.
    assert torch.equal(soft >= 0.5, hard > 0)


def test_soft_interior_and_exterior_are_hard():
    """Away from the outline the soft silhouette is exactly 0/1: occluded folds (the small
    sphere in front, the torus hole's hidden rim) do not dim the interior."""
    size, sigma, band = 128, 1.5, 4.0
    for mesh, rot in (
        (_two_spheres(), None),
        (trimesh.creation.torus(1.0, 0.35), _rot(1.2, (1, 0, 0))),
    ):
        _, vpx, depth, faces = _view(mesh, size, rot=rot)
        hard = (rasterize_hard(vpx, depth, faces, (size, size))[0] >= 0)[0].numpy()
        soft = soft_silhouette(vpx, faces, (size, size), sigma=sigma, band_sigmas=band)[0]
        far_in = ndimage.distance_transform_edt(hard) > band * sigma + 1.5
        far_out = ndimage.distance_transform_edt(~hard) > band * sigma + 1.5
        assert far_in.sum() > 1000 and far_out.sum() > 1000
        assert (soft.numpy()[far_in] == 1.0).all()
        assert (soft.numpy()[far_out] == 0.0).all()
        # The transition band is populated on both sides of the outline.
        mid = (soft > 0.05) & (soft < 0.95)
        assert mid.sum() > 0.5 * (hard ^ ndimage.binary_erosion(hard)).sum()


def test_soft_silhouette_gradcheck():
    mesh = trimesh.creation.icosphere(subdivisions=1)
    _, vpx, _, faces = _view(mesh, 20, rot=_rot(0.3, (1, 1, 0)))
    v = vpx.clone().requires_grad_(True)

    def fn(x):
        return soft_silhouette(x, faces, (20, 20), sigma=1.5)

    assert torch.autograd.gradcheck(fn, (v,), eps=1e-6, atol=1e-5, rtol=1e-3)


def test_loss_gradient_matches_finite_differences_of_translation():
    mesh = trimesh.creation.torus(1.0, 0.4, major_sections=32, minor_sections=16)
    size = 64
    _, vpx, _, faces = _view(mesh, size, rot=_rot(0.9, (1, 0, 0)))
    target = (
        coverage_mask(vpx + torch.tensor([2.3, -1.7], dtype=torch.float64), faces, (size, size))
    ).double()

    def loss_of(t):
        s = soft_silhouette(vpx + t, faces, (size, size), sigma=2.0)
        return silhouette_iou_loss(s, target)[0]

    t = torch.zeros(2, dtype=torch.float64, requires_grad=True)
    loss_of(t).backward()
    grad = t.grad.clone()
    step = 1e-4
    fd = torch.zeros(2, dtype=torch.float64)
    for k in range(2):
        e = torch.zeros(2, dtype=torch.float64)
        e[k] = step
        with torch.no_grad():
            fd[k] = (loss_of(e) - loss_of(-e)) / (2 * step)
    assert float(grad.norm()) > 1e-3
    torch.testing.assert_close(grad, fd, rtol=2e-3, atol=1e-6)
    # Moving towards the target (+x, -y) decreases the loss.
    assert grad[0] < 0 and grad[1] > 0


def test_recovers_translation_and_scale():
    mesh = trimesh.creation.torus(1.0, 0.4, major_sections=32, minor_sections=16)
    size = 64
    _, vpx, _, faces = _view(mesh, size, rot=_rot(1.0, (1, 0, 0)), dtype=torch.float32)
    centre = torch.tensor([size / 2.0, size / 2.0])
    base = vpx - centre

    def place(scale, shift):
        return base * scale + centre + shift

    true_scale, true_shift = torch.tensor(1.2), torch.tensor([3.1, -2.4])
    target = coverage_mask(place(true_scale, true_shift), faces, (size, size)).float()
    log_scale = torch.zeros((), requires_grad=True)
    shift = torch.zeros(2, requires_grad=True)
    opt = torch.optim.Adam([{"params": [shift], "lr": 0.3}, {"params": [log_scale], "lr": 0.03}])
    for it in range(120):
        sigma = 2.0 if it < 80 else 0.7
        opt.zero_grad()
        s = soft_silhouette(place(log_scale.exp(), shift), faces, (size, size), sigma=sigma)
        silhouette_iou_loss(s, target).sum().backward()
        opt.step()
    assert abs(float(log_scale.detach().exp()) - 1.2) < 0.01
    assert float((shift.detach() - true_shift).abs().max()) < 0.15


def test_samples_are_independent():
    mesh = _two_spheres()
    size = 48
    _, vpx, _, faces = _view(mesh, size, rot=_rot(0.5, (0, 1, 0)), dtype=torch.float32)
    target = torch.zeros(3, size, size)
    target[:, 10:40, 8:30] = 1.0
    base = torch.cat([vpx, vpx * 0.9 + 3.0, vpx + torch.tensor([5.0, -4.0])])

    def run(v, mask=None):
        v = v.clone().requires_grad_(True)
        s = soft_silhouette(v, faces, (size, size), sigma=1.0, face_mask=mask)
        silhouette_iou_loss(s, target[: v.shape[0]]).sum().backward()
        return s.detach(), v.grad

    s_a, g_a = run(base)
    changed = base.clone()
    changed[1] = changed[1] * 1.3 - 7.0
    mask = torch.ones(3, faces.shape[0], dtype=torch.bool)
    mask[1, ::3] = False
    s_b, g_b = run(changed, mask)
    for k in (0, 2):
        assert torch.equal(s_a[k], s_b[k])
        assert torch.equal(g_a[k], g_b[k])
    assert not torch.equal(s_a[1], s_b[1])
    # A batch equals the samples rendered one by one.
    s_1, g_1 = run(base[2:3])
    assert torch.equal(s_1[0], s_a[2]) and torch.equal(g_1[0], g_a[2])


def test_empty_offscreen_and_full_frame():
    mesh = trimesh.creation.icosphere(subdivisions=2)
    size = 32
    _, vpx, _, faces = _view(mesh, size, dtype=torch.float32)
    far = (vpx + 500.0).requires_grad_(True)
    s = soft_silhouette(far, faces, (size, size))
    assert (s == 0).all()
    target = torch.zeros(1, size, size)
    target[0, 4:9, 4:9] = 1
    loss = silhouette_iou_loss(s, target)
    loss.sum().backward()
    assert float(loss.detach()[0]) == 1.0 and (far.grad == 0).all()
    # Partially off-screen: still consistent with the hard rasteriser.
    part = vpx + torch.tensor([14.0, -9.0])
    hard = coverage_mask(part, faces, (size, size))
    soft = soft_silhouette(part, faces, (size, size), sigma=0.5)
    assert 0 < hard.sum() < 0.5 * hard.numel()
    assert torch.equal(soft >= 0.5, hard)
    # A mesh whose silhouette contains the whole image renders as all ones.
    big = (vpx - size / 2) * 10.0 + size / 2
    assert (soft_silhouette(big, faces, (size, size)) == 1).all()
    # No faces at all.
    none = soft_silhouette(vpx, faces[:0], (size, size))
    assert none.shape == (1, size, size) and (none == 0).all()


def test_degenerate_and_nonfinite_vertices():
    mesh = trimesh.creation.icosphere(subdivisions=2)
    size = 32
    _, vpx, _, faces = _view(mesh, size)
    ref = soft_silhouette(vpx, faces, (size, size))
    # Zero-area triangles glued onto the mesh change nothing.
    extra = torch.tensor([[0, 0, 1], [5, 5, 5], [2, 3, 2]])
    degenerate = soft_silhouette(vpx, torch.cat([faces, extra]), (size, size))
    assert torch.equal(degenerate, ref)
    # A NaN vertex disables its faces but leaves everything finite.
    v = vpx.clone()
    v[0, 0, 0] = float("nan")
    v[0, 1, 1] = float("inf")
    v.requires_grad_(True)
    s = soft_silhouette(v, faces, (size, size))
    assert torch.isfinite(s).all()
    s.sum().backward()
    assert torch.isfinite(v.grad).all() and (v.grad[0, :2] == 0).all()
    ok = ~(faces == 0).any(1) & ~(faces == 1).any(1)
    assert torch.equal(s >= 0.5, coverage_mask_triangles(vpx, faces, (size, size), face_mask=ok))


def test_same_faces_tensor_changed_in_place_is_seen():
    """A fit renders the same faces tensor every iteration, so its index range and edge
    topology are remembered for that tensor; an in-place change must still be seen (a stale
    topology would render the old mesh, a stale range would let a bad index through)."""
    mesh = trimesh.creation.icosphere(subdivisions=2)
    size = 32
    _, vpx, _, faces = _view(mesh, size)
    faces = faces.clone()
    before = soft_silhouette(vpx, faces, (size, size))
    half = faces.shape[0] // 2
    faces[half:] = faces[:1]  # in place: half of the sphere's faces become copies of one
    after = soft_silhouette(vpx, faces, (size, size))
    assert not torch.equal(after, before)
    bad = faces.clone()
    soft_silhouette(vpx, bad, (size, size))
    bad[0, 0] = vpx.shape[1]  # in place: an index past the last vertex
    with pytest.raises(ValueError, match="outside"):
        soft_silhouette(vpx, bad, (size, size))
    assert torch.equal(after, soft_silhouette(vpx, faces.clone(), (size, size)))


def test_random_soups_winding_coverage():
    """Inconsistently wound, non-manifold triangle soups with masks: the contour-only coverage
    (winding numbers) equals per-triangle coverage."""
    rng = np.random.default_rng(1)
    for _ in range(4):
        v = torch.tensor(rng.uniform(-5, 40, size=(3, 25, 2)))
        f = torch.tensor(rng.integers(0, 25, size=(40, 3)))
        mask = torch.tensor(rng.uniform(size=(3, 40)) > 0.25)
        idx, _ = rasterize_hard(v, torch.ones(3, 25), f, (30, 36), face_mask=mask)
        ref = idx >= 0
        assert ref.sum() > 500
        assert torch.equal(coverage_mask(v, f, (30, 36), face_mask=mask), ref)
        soft = soft_silhouette(v, f, (30, 36), sigma=0.8, face_mask=mask)
        assert torch.equal(soft >= 0.5, ref)


def test_soft_validates_inputs():
    v = torch.zeros(1, 3, 2)
    f = torch.tensor([[0, 1, 2]])
    with pytest.raises(ValueError):
        soft_silhouette(v, f, (8, 8), sigma=0.0)
    with pytest.raises(ValueError):
        soft_silhouette(v[0], f, (8, 8))
    with pytest.raises(ValueError):
        soft_silhouette(v, torch.tensor([[0, 1, 3]]), (8, 8))
    with pytest.raises(ValueError):
        rasterize_hard(v, torch.ones(1, 4), f, (8, 8))


# ----------------------------------------------------------------------------------- loss


def test_iou_loss_values():
    a = torch.zeros(4, 6, 6)
    b = torch.zeros(4, 6, 6)
    a[0, :3] = 1
    b[0, :3] = 1  # identical
    a[1, :3] = 1
    b[1, 3:] = 1  # disjoint
    a[2, :4] = 1
    b[2, 2:] = 1  # overlap 2 rows of 6 -> IoU 2/6
    # sample 3: both empty
    loss = silhouette_iou_loss(a, b)
    torch.testing.assert_close(loss, torch.tensor([0.0, 1.0, 1 - 2 / 6, 0.0]))
    valid = torch.ones(6, 6)
    valid[4:] = 0
    torch.testing.assert_close(silhouette_iou_loss(a, b, valid)[2], torch.tensor(1 - 2 / 4))
    soft = torch.full((1, 4, 4), 0.5, requires_grad=True)
    tgt = torch.zeros(1, 4, 4)
    tgt[0, :2] = 1
    silhouette_iou_loss(soft, tgt).sum().backward()
    assert (soft.grad[0, :2] < 0).all() and (soft.grad[0, 2:] > 0).all()


# ------------------------------------------------------------------------------ topology


def test_edge_topology():
    mesh = trimesh.creation.icosphere(subdivisions=2)
    faces = torch.tensor(mesh.faces)
    topo = build_edge_topology(faces)
    n_f = faces.shape[0]
    assert topo.edge_verts.shape == (3 * n_f // 2, 2)
    assert (topo.edge_faces >= 0).all() and (topo.opposite >= 0).all()
    # Consistently oriented closed mesh: each edge is traversed once in each direction.
    assert (topo.edge_dir.sum(1) == 0).all()
    # Open mesh: a single triangle has three boundary edges.
    single = build_edge_topology(torch.tensor([[0, 1, 2]]))
    assert single.edge_verts.shape == (3, 2) and (single.edge_faces[:, 1] == -1).all()


# ------------------------------------------------------------------------------- overlay


def test_shade_overlay():
    mesh = trimesh.creation.icosphere(subdivisions=3)
    size = 48
    vc, vpx, depth, faces = _view(mesh, size)
    img = np.full((size, size, 3), 30, dtype=np.uint8)
    out = shade_overlay(img, vpx[0], depth[0], faces, vc[0], color=(1.0, 0.5, 0.0), alpha=1.0)
    assert out.shape == img.shape and out.dtype == np.uint8
    fg = (rasterize_hard(vpx, depth, faces, (size, size))[0] >= 0)[0].numpy()
    assert (out[~fg] == 30).all() and (out[fg] != 30).any(axis=1).all()
    # Lambert: the centre of the sphere faces the camera, the rim is oblique.
    c = size // 2
    assert out[c, c, 0] > 240 and out[c, c, 0] > out[fg][:, 0].min() + 60
    assert (out[fg][:, 2] == 0).all()  # blue channel of colour (1, 0.5, 0)
    same = shade_overlay(img, vpx[0], depth[0], faces, vc[0], alpha=0.0)
    assert (same == img).all()
