"""Annealing of the learned pose prior: a strong weight while the pose's mode is chosen, the
final weight (``ClassSettings.learned_pose_prior_final``) in the final refinement."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from bodymodels import BodyModel
from fitting import BodyFitter, FitConfig
from fitting.state import FitState
from fitting.synthetic import make_synthetic
from priors import GaussianPosePrior
from tests.conftest import fast_fit_config, make_tiny_keypoint_model

STRONG, FINAL = 1e-1, 1e-3


@pytest.fixture(scope="module")
def tiny():
    return BodyModel(make_tiny_keypoint_model(), torch.float64)


@pytest.fixture(scope="module")
def prior(tiny):
    """A Gaussian on every non-root joint, centred away from the synthetic poses (so a strong
    weight pulls the fit off its keypoints)."""
    rng = np.random.default_rng(0)
    nj = tiny.num_joints
    mean = rng.normal(size=3 * (nj - 1)) * 0.4
    return GaussianPosePrior(
        mean, np.eye(3 * (nj - 1)) * 0.05, list(range(1, nj)), num_joints=nj, dtype=torch.float64
    )


def _config(final: float | None, final_iterations: int = 20, strong: float = STRONG, **kw):
    cfg = fast_fit_config(
        8, 20, yaw_hypotheses=2, select_iterations=6, silhouette_iterations=6, mimic_iterations=0
    )
    for name in ("human", "quadruped"):
        cls = dataclasses.replace(
            getattr(cfg, name),
            learned_pose_prior=strong,
            learned_pose_prior_final=final,
            final_iterations=final_iterations,
            **kw,
        )
        setattr(cfg, name, cls)
    return cfg


def _obs(tiny, n: int = 3, masked: tuple[int, ...] = ()):
    obs = make_synthetic(tiny, "coco17", n, seed=5, noise_px=0.5, masks=True).obs
    obs.masks = [m if i in masked else None for i, m in enumerate(obs.masks)]
    return obs


def _spy(fitter: BodyFitter, calls: list) -> None:
    """Record (rows, iterations, learned-prior weight of the task) of every _optimise call."""
    inner = fitter._optimise

    def spy(st, tg, names, lr, iters, *a, **kw):
        calls.append((st.x.shape[0], iters, tg.get("learned_pose_weight")))
        return inner(st, tg, names, lr, iters, *a, **kw)

    fitter._optimise = spy


@pytest.mark.parametrize("compete", [True, False])
def test_stages_take_the_strong_weight_then_the_final_one(tiny, prior, compete):
    obs = _obs(tiny, 3, masked=(1,))
    fitter = BodyFitter(tiny, _config(FINAL, anneal_compete=compete), pose_prior=prior)
    calls: list = []
    _spy(fitter, calls)
    out = fitter.fit(obs)
    assert all(r.status == "ok" for r in out.quality)
    cfg, nh = fitter._class_cfg, fitter.config.yaw_hypotheses
    # rigid and selection on every hypothesis, pose+shape on the kept ones at the strong weight
    # (with competing copies at the final weight, batched beside them); then the final stage
    # on the strong-weight ones and the silhouette stage of the masked instance (and its
    # second problem, if any): final weight
    assert [c[1:] for c in calls[:2]] == [
        (cfg.rigid_iterations, STRONG),
        (fitter.config.select_iterations, STRONG),
    ]
    assert calls[0][0] == calls[1][0] == 3 * nh
    rows, iters, weight = calls[2]
    assert iters == cfg.pose_iterations
    if compete:  # each instance's kept problems, then as many competitors
        kept = rows // 2
        per = kept // 3
        expect = torch.tensor(([STRONG] * per + [FINAL] * per) * 3, dtype=weight.dtype)
        torch.testing.assert_close(weight, expect, rtol=0, atol=0)
    else:
        kept = rows
        assert weight == STRONG
    assert calls[3] == (kept, cfg.final_iterations, FINAL)
    sil = calls[4]
    assert sil[1:] == (fitter.config.silhouette_iterations, FINAL) and sil[0] in (1, 2)
    assert len(calls) == 5


def _state_and_targets(tiny, n: int = 4):
    """A batch of ``n`` posed problems (random body pose, non-zero shape) and their targets."""
    nj = tiny.num_joints
    body = torch.as_tensor(np.random.default_rng(1).normal(size=(n, nj - 1, 3)) * 0.3)
    st = FitState.pack(
        torch.eye(3, dtype=torch.float64).expand(n, 3, 3),
        torch.zeros(n, 3, dtype=torch.float64),
        body,
        torch.full((n, tiny.num_betas), 0.5, dtype=torch.float64),
        torch.zeros(n, 2, dtype=torch.float64),
        torch.full((n, 1), math.log(3.0), dtype=torch.float64),
        torch.full((n,), math.log(500.0), dtype=torch.float64),
    )
    obs = _obs(tiny, n)
    tg = {
        "layout": obs.layout,
        "keypoints": obs.keypoints.double(),
        "confidence": obs.confidence.double(),
        "principal": obs.principal_points().double(),
        "scale": obs.bbox[:, 2:].double().max(-1).values,
        "class_index": None,
        "class_probs": None,
    }
    return st, tg


def test_shape_prior_weight_per_class(tiny):
    cfg = _config(FINAL)
    st, tg = _state_and_targets(tiny)
    ones = torch.ones_like(tg["confidence"])
    cfg.human = dataclasses.replace(cfg.human, shape_prior=None)
    e_global, terms = BodyFitter(tiny, cfg)._energy(st, tg, ones, priors=True)
    cfg.human = dataclasses.replace(cfg.human, shape_prior=0.25)
    e_class, _ = BodyFitter(tiny, cfg)._energy(st, tg, ones, priors=True)
    assert (terms["shape"] > 0).all()
    expected = (0.25 - cfg.weights.shape_prior) * terms["shape"]
    torch.testing.assert_close(e_class - e_global, expected, rtol=1e-9, atol=1e-12)
    shipped = FitConfig()  # humans 2e-4; quadrupeds take the global weight
    assert shipped.human.shape_prior == 2e-4 and shipped.quadruped.shape_prior is None


def test_energy_charges_the_learned_prior_at_the_task_weight(tiny, prior):
    fitter = BodyFitter(tiny, _config(FINAL), pose_prior=prior)
    st, tg = _state_and_targets(tiny)
    ones = torch.ones_like(tg["confidence"])
    e_default, terms = fitter._energy(st, tg, ones, priors=True)
    e_final, _ = fitter._energy(st, {**tg, "learned_pose_weight": FINAL}, ones, priors=True)
    e_zero, _ = fitter._energy(st, {**tg, "learned_pose_weight": 0.0}, ones, priors=True)
    learned = terms["learned_pose"]
    assert (learned > 0).all()
    torch.testing.assert_close(e_default - e_zero, STRONG * learned, rtol=1e-9, atol=1e-12)
    torch.testing.assert_close(e_final - e_zero, FINAL * learned, rtol=1e-9, atol=1e-12)
    assert fitter.learned_pose_weight == STRONG and fitter.learned_pose_weight_final == FINAL
    assert BodyFitter(tiny, _config(None)).learned_pose_weight_final == STRONG


def test_final_weight_equal_to_the_strong_one_is_the_single_weight_path(tiny, prior):
    obs = _obs(tiny, 3, masked=(2,))
    a = BodyFitter(tiny, _config(None), pose_prior=prior).fit(obs)
    b = BodyFitter(tiny, _config(STRONG, 20), pose_prior=prior).fit(obs)
    for name in ("betas", "pose", "transl", "focal"):
        assert torch.equal(getattr(a.params, name), getattr(b.params, name))
    assert [q.loss for q in a.quality] == [q.loss for q in b.quality]
    assert [q.iterations for q in a.quality] == [q.iterations for q in b.quality]


def test_the_final_stage_matches_the_keypoints_within_the_chosen_mode(tiny, prior):
    obs = _obs(tiny, 4)
    single = BodyFitter(tiny, _config(None), pose_prior=prior).fit(obs)
    cfg = _config(0.0, 40, anneal_compete=False)
    annealed = BodyFitter(tiny, cfg, pose_prior=prior).fit(obs)
    err_single = np.mean([q.kp_err_px for q in single.quality])
    err_annealed = np.mean([q.kp_err_px for q in annealed.quality])
    assert err_annealed < 0.7 * err_single
    # the final stage refines the problem the strong prior chose: the same yaw hypothesis
    assert [q.hypothesis for q in single.quality] == [q.hypothesis for q in annealed.quality]


def test_competing_final_weight_problems_never_end_higher(tiny, prior):
    # a prior so strong that it pins the pose at its centre, off the true poses; no final
    # stage: the final-weight problems fit the keypoints, and win on the final objective
    obs = _obs(tiny, 2)  # no masks: the finished problem is the last choice
    cfg = {"final": 0.0, "final_iterations": 0, "strong": 10.0}
    alone = BodyFitter(tiny, _config(**cfg, anneal_compete=False), pose_prior=prior).fit(obs)
    both = BodyFitter(tiny, _config(**cfg, anneal_compete=True), pose_prior=prior).fit(obs)
    la, lb = np.array([q.loss for q in alone.quality]), np.array([q.loss for q in both.quality])
    assert (lb <= la + 1e-12).all() and (lb < la - 1e-3).any()
    err = [np.mean([q.kp_err_px for q in out.quality]) for out in (alone, both)]
    assert err[1] < err[0]


def test_mimic_fitters_keep_one_weight_the_final_one():
    from bodymodels import load_model
    from fitting.config import FitConfig
    from fitting.pipeline import DeMRFitter

    models = {
        "human": BodyModel(load_model("builtin_human")),
        "quadruped": BodyModel(load_model("builtin_quadruped")),
    }
    cfg = FitConfig()
    cfg.quadruped.learned_pose_prior = 3e-2
    pipe = DeMRFitter(models, cfg)
    human = pipe.fitters["human"]
    assert (human.learned_pose_weight, human.learned_pose_weight_final) == (1e-3, 3e-4)
    mimic = pipe.mimic_fitters["human"]
    assert (mimic.learned_pose_weight, mimic.learned_pose_weight_final) == (3e-4, 3e-4)
    quad = pipe.mimic_fitters["quadruped"]
    assert (quad.learned_pose_weight, quad.learned_pose_weight_final) == (3e-2, 3e-2)
