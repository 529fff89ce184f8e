"""Fitter behaviour that does not need a realistic body: independence, failures, stages."""

import dataclasses

import numpy as np
import pytest
import torch

from bodymodels import BodyModel, load_model
from fitting import BodyFitter, FitConfig
from fitting.camera import project_perspective
from fitting.objective import gmof, keypoint_term
from fitting.optim import BatchedAdam
from fitting.synthetic import make_synthetic
from tests.conftest import fast_fit_config, make_tiny_keypoint_model

FAST = fast_fit_config(
    15, 30, yaw_hypotheses=4, select_iterations=10, silhouette_iterations=5, mimic_iterations=0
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


def test_batched_adam_matches_torch_adam_per_sample():
    """All samples active: the trajectory is torch.optim.Adam's; a sample frozen for the first
    steps then follows Adam from its own first step (its own bias correction)."""
    target = torch.tensor([[1.0, -2.0], [0.5, 3.0], [-1.0, 0.25]], dtype=torch.float64)
    p = torch.zeros(3, 2, dtype=torch.float64, requires_grad=True)
    ref = torch.zeros(3, 2, dtype=torch.float64, requires_grad=True)
    late = torch.zeros(1, 2, dtype=torch.float64, requires_grad=True)
    weight = torch.tensor([[1.0], [3.0], [0.5]], dtype=torch.float64)
    opt = BatchedAdam([p], [0.05])
    ref_opt = torch.optim.Adam([ref], lr=0.05)
    late_opt = torch.optim.Adam([late], lr=0.05)
    for it in range(30):
        active = torch.tensor([True, it >= 10, True])
        opt.zero_grad()
        ref_opt.zero_grad()
        (((p - target) ** 2) * weight).sum().backward()
        (((ref - target) ** 2) * weight).sum().backward()
        opt.step(active)
        ref_opt.step()
        if it >= 10:
            late_opt.zero_grad()
            (3.0 * (late - target[1:2]) ** 2).sum().backward()
            late_opt.step()
    torch.testing.assert_close(p[[0, 2]].detach(), ref[[0, 2]].detach(), rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(p[1:2].detach(), late.detach(), rtol=1e-12, atol=1e-12)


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
    cfg1, cfg3 = (
        dataclasses.replace(
            FAST,
            human=dataclasses.replace(FAST.human, keep_hypotheses=k),
            quadruped=dataclasses.replace(FAST.quadruped, keep_hypotheses=k),
        )
        for k in (1, 3)
    )
    one = BodyFitter(tiny, cfg1).fit(syn.obs)
    three = BodyFitter(tiny, cfg3).fit(syn.obs)
    for q1, q3 in zip(one.quality, three.quality, strict=True):
        assert q3.loss <= q1.loss + 1e-9
        assert 0 <= q3.hypothesis < FAST.yaw_hypotheses
    pairs = zip(one.quality, three.quality, strict=True)
    assert any(q3.loss < q1.loss - 1e-6 for q1, q3 in pairs)


def test_shape_restarts_never_end_higher(tiny):
    """The shape restarts are extra problems next to the kept hypotheses, whose trajectories
    they do not change; the lowest final objective can only be lower with them."""
    syn = make_synthetic(tiny, "coco17", 4, seed=9, masks=False)
    cfg0 = dataclasses.replace(FAST, human=dataclasses.replace(FAST.human, shape_hypothesis_axes=0))
    cfg2 = dataclasses.replace(FAST, human=dataclasses.replace(FAST.human, shape_hypothesis_axes=2))
    base = BodyFitter(tiny, cfg0).fit(syn.obs)
    more = BodyFitter(tiny, cfg2).fit(syn.obs)
    for q0, q2 in zip(base.quality, more.quality, strict=True):
        assert q2.loss <= q0.loss + 1e-9
    pairs = zip(base.quality, more.quality, strict=True)
    assert any(q2.loss < q0.loss - 1e-6 for q0, q2 in pairs)  # and they do get used


def test_shape_restart_offsets_follow_the_class_prior(tiny):
    from fitting.prior_terms import FitPriors
    from priors.shape import ClassShapePrior

    s = tiny.num_betas
    rng = np.random.default_rng(0)
    means = rng.normal(size=(2, s))
    covs = np.stack([np.diag(rng.uniform(0.2, 2.0, s)) for _ in range(2)])
    prior = ClassShapePrior(["cat", "dog"], means, covs, dtype=torch.float64)
    priors = FitPriors(tiny, shape_prior=prior)
    betas = torch.as_tensor(np.stack([means[1], means[0], means[1]]))  # 3 instances
    cls = torch.tensor([0, -1, 1])
    off = priors.shape_offsets(betas, cls, None, 2, 1.5)  # (3, 4, S)
    axes = prior.principal_axes(2)
    # instance 0: class 0 given; 1: unknown -> best fitting (its betas are class 0's mean)
    for i, c in ((0, 0), (1, 0), (2, 1)):
        torch.testing.assert_close(off[i], torch.cat([1.5 * axes[c], -1.5 * axes[c]]))
    probs = torch.tensor([[0.2, 0.8]] * 3, dtype=torch.float64)
    off = priors.shape_offsets(betas, cls, probs, 2, 1.5)  # the most probable class
    torch.testing.assert_close(off[0], torch.cat([1.5 * axes[1], -1.5 * axes[1]]))
    none = FitPriors(tiny).shape_offsets(betas, cls, None, 2, 1.5)  # N(0, I): the first betas
    torch.testing.assert_close(none[0, :2], 1.5 * torch.eye(s, dtype=torch.float64)[:2])
    assert priors.shape_offsets(betas, cls, None, 0, 1.5).shape == (3, 0, s)


def test_mask_energy_of_problem_rows_follows_their_instance(tiny):
    """The hypothesis choice with masks adds, to each problem, the silhouette terms against its
    own instance's grid; problems of an instance without a mask get nothing."""
    from fitting.silhouette import make_crop_grid
    from fitting.state import FitState

    syn = make_synthetic(tiny, "coco17", 3, seed=4, masks=True)
    fitter = BodyFitter(tiny, FAST)
    has_mask = torch.tensor([True, False, True])
    grid = make_crop_grid(syn.obs.bbox[has_mask], [syn.obs.masks[0], syn.obs.masks[2]], 32,
                          torch.float64)  # fmt: skip
    per, n = 2, 6
    rep = torch.arange(3).repeat_interleave(per)
    gen = torch.Generator().manual_seed(0)
    body = 0.2 * torch.randn(n, tiny.num_joints - 1, 3, generator=gen, dtype=torch.float64)
    root = torch.linalg.matrix_exp(torch.zeros(n, 3, 3, dtype=torch.float64))
    tz = syn.truth.transl[rep, 2].log()
    st = FitState.pack(root, syn.truth.pose[rep, 0], body, syn.truth.betas[rep],
                       syn.truth.transl[rep, :2], tz, syn.truth.focal[rep].log())  # fmt: skip
    tg = {"principal": torch.full((n, 2), 128.0, dtype=torch.float64)}
    e = fitter._rows_mask_energy(st, tg, grid, torch.tensor([0, -1, 1]), per)
    assert e.shape == (n,) and (e[2:4] == 0).all() and (e[[0, 1, 4, 5]] > 0).all()
    for r, g in ((0, 0), (1, 0), (4, 1), (5, 1)):  # each row alone, against its own grid
        out = tiny(st.betas[r : r + 1], st.rotations()[r : r + 1], st.transl()[r : r + 1])
        vpx, depth = project_perspective(out.vertices, st.focal[r : r + 1], tg["principal"][:1])
        ref = fitter._mask_energy(vpx, depth, grid.index(torch.tensor([g])))[0]
        torch.testing.assert_close(e[r : r + 1], ref)
    assert not torch.allclose(e[0], e[1])  # the rows differ in pose, so do their energies


def _full_objective(fitter, obs, out, resolution):
    """(B,) the fitter's final objective, silhouette terms included, of fitted parameters."""
    from fitting.silhouette import make_crop_grid
    from fitting.state import FitState

    p, b = out.params, obs.batch_size
    st = FitState.pack(torch.eye(3, dtype=torch.float64).expand(b, 3, 3), p.pose[:, 0],
                       p.pose[:, 1:], p.betas, p.transl[:, :2], p.transl[:, 2].log(),
                       p.focal.log())  # fmt: skip
    hw = obs.image_size.double()
    tg = {
        "layout": obs.layout,
        "keypoints": obs.keypoints,
        "confidence": obs.confidence,
        "principal": torch.stack([hw[:, 1], hw[:, 0]], -1) / 2,
        "scale": obs.bbox[:, 2:].max(-1).values,
        "class_index": None,
        "class_probs": None,
    }
    grid = make_crop_grid(obs.bbox, obs.masks, resolution, torch.float64)  # fmt: skip
    ones = torch.ones_like(obs.confidence)
    with torch.no_grad():
        return fitter._energy(st, tg, ones, priors=True, grid=grid)[0]


def test_finishing_the_mask_best_problem_too_never_ends_higher(tiny):
    """With select_with_mask the problem that is best counting its silhouette terms goes
    through the silhouette stage beside the keypoint-best one (same trajectory, problems are
    independent) and the lower full objective wins: it can only end lower."""
    syn = make_synthetic(tiny, "coco17", 6, seed=11, masks=True)
    res = []
    for on in (False, True):
        cfg = dataclasses.replace(FAST, human=dataclasses.replace(FAST.human, select_with_mask=on))
        fitter = BodyFitter(tiny, cfg)
        out = fitter.fit(syn.obs)
        res.append(_full_objective(fitter, syn.obs, out, cfg.silhouette_resolution))
    off, on = res
    assert (on <= off + 1e-9).all()
    assert (on < off - 1e-6).any()  # and the second problem does win somewhere


def test_quality_records_the_distance_from_the_whole_class(tiny):
    """shape_energy is the prior's term (nearest component of a mixture); shape_mahalanobis is
    the distance from the class's moment-matched Gaussian, equal to it for a single Gaussian."""
    from priors.shape import ClassShapePrior

    s = tiny.num_betas
    rng = np.random.default_rng(1)
    means = rng.normal(size=(2, 2, s))
    covs = np.stack([np.stack([np.eye(s) * 0.3, np.eye(s) * 0.5]) for _ in range(2)])
    mix = ClassShapePrior(["cat", "dog"], means, covs, weights=np.array([[0.5, 0.5], [1, 0]]))
    syn = make_synthetic(tiny, "coco17", 2, seed=3, masks=False)
    obs = dataclasses.replace(syn.obs, class_index=torch.tensor([0, 1]))
    out = BodyFitter(tiny, dataclasses.replace(FAST, silhouette_iterations=0), mix).fit(obs)
    b = out.params.betas
    for k, q in enumerate(out.quality):
        want = mix.moment_mahalanobis(b[k : k + 1], k).item()
        assert q.shape_mahalanobis == pytest.approx(want, rel=1e-6)
    assert out.quality[1].shape_mahalanobis == pytest.approx(out.quality[1].shape_energy, rel=1e-6)
    assert np.isnan(BodyFitter(tiny, FAST).fit(syn.obs).quality[0].shape_mahalanobis)


def test_shape_columns_take_the_shape_step_factor(tiny):
    """Adam's first step moves every free element by its step size: betas by
    shape_step_factor times the stage's step, rotations by the step itself."""
    from fitting.fitter import _POSE_VARS

    syn = make_synthetic(tiny, "coco17", 2, seed=4, masks=False)
    cfg = dataclasses.replace(FAST, shape_step_factor=3.0)
    fitter = BodyFitter(tiny, cfg)
    captured = {}
    orig = BodyFitter._optimise

    def one_step(self, st, tg, names, lr, iters, *a, **kw):
        if names == _POSE_VARS and "st" not in captured:
            captured.update(st=st, before=st.x.detach().clone(), lr=lr)
            return orig(self, st, tg, names, lr, 1, *a, **kw)
        return orig(self, st, tg, names, lr, iters, *a, **kw)

    BodyFitter._optimise = one_step
    try:
        fitter.fit(syn.obs)
    finally:
        BodyFitter._optimise = orig
    st = captured["st"]
    step = (st.x - captured["before"]).abs()
    moved_b = step[:, st.slices["betas"]]
    moved_p = step[:, st.slices["body_aa"]]
    lr = captured["lr"]
    # |m̂/√v̂| = 1 on a first step, up to Adam's eps against gradients of ~1e-4
    assert moved_b.max() > 0 and moved_p.max() > 0
    np.testing.assert_allclose(moved_b[moved_b > 0], 3 * lr, rtol=1e-3)
    np.testing.assert_allclose(moved_p[moved_p > 0], lr, rtol=1e-3)


def test_class_settings_follow_the_body_class():
    """A fitter takes FitConfig.human or FitConfig.quadruped by its model's body class: the
    other class's pose-prior weight and pose budget change nothing."""
    model = BodyModel(make_tiny_keypoint_model(), torch.float64)
    syn = make_synthetic(model, "coco17", 2, seed=3, masks=False)

    def run(cls: str, human=None, quadruped=None, **kw):
        model.body_class = cls
        cfg = dataclasses.replace(
            FAST,
            human=dataclasses.replace(FAST.human, **(human or {})),
            quadruped=dataclasses.replace(FAST.quadruped, **(quadruped or {})),
            **kw,
        )
        return BodyFitter(model, cfg).fit(syn.obs).quality

    full = dict(convergence_tol=0.0, silhouette_iterations=0)  # never converge: full budgets
    for cls, own, other in (("human", "human", "quadruped"), ("quadruped", "quadruped", "human")):
        base = [q.loss for q in run(cls)]
        assert [q.loss for q in run(cls, **{other: {"pose_prior": 5.0}})] == base
        heavier = [q.loss for q in run(cls, **{own: {"pose_prior": 5.0}})]
        assert all(h > b for h, b in zip(heavier, base, strict=True))
        n = [q.iterations for q in run(cls, **full)]
        assert [q.iterations for q in run(cls, **{other: {"pose_iterations": 5}}, **full)] == n
        short = [q.iterations for q in run(cls, **{own: {"pose_iterations": 5}}, **full)]
        spent = [a - b for a, b in zip(n, short, strict=True)]
        assert spent == [FAST.human.pose_iterations - 5] * 2
    model.body_class = "human"


def test_mimic_fitters_take_one_short_start_without_shape_restarts():
    """The mimic body is fitted once from the primary's camera for ``mimic_iterations``: no
    hypothesis selection, silhouette or shape restarts, whatever the primary's settings."""
    from bodymodels import load_model
    from fitting.config import FitConfig
    from fitting.pipeline import DeMRFitter

    models = {
        "human": BodyModel(load_model("builtin_human")),
        "quadruped": BodyModel(load_model("builtin_quadruped")),
    }
    cfg = FitConfig()
    cfg.quadruped.shape_hypothesis_axes = 3
    pipe = DeMRFitter(models, cfg)
    assert pipe.fitters["human"]._class_cfg.shape_hypothesis_axes == 1
    assert pipe.fitters["quadruped"]._class_cfg.shape_hypothesis_axes == 3
    for fitter in pipe.mimic_fitters.values():
        own = fitter._class_cfg
        assert own.shape_hypothesis_axes == 0 and own.pose_iterations == cfg.mimic_iterations
        assert fitter.config.silhouette_iterations == 0 and fitter.config.select_iterations == 0


def test_quadrupeds_finish_the_mask_best_problem_by_default():
    """Quadrupeds fit their masks, so the final choice between the best posture's hypotheses
    and the runner-up posture counts the silhouette terms too (select_with_mask, on for both
    classes): a fit with it never ends at a higher full objective than one without."""
    quad = BodyModel(load_model("builtin_quadruped"), torch.float64)
    assert FitConfig().quadruped.select_with_mask and FitConfig().human.select_with_mask
    syn = make_synthetic(quad, "stanford_extra24", 6, seed=5, masks=True)
    res = []
    for on in (False, True):
        q = dataclasses.replace(FAST.quadruped, select_with_mask=on)
        cfg = dataclasses.replace(FAST, quadruped=q)
        fitter = BodyFitter(quad, cfg)
        out = fitter.fit(syn.obs)
        res.append(_full_objective(fitter, syn.obs, out, cfg.silhouette_resolution))
    off, on = res
    assert (on <= off + 1e-9).all()
    assert (on < off - 1e-6).any()
