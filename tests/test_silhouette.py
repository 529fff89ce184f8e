"""Crop grids and the mask-outline term (fitting.silhouette): outline sampling, the approximate
nearest vertex and the term's value against exact slow references, gradients, per-sample
independence, and that it ranks tail poses by the mask's tail."""

import math

import numpy as np
import pytest
import torch

import fitting.silhouette as fs
from bodymodels import BodyModel, load_model
from bodymodels.layouts import get_layout
from bodymodels.rotations import axis_angle_to_matrix, matrix_to_axis_angle
from fitting import BodyFitter, FitConfig
from fitting.camera import project_perspective
from fitting.defaults import default_priors
from fitting.parts import part_moves
from fitting.render import coverage_mask
from fitting.silhouette import (
    OUTLINE_POINTS,
    make_crop_grid,
    mask_outline,
    nearest_vertex_in_grid,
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


def _reference(verts, depth, outline, valid, s, slack=0.0):
    """Loops: mean over outline points of gmof((min distance + slack)²) over the vertices in
    front of the camera."""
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
                    best = min(best, math.hypot(p[0] - v[0], p[1] - v[1]))
            d2 = (best + slack) ** 2
            acc += d2 / (s * s + d2)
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


def test_nearest_vertex_in_grid_is_within_two_pixels_of_the_nearest():
    gen = torch.Generator().manual_seed(0)
    pts = torch.rand(4, 300, 2, generator=gen, dtype=torch.float64) * 64
    verts = torch.rand(4, 500, 2, generator=gen, dtype=torch.float64) * 80 - 8  # some off-grid
    usable = torch.rand(4, 500, generator=gen) > 0.3
    usable[3] = False
    verts[0, :5] = float("nan")  # non-finite vertices are never chosen
    verts[1, :5] = float("inf")
    got = nearest_vertex_in_grid(pts, verts, usable, 64)
    assert (got[:2] >= 5).all()
    assert usable[:3].gather(1, got[:3]).all() and (got[3] == 0).all()
    usable &= torch.isfinite(verts).all(-1)
    d = torch.cdist(pts, verts.nan_to_num(0.0, 0.0, 0.0)).masked_fill(~usable[:, None], math.inf)
    exact = d.min(-1).values[:3]
    chosen = d[:3].gather(2, got[:3, :, None])[..., 0]
    assert (chosen - exact).max() < 2.0 and (chosen - exact).mean() < 0.3
    assert (chosen == exact).float().mean() > 0.5


def test_outline_term_matches_slow_reference():
    gen = torch.Generator().manual_seed(0)
    b, v, p = 3, 60, 40
    verts = torch.rand(b, v, 2, generator=gen, dtype=torch.float64) * 32
    depth = torch.rand(b, v, generator=gen, dtype=torch.float64) + 0.5
    depth[0, :30] = -1.0  # behind the camera: never chosen
    outline = torch.rand(b, p, 2, generator=gen, dtype=torch.float64) * 32
    valid = torch.tensor([True, True, False])
    grid = _grid(outline, valid)
    got = outline_term(verts, depth, grid, 0.1)
    s = 0.1 * 32
    lo = _reference(verts, depth, outline, valid, s)
    hi = _reference(verts, depth, outline, valid, s, slack=2.0)
    assert (got >= lo - 1e-12).all() and (got <= hi).all()
    assert got[2] == 0 and (got[:2] > 0).all() and (got < 1).all()
    # the vertices behind the camera would be nearer to some points if they counted
    assert not torch.allclose(lo[0], _reference(verts, depth.abs(), outline, valid, s)[0])


def test_outline_term_gradcheck():
    gen = torch.Generator().manual_seed(1)
    verts = (torch.rand(2, 6, 2, generator=gen, dtype=torch.float64) * 32).requires_grad_(True)
    depth = torch.ones(2, 6, dtype=torch.float64)
    grid = _grid(
        torch.rand(2, 4, 2, generator=gen, dtype=torch.float64) * 32, torch.ones(2, dtype=bool)
    )
    assert torch.autograd.gradcheck(lambda x: outline_term(x, depth, grid, 0.1), (verts,))


def test_outline_term_samples_are_independent():
    gen = torch.Generator().manual_seed(2)
    verts = torch.rand(5, 40, 2, generator=gen, dtype=torch.float64) * 32
    depth = torch.ones(5, 40, dtype=torch.float64)
    grid = _grid(
        torch.rand(5, 9, 2, generator=gen, dtype=torch.float64) * 32, torch.ones(5, dtype=bool)
    )
    whole = outline_term(verts, depth, grid, 0.1)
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


def test_fitter_weighs_the_outline_by_body_class():
    """Quadrupeds add ``ClassSettings.outline`` x the outline term to the negative IoU; humans
    (weight 0 by default) do not compute it."""
    for spec, layout, weight in (
        ("builtin_quadruped", "stanford_extra24", 3.0),
        ("builtin_human", "coco17", 0.0),
    ):
        model = BodyModel(load_model(spec), torch.float64)
        syn = make_synthetic(model, layout, 1, seed=3)
        grid = make_crop_grid(syn.obs.bbox, syn.obs.masks, 64, torch.float64)
        out = model(syn.truth.betas, syn.truth.pose, syn.truth.transl)
        h, w = syn.obs.masks[0].shape
        principal = torch.tensor([[w / 2, h / 2]], dtype=torch.float64)
        vpx, depth = project_perspective(out.vertices, syn.truth.focal, principal)
        fitter = BodyFitter(model)
        total, terms = fitter._mask_energy(vpx + 5.0, depth, grid)
        assert fitter._class_cfg.outline == weight
        if weight:
            assert terms["outline"] > 0
            torch.testing.assert_close(total, terms["silhouette"] + weight * terms["outline"])
        else:
            assert "outline" not in terms and torch.equal(total, terms["silhouette"])


def test_fit_finds_a_curled_tail_only_with_the_outline():
    """Recovery: a dog seen side-on with its tail curled over its back (150 degrees, not one of
    the discrete tail moves) and the tail end held out. The outline term brings the fitted tail
    end to within 0.1 sqrt(mask area) of the truth; the IoU alone leaves it far off."""
    model = BodyModel(load_model("builtin_quadruped"), torch.float32)
    shape_prior, limits = default_priors(model)
    tail = next(p for p in part_moves(model) if p.name == "tail")
    curled = tail.apply(torch.eye(3).expand(1, model.num_joints, 3, 3), torch.tensor([2]))
    syn = make_synthetic(
        model,
        "stanford_extra24",
        1,
        seed=5,
        class_index=1,
        yaw=torch.tensor([math.pi / 2]),
        body_pose=matrix_to_axis_angle(curled[:, 1:]).double(),
    )
    obs = syn.obs
    obs.eval_confidence = obs.confidence.clone()
    tail_end = get_layout("stanford_extra24").names.index("tail_end")
    obs.confidence[:, tail_end] = 0.0
    norm = float(obs.masks[0].sum()) ** 0.5
    err = {}
    for weight in (0.0, 3.0):
        cfg = FitConfig()
        cfg.quadruped.outline = weight
        out = BodyFitter(model, cfg, shape_prior, limits).fit(obs)
        err[weight] = float((out.keypoints_2d[0, tail_end] - obs.keypoints[0, tail_end]).norm())
    assert err[3.0] < 0.1 * norm < err[0.0] / 3
