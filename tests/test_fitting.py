"""Fitter behaviour that does not need a realistic body: independence, failures, stages."""

import dataclasses

import numpy as np
import pytest
import torch

from bodymodels import BodyModel
from fitting import BodyFitter, FitConfig
from fitting.camera import project_perspective
from fitting.objective import gmof, keypoint_term
from fitting.optim import BatchedAdam
from fitting.synthetic import make_synthetic
from tests.conftest import make_tiny_keypoint_model

FAST = FitConfig(
    yaw_hypotheses=4,
    rigid_iterations=15,
    select_iterations=10,
    pose_iterations=30,
    silhouette_iterations=5,
    mimic_iterations=0,
)


@pytest.fixture(scope="module")
def tiny():
    return BodyModel(make_tiny_keypoint_model(), torch.float64)


def test_samples_are_independent(tiny):
    a = make_synthetic(tiny, "coco17", 3, seed=1, masks=True)
    b = make_synthetic(tiny, "coco17", 3, seed=2, masks=True)
    # batch [a0, a1, a2] vs [a0, b1, b2]: instance 0 must come out identical
    obs_b = dataclasses.replace(
        a.obs,
        keypoints=torch.cat([a.obs.keypoints[:1], b.obs.keypoints[1:]]),
        bbox=torch.cat([a.obs.bbox[:1], b.obs.bbox[1:]]),
        masks=[a.obs.masks[0], b.obs.masks[1], None],
        eval_confidence=None,
    )
    obs_b.keypoints[2] = float("nan")  # a broken neighbour must not matter either
    fa = BodyFitter(tiny, FAST).fit(a.obs)
    fb = BodyFitter(tiny, FAST).fit(obs_b)
    for field in ("betas", "pose", "transl"):
        assert torch.allclose(getattr(fa.params, field)[0], getattr(fb.params, field)[0], atol=1e-9)
    assert fb.quality[2].status == "failed"
    assert fa.quality[0].iterations == fb.quality[0].iterations


def test_degenerate_inputs_give_failure_records(tiny):
    syn = make_synthetic(tiny, "coco17", 5, seed=3)
    obs = syn.obs
    obs.keypoints[1] = float("nan")  # no usable keypoint
    obs.confidence[2] = 0.0
    obs.confidence[2, 0] = 1.0  # a single keypoint
    obs.masks[3] = np.zeros_like(obs.masks[3])  # empty mask: fitted without silhouette
    obs.bbox[4, 2:] = 0.0  # degenerate box
    out = BodyFitter(tiny, FAST).fit(obs)
    st = [q.status for q in out.quality]
    assert st == ["ok", "failed", "failed", "ok", "failed"]
    assert "usable keypoints" in out.quality[1].reason and "only 1" in out.quality[2].reason
    assert "bounding box" in out.quality[4].reason
    assert np.isnan(out.quality[3].iou) and np.isfinite(out.quality[0].iou)
    assert torch.isfinite(out.params.pose).all()


def test_fit_reduces_reprojection_error_and_holdout_is_only_evaluated(tiny):
    syn = make_synthetic(tiny, "coco17", 4, seed=4, noise_px=0.5)
    obs = syn.obs
    obs.confidence[:, 5] = 0.0  # held out: evaluated, not fitted
    out = BodyFitter(tiny, FAST).fit(obs)
    assert all(q.status == "ok" for q in out.quality)
    # the held-out keypoint still counts in the reported error (eval_confidence)
    err = (out.keypoints_2d - obs.keypoints).norm(dim=-1)
    for i, q in enumerate(out.quality):
        assert q.kp_err_px == pytest.approx(float(err[i].mean()), rel=1e-6)
    assert np.median([q.kp_err_px for q in out.quality]) < 10.0


def test_keypoint_term_and_gmof():
    r2 = torch.tensor([0.0, 0.01, 1.0, 100.0], dtype=torch.float64)
    np.testing.assert_allclose(gmof(r2, 0.1), 0.01 * r2 / (0.01 + r2))
    pred = torch.zeros(2, 3, 2, dtype=torch.float64)
    tgt = torch.tensor([[[1.0, 0], [0, 0], [float("nan"), 0]]] * 2, dtype=torch.float64)
    conf = torch.tensor([[1.0, 1.0, 0.0], [0.0, 0.0, 0.0]], dtype=torch.float64)
    t = keypoint_term(pred, tgt, conf, torch.tensor([10.0, 10.0], dtype=torch.float64), 0.1)
    expect = gmof(torch.tensor(0.01, dtype=torch.float64), 0.1) / 0.01 / 2
    assert t[0].item() == pytest.approx(expect.item()) and t[1].item() == 0.0


def test_batched_adam_masks_samples():
    p = torch.ones(3, 2, dtype=torch.float64, requires_grad=True)
    opt = BatchedAdam([p], [0.1])
    (p * p).sum().backward()
    opt.step(torch.tensor([True, False, True]))
    assert torch.equal(p[1].detach(), torch.ones(2, dtype=torch.float64))
    assert (p[0] < 1).all() and torch.allclose(p[0], p[2])


def test_projection_centre_and_depth():
    pts = torch.tensor([[[0.0, 0.0, 2.0], [1.0, -1.0, 4.0]]], dtype=torch.float64)
    px, depth = project_perspective(
        pts,
        torch.tensor([100.0], dtype=torch.float64),
        torch.tensor([[50.0, 40.0]], dtype=torch.float64),
    )
    np.testing.assert_allclose(px[0], [[50, 40], [75, 15]])
    np.testing.assert_allclose(depth[0], [2, 4])


def test_initialisation_competes_with_the_hypotheses(tiny):
    from fitting.problem import BodyParams

    syn = make_synthetic(tiny, "coco17", 3, seed=6, noise_px=0.0, masks=False)
    t = syn.truth
    init = BodyParams(t.betas, t.pose, t.transl, t.focal)
    free = BodyFitter(tiny, FAST).fit(syn.obs)
    with_init = BodyFitter(tiny, FAST).fit(syn.obs, init, keep_translation=True)
    for a, b in zip(free.quality, with_init.quality, strict=True):
        assert b.loss <= a.loss + 1e-6
    assert all(q.hypothesis == 0 for q in with_init.quality)  # the true start wins
    only = BodyFitter(tiny, dataclasses.replace(FAST, init_with_hypotheses=False)).fit(
        syn.obs, init, keep_translation=True
    )
    assert all(q.hypothesis == 0 for q in only.quality)


def test_keeping_more_hypotheses_never_ends_higher(tiny):
    """Problems are independent, so the hypothesis kept alone is also among the ones kept in
    threes, on the same trajectory; choosing by the final objective can only lower it."""
    syn = make_synthetic(tiny, "coco17", 4, seed=5, masks=False)
    cfg1 = dataclasses.replace(FAST, keep_hypotheses=1, keep_hypotheses_human=1)
    cfg3 = dataclasses.replace(FAST, keep_hypotheses=3, keep_hypotheses_human=3)
    one = BodyFitter(tiny, cfg1).fit(syn.obs)
    three = BodyFitter(tiny, cfg3).fit(syn.obs)
    for q1, q3 in zip(one.quality, three.quality, strict=True):
        assert q3.loss <= q1.loss + 1e-9
        assert 0 <= q3.hypothesis < FAST.yaw_hypotheses
    pairs = zip(one.quality, three.quality, strict=True)
    assert any(q3.loss < q1.loss - 1e-6 for q1, q3 in pairs)
