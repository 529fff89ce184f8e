"""Crop grids and the mask-outline term (fitting.silhouette): outline sampling, values against a
slow reference, gradients, chunking, per-sample independence, and that it sees a tail the
negative IoU barely does."""

import math

import numpy as np
import pytest
import torch

import fitting.silhouette as fs
from bodymodels import BodyModel, load_model
from bodymodels.rotations import axis_angle_to_matrix
from fitting.camera import project_perspective
from fitting.parts import part_moves
from fitting.render import coverage_mask
from fitting.silhouette import (
    OUTLINE_POINTS,
    make_crop_grid,
    mask_outline,
    outline_term,
    silhouette_term,
)
from fitting.synthetic import make_synthetic


def _grid(outline, valid, resolution=32):
    b = outline.shape[0]
    return fs.CropGrid(
        origin=torch.zeros(b, 2, dtype=torch.float64),
        scale=torch.ones(b, dtype=torch.float64),
        resolution=resolution,
        target=torch.zeros(b, resolution, resolution, dtype=torch.float64),
        outline=outline,
        outline_valid=valid,
    )


def _reference(verts, depth, outline, valid, s):
    """Loops: mean over outline points of gmof(min over vertices in front of the camera)."""
    out = []
    for b in range(verts.shape[0]):
        if not valid[b]:
            out.append(0.0)
            continue
        acc = 0.0
        for p in outline[b].tolist():
            best = math.inf
            for v, z in zip(verts[b].tolist(), depth[b].tolist(), strict=True):
                if z > 1e-3:
                    best = min(best, (p[0] - v[0]) ** 2 + (p[1] - v[1]) ** 2)
            acc += s * s * best / (s * s + best) / (s * s)
        out.append(acc / outline.shape[1])
    return torch.tensor(out, dtype=torch.float64)


def test_mask_outline_lies_on_the_boundary():
    m = np.zeros((20, 30), bool)
    m[4:12, 5:25] = True
    pts = mask_outline(m, 50)
    assert pts.shape == (50, 2)
    x, y = pts[:, 0] - 0.5, pts[:, 1] - 0.5  # back to pixel indices
    assert np.allclose(x, x.round()) and np.allclose(y, y.round())
    on_edge = (x == 5) | (x == 24) | (y == 4) | (y == 11)
    assert on_edge.all() and m[y.astype(int), x.astype(int)].all()
    # spread along the whole outline: every side is visited
    assert {5, 24} <= set(x.astype(int)) and {4, 11} <= set(y.astype(int))
    assert mask_outline(np.zeros((5, 5), bool), 8).shape == (0, 2)
    # fewer boundary pixels than points: repeats
    one = np.zeros((5, 5), bool)
    one[2, 3] = True
    assert np.allclose(mask_outline(one, 4), [[3.5, 2.5]] * 4)


def test_crop_grid_carries_outlines_of_its_targets():
    mask = np.zeros((64, 64), bool)
    mask[10:40, 20:50] = True
    bbox = torch.tensor([[20.0, 10.0, 30.0, 30.0], [0.0, 0.0, 10.0, 10.0]])
    grid = make_crop_grid(bbox, [mask, np.zeros((64, 64), bool)], 48, torch.float64)
    assert grid.outline.shape == (2, OUTLINE_POINTS, 2)
    assert grid.outline_valid.tolist() == [True, False]
    u = (grid.outline[0] - 0.5).round().long()
    assert (grid.target[0][u[:, 1], u[:, 0]] > 0.5).all()
    sub = grid.index(torch.tensor([1, 0]))
    assert torch.equal(sub.outline[1], grid.outline[0]) and sub.outline_valid.tolist() == [
        False,
        True,
    ]


def test_outline_term_matches_slow_reference():
    gen = torch.Generator().manual_seed(0)
    b, v, p = 3, 7, 5
    verts = torch.rand(b, v, 2, generator=gen, dtype=torch.float64) * 32
    depth = torch.rand(b, v, generator=gen, dtype=torch.float64) + 0.5
    depth[0, :3] = -1.0  # behind the camera: never the nearest
    outline = torch.rand(b, p, 2, generator=gen, dtype=torch.float64) * 32
    valid = torch.tensor([True, True, False])
    grid = _grid(outline, valid)
    got = outline_term(verts, depth, grid, 0.1)
    want = _reference(verts, depth, outline, valid, 0.1 * 32)
    torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)
    assert got[2] == 0 and (got[:2] > 0).all() and (got < 1).all()


