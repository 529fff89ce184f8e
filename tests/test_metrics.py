"""Tests for fitting.metrics against hand-computed values and independent (scipy) references."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.linalg import orthogonal_procrustes
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from fitting.metrics import (
    WLDO_KEYPOINT_GROUPS,
    keypoint_error_px,
    keypoint_groups,
    mask_iou,
    mpjpe,
    mpvpe,
    pa_mpjpe,
    pa_mpvpe,
    pck,
    pck_by_group,
    pck_norm_bbox,
    pck_norm_mask_area,
    procrustes_align,
    procrustes_transform,
)


def _random_similarity(rng: np.random.Generator, batch: int):
    rot = Rotation.random(batch, random_state=rng).as_matrix()  # proper rotations
    scale = rng.uniform(0.3, 3.0, size=batch)
    trans = rng.normal(size=(batch, 3)) * 2.0
    return scale, rot, trans


def _apply(scale, rot, trans, pts):
    return scale[:, None, None] * np.einsum("bij,bnj->bni", rot, pts) + trans[:, None]


def _scipy_best_similarity(x: np.ndarray, y: np.ndarray, starts: int = 12, seed: int = 0):
    """Brute-force reference: minimise sum ||s R x + t - y||^2 over rotation vector, log s, t."""
    rng = np.random.default_rng(seed)

    def resid(p):
        r = Rotation.from_rotvec(p[:3]).as_matrix()
        return (np.exp(p[3]) * x @ r.T + p[4:] - y).ravel()

    best = None
    for _ in range(starts):
        p0 = np.concatenate([Rotation.random(random_state=rng).as_rotvec(), [0.0], y.mean(0)])
        sol = least_squares(resid, p0, xtol=1e-15, ftol=1e-15, gtol=1e-15)
        if best is None or sol.cost < best.cost:
            best = sol
    aligned = (resid(best.x) + y.ravel()).reshape(y.shape)
    return aligned, 2.0 * best.cost


# --------------------------------------------------------------------------------------------
# Procrustes
# --------------------------------------------------------------------------------------------
def test_procrustes_recovers_known_similarity_float64():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(8, 20, 3))
    s, r, t = _random_similarity(rng, 8)
    y = _apply(s, r, t, x)
    scale, rot, trans = procrustes_transform(torch.from_numpy(x), torch.from_numpy(y))
    assert rot.dtype == torch.float64
    np.testing.assert_allclose(scale.numpy(), s, atol=1e-10, rtol=0)
    np.testing.assert_allclose(rot.numpy(), r, atol=1e-10, rtol=0)
    np.testing.assert_allclose(trans.numpy(), t, atol=1e-10, rtol=0)
    aligned = procrustes_align(torch.from_numpy(x), torch.from_numpy(y)).numpy()
    assert np.abs(aligned - y).max() < 1e-10
    assert pa_mpjpe(torch.from_numpy(x), torch.from_numpy(y)).max().item() < 1e-10


def test_procrustes_float32_keeps_dtype_and_is_accurate():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(4, 30, 3))
    s, r, t = _random_similarity(rng, 4)
    y = _apply(s, r, t, x)
    aligned = procrustes_align(torch.tensor(x, dtype=torch.float32), torch.tensor(y).float())
    assert aligned.dtype == torch.float32
    assert np.abs(aligned.numpy() - y).max() < 1e-4


def test_procrustes_never_returns_a_reflection():
    rng = np.random.default_rng(2)
    x = rng.normal(size=(6, 15, 3)) * np.array([1.0, 0.6, 0.3])
    s, r, t = _random_similarity(rng, 6)
    mirror = np.diag([-1.0, 1.0, 1.0])
    y = _apply(s, r, t, x @ mirror) + rng.normal(size=x.shape) * 0.01
    scale, rot, _ = procrustes_transform(torch.from_numpy(x), torch.from_numpy(y))
    dets = torch.linalg.det(rot).numpy()
    np.testing.assert_allclose(dets, 1.0, atol=1e-12)
    orth = rot.transpose(1, 2) @ rot
    np.testing.assert_allclose(orth.numpy(), np.broadcast_to(np.eye(3), orth.shape), atol=1e-12)
    assert (scale > 0).all()
    aligned = procrustes_align(torch.from_numpy(x), torch.from_numpy(y)).numpy()
    for b in range(x.shape[0]):
        xc, yc = x[b] - x[b].mean(0), y[b] - y[b].mean(0)
        # The unconstrained orthogonal optimum *is* a reflection here, so the constraint matters.
        r_orth, _ = orthogonal_procrustes(xc, yc)
        assert np.linalg.det(r_orth) < 0
        # Our proper-rotation solution matches a brute-force SO(3) optimisation.
        ref_aligned, ref_sse = _scipy_best_similarity(x[b], y[b], seed=b)
        sse = ((aligned[b] - y[b]) ** 2).sum()
        assert sse <= ref_sse + 1e-9
        np.testing.assert_allclose(aligned[b], ref_aligned, atol=1e-6)
        # ...and it does not fit the mirrored target (a reflection would, up to the noise).
        assert math.sqrt(sse / x.shape[1]) > 0.05


def test_procrustes_generic_case_matches_scipy_optimum():
    rng = np.random.default_rng(3)
    x = rng.normal(size=(3, 12, 3))
    y = rng.normal(size=(3, 12, 3))  # unrelated point sets: a non-trivial residual
    aligned = procrustes_align(torch.from_numpy(x), torch.from_numpy(y)).numpy()
    for b in range(3):
        ref_aligned, _ = _scipy_best_similarity(x[b], y[b], seed=10 + b)
        np.testing.assert_allclose(aligned[b], ref_aligned, atol=1e-6)
        ref = np.linalg.norm(ref_aligned - y[b], axis=-1).mean()
        got = pa_mpjpe(torch.from_numpy(x[b : b + 1]), torch.from_numpy(y[b : b + 1])).item()
        assert abs(got - ref) < 1e-6


def test_procrustes_ignores_invisible_points_and_empty_samples():
    rng = np.random.default_rng(4)
    x = rng.normal(size=(3, 10, 3))
    y = rng.normal(size=(3, 10, 3))
    vis = np.ones((3, 10), dtype=bool)
    vis[0, [1, 4, 7]] = False
    vis[1] = False  # nothing visible
    y_nan = y.copy()
    y_nan[~vis] = np.nan
    x_t, y_t, v_t = torch.from_numpy(x), torch.from_numpy(y_nan), torch.from_numpy(vis)
    aligned = procrustes_align(x_t, y_t, v_t)
    # Sample 0: same transform as a fit on the visible subset alone; all points transformed.
    keep = vis[0]
    s0, r0, t0 = procrustes_transform(
        torch.from_numpy(x[0:1, keep]), torch.from_numpy(y[0:1, keep])
    )
    ref0 = s0[0] * x_t[0] @ r0[0].T + t0[0]
    torch.testing.assert_close(aligned[0], ref0, atol=1e-12, rtol=0)
    assert torch.isfinite(aligned[0]).all()
    assert torch.isnan(aligned[1]).all()
    # Sample 2 is unaffected by its neighbours.
    torch.testing.assert_close(
        aligned[2], procrustes_align(x_t[2:3], torch.from_numpy(y[2:3]))[0], atol=1e-12, rtol=0
    )
    err = pa_mpjpe(x_t, y_t, v_t)
    assert math.isnan(err[1].item()) and torch.isfinite(err[[0, 2]]).all()


def test_procrustes_degenerate_prediction_maps_to_centroid():
    x = torch.zeros(1, 5, 3, dtype=torch.float64)
    y = torch.randn(1, 5, 3, dtype=torch.float64)
    scale, rot, _ = procrustes_transform(x, y)
    assert scale.item() == 0.0
    assert torch.isfinite(rot).all()
    aligned = procrustes_align(x, y)
    torch.testing.assert_close(aligned[0], y[0].mean(0).expand(5, 3), atol=1e-12, rtol=0)


def test_pa_mpjpe_invariant_to_similarity_of_prediction():
    rng = np.random.default_rng(5)
    gt = rng.normal(size=(5, 17, 3))
    pred = gt + rng.normal(size=gt.shape) * 0.05
    s, r, t = _random_similarity(rng, 5)
    moved = _apply(s, r, t, pred)
    base = pa_mpjpe(torch.from_numpy(pred), torch.from_numpy(gt))
    after = pa_mpjpe(torch.from_numpy(moved), torch.from_numpy(gt))
    torch.testing.assert_close(after, base, atol=1e-10, rtol=0)
    assert (base > 0.01).all()
    # Aligning can only reduce the error; the moved prediction's raw MPJPE is much larger.
    raw = mpjpe(torch.from_numpy(moved), torch.from_numpy(gt))
    assert (after <= raw + 1e-12).all() and (raw > 10 * after).all()
    assert (base <= mpjpe(torch.from_numpy(pred), torch.from_numpy(gt)) + 1e-12).all()
    # Same maths on vertices.
    torch.testing.assert_close(
        pa_mpvpe(torch.from_numpy(moved), torch.from_numpy(gt)), base, atol=1e-10, rtol=0
    )


# --------------------------------------------------------------------------------------------
# MPJPE / MPVPE / pixel error
# --------------------------------------------------------------------------------------------
def test_mpjpe_hand_computed_with_visibility():
    gt = torch.zeros(2, 3, 3, dtype=torch.float64)
    pred = torch.tensor(
        [
            [[0.3, 0.4, 0.0], [0.0, 0.0, 1.0], [2.0, 0.0, 0.0]],  # errors 0.5, 1, 2
            [[0.0, 0.0, 0.0], [1.0, 2.0, 2.0], [9.0, 9.0, 9.0]],  # errors 0, 3, (invisible)
        ],
        dtype=torch.float64,
    )
    gt[1, 2] = float("nan")
    vis = torch.tensor([[True, True, True], [True, True, False]])
    torch.testing.assert_close(
        mpjpe(pred, gt, vis), torch.tensor([3.5 / 3, 1.5], dtype=torch.float64)
    )
    # Without a mask, the NaN ground-truth joint is skipped as invisible.
    torch.testing.assert_close(mpjpe(pred, gt), torch.tensor([3.5 / 3, 1.5], dtype=torch.float64))
    torch.testing.assert_close(mpvpe(pred, gt, vis), mpjpe(pred, gt, vis))
    none = mpjpe(pred, gt, torch.zeros(2, 3, dtype=torch.bool))
    assert torch.isnan(none).all()


def test_keypoint_error_px_hand_computed_and_gradient_safe():
    gt = torch.tensor([[[10.0, 10.0], [20.0, 20.0], [float("nan"), float("nan")]]])
    pred = torch.tensor([[[13.0, 14.0], [20.0, 21.0], [0.0, 0.0]]], requires_grad=True)
    vis = torch.tensor([[1.0, 1.0, 0.0]])  # numeric visibility
    err = keypoint_error_px(pred, gt, vis)
    torch.testing.assert_close(err, torch.tensor([3.0]))
    err.sum().backward()
    assert torch.isfinite(pred.grad).all()
    assert pred.grad[0, 2].abs().sum() == 0
    # A NaN prediction on a visible keypoint is reported, not hidden.
    bad = pred.detach().clone()
    bad[0, 0] = float("nan")
    assert torch.isnan(keypoint_error_px(bad, gt, vis)).all()


# --------------------------------------------------------------------------------------------
# PCK
# --------------------------------------------------------------------------------------------
def _pck_example():
    # Sample 0: norm sqrt(100) = 10 px, PCK@0.15 -> threshold 1.5 px.
    #   distances 0, 1.4, 1.5 (not strictly below: miss), 3 (invisible) -> 2 / 3.
    # Sample 1: bbox 20 x 10 -> max side 20 px, with threshold 0.15 -> 3 px.
    #   distances 2.9 (hit), 3.1 (miss), NaN prediction (miss), 0 (hit) -> 2 / 4.
    gt = torch.tensor(
        [
            [[50.0, 50.0], [10.0, 10.0], [0.0, 0.0], [5.0, 5.0]],
            [[0.0, 0.0], [100.0, 0.0], [7.0, 7.0], [1.0, 2.0]],
        ],
        dtype=torch.float64,
    )
    pred = gt.clone()
    pred[0, 1] += torch.tensor([1.4, 0.0], dtype=torch.float64)
    pred[0, 2] += torch.tensor([0.9, 1.2], dtype=torch.float64)  # 1.5
    pred[0, 3] += torch.tensor([3.0, 0.0], dtype=torch.float64)
    pred[1, 0] += torch.tensor([0.0, 2.9], dtype=torch.float64)
    pred[1, 1] += torch.tensor([-3.1, 0.0], dtype=torch.float64)
    pred[1, 2] = float("nan")
    vis = torch.tensor([[True, True, True, False], [True, True, True, True]])
    mask = torch.zeros(2, 30, 30, dtype=torch.bool)
    mask[0, :10, :10] = True
    norm = torch.stack(
        [
            pck_norm_mask_area(mask)[0].double(),
            pck_norm_bbox(torch.tensor([[3.0, 4.0, 20.0, 10.0]], dtype=torch.float64))[0],
        ]
    )
    return pred, gt, vis, norm


def test_pck_hand_computed():
    pred, gt, vis, norm = _pck_example()
    torch.testing.assert_close(norm, torch.tensor([10.0, 20.0], dtype=torch.float64))
    got = pck(pred, gt, vis, 0.15, norm)
    torch.testing.assert_close(got, torch.tensor([2 / 3, 0.5], dtype=torch.float64))
    # A looser threshold turns the 1.5 px and 3.1 px keypoints into hits (the NaN one never).
    torch.testing.assert_close(
        pck(pred, gt, vis, 0.16, norm), torch.tensor([1.0, 0.75], dtype=torch.float64)
    )


def test_pck_all_invisible_sample_is_nan_and_does_not_affect_others():
    pred, gt, vis, norm = _pck_example()
    alone = pck(pred, gt, vis, 0.15, norm)
    pred3 = torch.cat([pred[:1], torch.randn(1, 4, 2, dtype=torch.float64), pred[1:]])
    gt3 = torch.cat([gt[:1], torch.full((1, 4, 2), float("nan"), dtype=torch.float64), gt[1:]])
    vis3 = torch.cat([vis[:1], torch.zeros(1, 4, dtype=torch.bool), vis[1:]])
    norm3 = torch.tensor([norm[0], 15.0, norm[1]], dtype=torch.float64)
    got = pck(pred3, gt3, vis3, 0.15, norm3)
    assert math.isnan(got[1].item())
    torch.testing.assert_close(got[[0, 2]], alone)
    assert torch.nanmean(got).item() == pytest.approx((2 / 3 + 0.5) / 2)
    # Visible flag set but ground truth NaN -> treated as invisible, same result.
    vis4 = vis3.clone()
    vis4[1] = True
    assert math.isnan(pck(pred3, gt3, vis4, 0.15, norm3)[1].item())
    # An empty mask (norm 0) makes PCK undefined rather than 0 or 1.
    empty = pck_norm_mask_area(torch.zeros(2, 4, 4))
    assert torch.isnan(pck(pred, gt, vis, 0.15, empty.double())).all()


def test_pck_norms():
    areas = torch.tensor([0.0, 16.0, 2.25])
    torch.testing.assert_close(pck_norm_mask_area(areas), torch.tensor([0.0, 4.0, 1.5]))
    soft = torch.zeros(1, 5, 5)
    soft[0, :2, :2] = 1.0
    torch.testing.assert_close(pck_norm_mask_area(soft), torch.tensor([2.0]))
    box = torch.tensor([[0.0, 0.0, 3.0, 4.0], [5.0, 5.0, 7.0, 2.0]])
    torch.testing.assert_close(pck_norm_bbox(box), torch.tensor([4.0, 7.0]))
    torch.testing.assert_close(
        pck_norm_bbox(box, kind="diagonal"), torch.tensor([5.0, math.hypot(7, 2)])
    )
    with pytest.raises(ValueError):
        pck_norm_bbox(box, kind="area")  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        pck_norm_mask_area(torch.zeros(2, 3))


def test_keypoint_groups_match_wldo_indices():
    groups = keypoint_groups("stanford_extra24")
    assert groups == {
        "legs": list(range(12)),
        "tail": [12, 13],
        "ears": [14, 15, 18, 19],
        "face": [16, 17],
    }
    ap = keypoint_groups("animal_pose20")
    assert set(ap) == set(WLDO_KEYPOINT_GROUPS)
    assert ap["tail"] == [6] and ap["face"] == [4] and sorted(ap["ears"]) == [2, 3]
    assert len(ap["legs"]) == 12


def test_pck_by_group_hand_computed():
    k = 24
    gt = torch.zeros(1, k, 2)
    pred = gt.clone()
    vis = torch.ones(1, k, dtype=torch.bool)
    vis[0, 20:] = False  # eyes / withers / throat unlabelled, as in StanfordExtra
    pred[0, [0, 1, 2], 0] = 5.0  # three leg misses out of 12
    pred[0, 13, 1] = 5.0  # tail end miss
    vis[0, [16, 17]] = False  # face entirely invisible
    norm = torch.tensor([10.0])
    got = pck_by_group(pred, gt, vis, 0.15, norm, keypoint_groups("stanford_extra24"))
    assert got["legs"].item() == pytest.approx(9 / 12)
    assert got["tail"].item() == pytest.approx(0.5)
    assert got["ears"].item() == pytest.approx(1.0)
    assert math.isnan(got["face"].item())
    assert pck(pred, gt, vis, 0.15, norm).item() == pytest.approx(14 / 18)
    with pytest.raises(ValueError):
        pck_by_group(pred, gt, vis, 0.15, norm, {"bad": [30]})


# --------------------------------------------------------------------------------------------
# IoU
# --------------------------------------------------------------------------------------------
def test_mask_iou_hand_counted():
    gt = torch.zeros(3, 4, 4, dtype=torch.bool)
    gt[0, 0:2, 0:2] = True  # 4 px
    pred = torch.zeros(3, 4, 4)
    pred[0, 0:2, 1:3] = 0.9  # 4 px, overlap 2 -> IoU 2 / 6
    pred[0, 3, 3] = 0.49  # below the threshold
    gt[1, :, 0] = True  # 4 px
    pred[1, :, 0] = 0.5  # exactly the threshold counts -> IoU 1
    # sample 2: both empty -> 1.0
    got = mask_iou(pred, gt)
    torch.testing.assert_close(got, torch.tensor([2 / 6, 1.0, 1.0]))
    # Bool prediction, one empty and one not -> 0.
    torch.testing.assert_close(
        mask_iou(torch.zeros(1, 4, 4, dtype=torch.bool), gt[:1]), torch.tensor([0.0])
    )
    # Ignoring column 2 removes two false-positive pixels: IoU 2 / 4.
    valid = torch.ones(3, 4, 4, dtype=torch.bool)
    valid[:, :, 2] = False
    torch.testing.assert_close(mask_iou(pred, gt, valid=valid)[0], torch.tensor(0.5))
    # A stricter threshold drops the 0.5 pixels of sample 1.
    assert mask_iou(pred, gt, threshold=0.6)[1].item() == 0.0


def test_shape_errors_are_value_errors():
    with pytest.raises(ValueError):
        pck(torch.zeros(2, 3, 2), torch.zeros(2, 4, 2), torch.ones(2, 3), 0.1, torch.ones(2))
    with pytest.raises(ValueError):
        pck(torch.zeros(2, 3, 2), torch.zeros(2, 3, 2), torch.ones(2, 3), 0.1, torch.ones(3))
    with pytest.raises(ValueError):
        pck(torch.zeros(2, 3, 2), torch.zeros(2, 3, 2), torch.ones(2, 3), -1.0, torch.ones(2))
    with pytest.raises(ValueError):
        mpjpe(torch.zeros(2, 3, 2), torch.zeros(2, 3, 2))
    with pytest.raises(ValueError):
        mask_iou(torch.zeros(2, 3, 3), torch.zeros(2, 3, 4))