def test_outline_term_gradcheck():
    gen = torch.Generator().manual_seed(1)
    verts = (torch.rand(2, 6, 2, generator=gen, dtype=torch.float64) * 32).requires_grad_(True)
    depth = torch.ones(2, 6, dtype=torch.float64)
    grid = _grid(
        torch.rand(2, 4, 2, generator=gen, dtype=torch.float64) * 32, torch.ones(2, dtype=bool)
    )
    assert torch.autograd.gradcheck(lambda x: outline_term(x, depth, grid, 0.1), (verts,))


def test_outline_term_chunks_and_samples_are_independent(monkeypatch):
    gen = torch.Generator().manual_seed(2)
    verts = torch.rand(5, 40, 2, generator=gen, dtype=torch.float64) * 32
    depth = torch.ones(5, 40, dtype=torch.float64)
    grid = _grid(
        torch.rand(5, 9, 2, generator=gen, dtype=torch.float64) * 32, torch.ones(5, dtype=bool)
    )
    whole = outline_term(verts, depth, grid, 0.1)
    monkeypatch.setattr(fs, "_CHUNK_ELEMENTS", 1)  # one instance at a time
    torch.testing.assert_close(outline_term(verts, depth, grid, 0.1), whole, rtol=0, atol=0)
    for i in range(5):
        idx = torch.tensor([i])
        one = outline_term(verts[idx], depth[idx], grid.index(idx), 0.1)
        torch.testing.assert_close(one, whole[idx], rtol=0, atol=0)


@pytest.fixture(scope="module")
def dog():
    model = BodyModel(load_model("builtin_quadruped"), torch.float64)
    syn = make_synthetic(model, "stanford_extra24", 1, seed=3, yaw=torch.tensor([math.pi / 2]))
    return model, syn


def test_outline_sees_a_tail_that_the_iou_barely_does(dog):
    """The mask has a raised tail: the outline term is near zero there and every other tail pose
    costs over 3x as much (the mask's tail outline is far from them); without a tail region in
    the mask they cost almost nothing more."""
    model, syn = dog
    t = syn.truth
    tail = next(p for p in part_moves(model) if p.name == "tail")
    rot = axis_angle_to_matrix(t.pose)
    raised = tail.apply(rot, torch.tensor([1]))  # pitched up by 100 degrees
    others = [rot] + [tail.apply(rot, torch.tensor([k])) for k in (0, 2, 3, 4, 5)]
    cands = torch.cat([raised, *others])
    n = cands.shape[0]
    h, w = syn.obs.masks[0].shape
    principal = torch.tensor([[w / 2, h / 2]], dtype=torch.float64).expand(n, 2)
    out = model(t.betas.expand(n, -1), cands, t.transl.expand(n, -1))
    vpx, depth = project_perspective(out.vertices, t.focal.expand(n), principal)
    target = coverage_mask(vpx[:1], model.faces, (h, w))[0].numpy()
    grid = make_crop_grid(syn.obs.bbox, [target], 128, torch.float64)
    g = grid.index(torch.zeros(n, dtype=torch.long))
    line = outline_term(vpx, depth, g, 0.1)
    sil = silhouette_term(vpx, depth, model.faces, g, 0.7)
    assert line[0] < 0.3 * line[1:].min() and sil[0] < sil[1:].min()
    # the same poses against the mask without any tail (tail hidden in its own outline)
    tailless = coverage_mask(vpx[1:2], model.faces, (h, w))[0].numpy()
    g0 = make_crop_grid(syn.obs.bbox, [tailless], 128, torch.float64).index(
        g.outline_valid.long() * 0
    )
    line0 = outline_term(vpx, depth, g0, 0.1)
    assert line0[1] < 0.3 * line[1:].min()
