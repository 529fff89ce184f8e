"""Pose priors from priors/ in the fitter, and part pose priors learned from held-out fits."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from bodymodels import BodyModel, load_model
from bodymodels.rotations import axis_angle_to_matrix
from fitting import BodyFitter, FitConfig
from fitting.camera import project_perspective
from fitting.defaults import default_pose_prior, default_priors, model_priors
from fitting.part_prior import (
    PartRotations,
    load_part_fits,
    part_pose_prior,
    part_rotations,
    resolve_part_joints,
)
from fitting.synthetic import make_synthetic
from priors import GaussianPosePrior, MixturePosePrior
from priors.build_pose import (
    block_diagonal_pose_prior,
    fit_pose_prior,
    pose_prior_from_fit_results,
    poses_from_fit_results,
    resolve_joints,
)
from priors.io import load_pose_prior, save_prior
from tests.conftest import make_tiny_model

EAR_MEAN = np.array([0.0, 0.0, -0.6])  # left ear, body frame; the right one mirrored
MIRROR = np.array([1.0, -1.0, -1.0])  # axis-angle under x -> -x


@pytest.fixture(scope="module")
def tiny():
    return BodyModel(make_tiny_model(num_joints=4), torch.float64)


@pytest.fixture(scope="module")
def quad():
    return BodyModel(load_model("builtin_quadruped"), torch.float32)


def _ear_joints(model) -> list[int]:
    return resolve_joints(["LEar", "REar"], model.joint_names)


def test_pose_energy_is_l2_off_the_prior_and_mahalanobis_on_it(tiny):
    rng = np.random.default_rng(0)
    a = rng.normal(size=(6, 6))
    cov, mean = a @ a.T * 0.05 + 0.01 * np.eye(6), rng.normal(size=6) * 0.2
    prior = GaussianPosePrior(mean, cov, [1, 3], num_joints=4, dtype=torch.float64)
    cfg = FitConfig()
    for name in ("human", "quadruped"):  # the energy itself, not its robust form
        setattr(cfg, name, dataclasses.replace(getattr(cfg, name), learned_pose_robust=0.0))
    fitter = BodyFitter(tiny, cfg, pose_prior=prior)
    body = torch.tensor(rng.normal(size=(5, 3, 3)) * 0.3)
    terms = fitter.priors.pose_terms(body)
    np.testing.assert_allclose(terms["pose"], (body[:, 1] ** 2).sum(-1), rtol=1e-12)
    x = body[:, [0, 2]].reshape(5, 6).numpy() - mean
    ref = np.einsum("bi,ij,bj->b", x, np.linalg.inv(cov), x)
    np.testing.assert_allclose(terms["learned_pose"], ref, rtol=1e-9)
    without = BodyFitter(tiny, FitConfig()).priors.pose_terms(body)
    assert set(without) == {"pose"}
    np.testing.assert_allclose(without["pose"], (body**2).sum((1, 2)), rtol=1e-12)


def test_mixture_pose_energy_is_zero_at_the_best_component_and_has_exact_gradients(tiny):
    means = np.array([[0.3, 0, 0, 0, 0.2, 0], [-0.3, 0, 0, 0, -0.2, 0]])
    covs = np.stack([np.eye(6) * 0.04, np.eye(6) * 0.09])
    prior = MixturePosePrior(means, covs, np.array([0.7, 0.3]), [1, 2], num_joints=4,
                             dtype=torch.float64)  # fmt: skip
    fitter = BodyFitter(tiny, FitConfig(), pose_prior=prior)
    at_mean = torch.zeros(1, 3, 3, dtype=torch.float64)
    at_mean[0, :2] = torch.tensor(means[0]).reshape(2, 3)
    assert float(fitter.priors.pose_terms(at_mean)["learned_pose"][0]) == pytest.approx(0, abs=1e-9)
    body = torch.randn(3, 3, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda b: fitter.priors.pose_terms(b)["learned_pose"], (body,))
    assert (fitter.priors.pose_terms(body.detach())["learned_pose"] >= -1e-9).all()


def test_pose_priors_that_do_not_fit_the_model_are_refused(tiny):
    def prior(joints, **kw):
        d = 3 * len(joints)
        return GaussianPosePrior(np.zeros(d), np.eye(d), joints, dtype=torch.float64, **kw)

    with pytest.raises(ValueError, match="root"):
        BodyFitter(tiny, pose_prior=prior([0, 1], num_joints=4))
    with pytest.raises(ValueError, match="joints"):
        BodyFitter(tiny, pose_prior=prior([1], num_joints=35))
    with pytest.raises(ValueError, match="built for model"):
        BodyFitter(tiny, pose_prior=prior([1], num_joints=4, model_name="other"))
    with pytest.raises(ValueError, match="kinematic tree"):
        BodyFitter(tiny, pose_prior=prior([1], num_joints=4, model_kind="smpl"))


def _dogs_with_hanging_ears(model, n: int, seed: int, masks: bool = False):
    """Synthetic dogs whose ears hang by EAR_MEAN (+- 0.05 rad), everything else random."""
    gen = torch.Generator().manual_seed(seed)
    body = torch.randn(n, model.num_joints - 1, 3, generator=gen) * 0.15
    ears = _ear_joints(model)
    noise = torch.randn(n, 2, 3, generator=gen) * 0.05
    body[:, ears[0] - 1] = torch.tensor(EAR_MEAN, dtype=torch.float32) + noise[:, 0]
    body[:, ears[1] - 1] = torch.tensor(EAR_MEAN * MIRROR, dtype=torch.float32) + noise[:, 1]
    shape, _ = default_priors(model)
    dog = shape.class_index("dog")
    betas = torch.as_tensor(shape.sample(dog, n, np.random.default_rng(seed)), dtype=torch.float32)
    return make_synthetic(model, "stanford_extra24", n, seed=seed, noise_px=1.0, masks=masks,
                          body_pose=body, class_index=dog, betas=betas)  # fmt: skip


def _principal(syn) -> torch.Tensor:
    """(B,2) the synthetic camera's principal point: the image centre."""
    hw = syn.obs.image_size.double()
    return torch.stack([hw[:, 1] / 2, hw[:, 0] / 2], dim=-1)


def _clean_px(syn) -> torch.Tensor:
    """(B,K,2) noiseless keypoints in pixels."""
    return project_perspective(
        syn.keypoints_3d.double(), syn.truth.focal.double(), _principal(syn)
    )[0]


def _tips(model) -> list[int]:
    from bodymodels.layouts import get_layout

    names = get_layout("stanford_extra24").names
    return [names.index("left_ear_tip"), names.index("right_ear_tip")]


def test_a_pose_prior_fills_in_held_out_ears(quad):
    """Recovery: dogs whose ears hang (a systematic pose the L2 prior pulls back to rest),
    ear tips held out, fitted from the truth with the ears at rest (so only the ears are in
    question). A prior centred on the hanging pose puts the tips where they are; the L2 prior
    leaves them off. Measured (seed 3): median tip error 1.8 px against 5.8 px."""
    syn = _dogs_with_hanging_ears(quad, 6, seed=3)
    obs, tips, clean = syn.obs, _tips(quad), _clean_px(syn).float()
    obs.eval_confidence = obs.confidence.clone()
    obs.confidence[:, tips] = 0
    shape, limits = default_priors(quad)
    ears = _ear_joints(quad)
    mean = np.concatenate([EAR_MEAN, EAR_MEAN * MIRROR])
    prior = GaussianPosePrior(mean, np.eye(6) * 0.1**2, ears, num_joints=quad.num_joints,
                              model_name=quad.name, model_kind=quad.kind)  # fmt: skip
    cfg = FitConfig(silhouette_iterations=0, init_with_hypotheses=False)
    start = dataclasses.replace(syn.truth, pose=syn.truth.pose.clone())
    start.pose[:, ears] = 0
    l2 = BodyFitter(quad, cfg, shape, limits).fit(obs, init=start, keep_translation=True)
    learned = BodyFitter(quad, cfg, shape, limits, pose_prior=prior).fit(
        obs, init=start, keep_translation=True
    )

    def tip_err(out):
        return float((out.keypoints_2d[:, tips] - clean[:, tips]).norm(dim=-1).median())

    assert tip_err(learned) < 0.5 * tip_err(l2), (tip_err(learned), tip_err(l2))
    assert all(np.isfinite(q.learned_pose_energy) for q in learned.quality)
    assert all(np.isnan(q.learned_pose_energy) for q in l2.quality)
    seen = [i for i in range(obs.keypoints.shape[1]) if i not in tips]
    err = lambda o: (o.keypoints_2d[:, seen] - clean[:, seen]).norm(dim=-1).mean()  # noqa: E731
    assert err(learned) < 1.2 * err(l2)


def _truth_with_rest_ears(quad, syn):
    """(params dict of the true bodies with the ears at rest, true ear rotations (N,2,3))."""
    ears = _ear_joints(quad)
    pose = syn.truth.pose.double().clone()
    true_ears = pose[:, ears].clone()
    pose[:, ears] = 0
    params = {
        "betas": syn.truth.betas.double(), "pose": pose, "transl": syn.truth.transl.double(),
        "focal": syn.truth.focal.double().reshape(-1), "principal": _principal(syn),
    }  # fmt: skip
    return params, true_ears


def test_part_rotations_bring_the_part_onto_its_labels_and_say_what_they_observed(quad):
    model = BodyModel(load_model("builtin_quadruped"), torch.float64)
    syn = _dogs_with_hanging_ears(quad, 4, seed=5)
    params, true_ears = _truth_with_rest_ears(quad, syn)
    tips, ears = _tips(quad), _ear_joints(quad)
    conf = torch.zeros(syn.obs.confidence.shape, dtype=torch.float64)
    conf[:, tips] = 1
    conf[0, tips[1]] = 0  # instance 0: right ear tip unlabelled
    kp = _clean_px(syn)
    scale = torch.full((4,), 150.0, dtype=torch.float64)
    rot = part_rotations(model, params, kp, conf, "stanford_extra24", ears, scale,
                         ids=["a", "b", "c", "d"])  # fmt: skip
    assert rot.observed.tolist() == [[True, False]] + [[True, True]] * 3
    assert rot.err_before.mean() > 3 and rot.err_after.max() < 0.05
    assert np.allclose(rot.rotations[0, 1], 0)  # unobserved: left where the fit had it
    pose = params["pose"].clone()
    pose[:, ears] = torch.as_tensor(rot.rotations)
    k3, _ = model.keypoints("stanford_extra24", params["betas"], axis_angle_to_matrix(pose),
                            params["transl"])  # fmt: skip
    px = project_perspective(k3, params["focal"], params["principal"])[0]
    d = (px[:, tips] - kp[:, tips]).norm(dim=-1)
    assert float(d[conf[:, tips] > 0].max()) < 0.05
    # one keypoint leaves the twist free: the rotations need not be the true ones, but their
    # swing (the direction of the ear) is; the tip positions above say so
    one = part_rotations(model, {k: v[2:3] for k, v in params.items()}, kp[2:3], conf[2:3],
                         "stanford_extra24", ears, scale[2:3])  # fmt: skip
    np.testing.assert_allclose(one.rotations[0], rot.rotations[2], atol=1e-9)  # no cross-talk


def test_part_pose_prior_is_per_joint_from_observing_rows_and_leaves_rows_out(quad):
    rng = np.random.default_rng(0)
    rots = rng.normal(size=(8, 2, 3)) * 0.2 + np.array([[0.1, 0, -0.5], [0.1, 0, 0.5]])
    observed = np.ones((8, 2), bool)
    observed[0, 1] = observed[5, 0] = False
    pr = PartRotations([f"i{k}" for k in range(8)], _ear_joints(quad), rots, observed,
                       np.ones(8), np.zeros(8))  # fmt: skip
    rec = part_pose_prior(pr, quad)
    np.testing.assert_allclose(rec.means[0, 0, :3], rots[observed[:, 0], 0].mean(0), atol=1e-12)
    np.testing.assert_allclose(rec.means[0, 0, 3:], rots[observed[:, 1], 1].mean(0), atol=1e-12)
    assert np.all(rec.covs[0, 0, :3, 3:] == 0)
    assert rec.joints.tolist() == _ear_joints(quad) and rec.model_name == quad.name
    loo = part_pose_prior(pr, quad, rows=range(1, 8))
    np.testing.assert_allclose(loo.means[0, 0, :3], rots[1:][observed[1:, 0], 0].mean(0))
    with pytest.raises(ValueError, match="observed in 2 instances"):
        part_pose_prior(pr, quad, rows=[0, 1, 5])
    with pytest.raises(ValueError, match="root"):
        resolve_part_joints(quad, ["root"])


def test_block_diagonal_pose_priors_refuse_overlap_and_other_models():
    poses = np.random.default_rng(1).normal(size=(20, 5, 3))
    a = fit_pose_prior(poses, [1], model_name="m")
    b = fit_pose_prior(poses, [3], model_name="m")
    both = block_diagonal_pose_prior([a, b])
    assert both.joints.tolist() == [1, 3] and both.dim == 6
    with pytest.raises(ValueError, match="overlap"):
        block_diagonal_pose_prior([a, a])
    with pytest.raises(ValueError, match="different models"):
        block_diagonal_pose_prior([a, fit_pose_prior(poses, [3], model_name="n")])
    with pytest.raises(ValueError, match="unknown joint"):
        resolve_joints(["nope"], ["root", "a"])
    with pytest.raises(ValueError, match="twice"):
        resolve_joints(["a", "1"], ["root", "a"])


def _write_fit_results(folder, model, params: dict, ids: list[str], status=None) -> None:
    """``scripts/fit.py``-style instance results (<id>.json + <id>.npz)."""
    folder.mkdir(parents=True, exist_ok=True)
    for k, sid in enumerate(ids):
        meta = {
            "id": sid, "class": "dog", "status": (status or {}).get(sid, "ok"),
            "model": model.name, "quality": {"score": 0.9},
            "camera": {"principal": params["principal"][k].tolist()},
        }  # fmt: skip
        (folder / f"{sid}.json").write_text(json.dumps(meta))
        np.savez(folder / f"{sid}.npz", **{n: params[n][k].numpy() for n in
                                           ("betas", "pose", "transl", "focal")})  # fmt: skip


def test_learning_an_ear_prior_end_to_end_from_annotations_and_held_out_fits(quad, tmp_path):
    """Annotated dogs (simple JSON) + their fits without ear tips -> part-pose prior file ->
    the fitter loads it (through the run's prior options) and its means hang the ears."""
    model = BodyModel(load_model("builtin_quadruped"), torch.float64)
    syn = _dogs_with_hanging_ears(quad, 5, seed=7)
    params, true_ears = _truth_with_rest_ears(quad, syn)
    kp = _clean_px(syn)
    images = []
    for k in range(5):
        rows = [[float(x), float(y), 1.0] for x, y in kp[k].tolist()]
        images.append({"image": f"dog{k}.png", "width": 256, "height": 256,
                       "coordinates": "image_frame", "layout": "stanford_extra24",
                       "class": "dog", "instances": [{"keypoints": rows}]})  # fmt: skip
    ann = tmp_path / "dogs.json"
    ann.write_text(json.dumps(images))
    ids = [f"dog{k}_0" for k in range(5)]
    _write_fit_results(tmp_path / "fits", model, params, ids, status={"dog4_0": "failed"})
    p, kps, conf, scale, layout, used = load_part_fits(
        tmp_path / "fits", ann, model, ["left_ear_tip", "right_ear_tip"]
    )
    assert used == ids[:4] and layout == "stanford_extra24"
    assert conf.sum(-1).tolist() == [2.0] * 4
    rot = part_rotations(model, p, kps, conf, layout, _ear_joints(model), scale, ids=used)
    rec = part_pose_prior(rot, model)
    path = tmp_path / "ear_prior.npz"
    save_prior(path, rec)
    _, _, pose_prior = model_priors(quad, pose_path=path)
    # the ears get the file's prior, the rest of the body the shipped posture prior
    ears = _ear_joints(quad)
    assert pose_prior.joints[-len(ears) :] == ears
    assert set(pose_prior.joints[: -len(ears)]) == set(default_pose_prior(quad).joints)
    BodyFitter(quad, FitConfig(), pose_prior=pose_prior)  # accepted by the fitter
    # the learned mean hangs the ears like the truth: the tips it projects to (measured 2.6 px
    # off the true ones, against 7.5 px with the ears at rest)
    k_rest = lambda ear_aa: _tip_positions(model, p, ear_aa)  # noqa: E731
    mean = torch.as_tensor(rec.means[0, 0]).reshape(2, 3)
    got = k_rest(mean.expand(4, 2, 3))
    want = k_rest(true_ears[:4])
    assert float((got - want).norm(dim=-1).mean()) < 0.4 * float(
        (k_rest(torch.zeros(4, 2, 3, dtype=torch.float64)) - want).norm(dim=-1).mean()
    )
    with pytest.raises(ValueError, match="not in layout"):
        load_part_fits(tmp_path / "fits", ann, model, ["left_ear"])
    with pytest.raises(FileNotFoundError):
        model_priors(quad, pose_path=tmp_path / "missing.npz")


def _tip_positions(model, params, ears_aa):
    """(N,2,2) projected ear tips (pixels) with the ear rotations ``ears_aa`` (N,2,3)."""
    pose = params["pose"].clone()
    pose[:, _ear_joints(model)] = ears_aa
    k3, _ = model.keypoints("stanford_extra24", params["betas"], axis_angle_to_matrix(pose),
                            params["transl"])  # fmt: skip
    n = len(ears_aa)
    return project_perspective(k3, params["focal"][:n], params["principal"][:n])[0][:, _tips(model)]


def test_pose_priors_from_fit_results_and_the_command_line(quad, tmp_path):
    model = BodyModel(load_model("builtin_quadruped"), torch.float64)
    syn = _dogs_with_hanging_ears(quad, 6, seed=9)
    params, true_ears = _truth_with_rest_ears(quad, syn)
    params["pose"] = syn.truth.pose.double()
    _write_fit_results(tmp_path / "fits", model, params, [f"d{k}" for k in range(6)])
    poses, ids, name, summary = poses_from_fit_results(tmp_path / "fits", model_name=model.name)
    assert poses.shape == (6, model.num_joints, 3) and name == model.name and ids[0] == "d0"
    rec, used, _ = pose_prior_from_fit_results(tmp_path / "fits", ["LEar", "REar"], model)
    ears = _ear_joints(model)
    np.testing.assert_allclose(rec.means[0, 0], poses[:, ears].reshape(6, 6).mean(0))
    with pytest.raises(ValueError, match="root"):
        pose_prior_from_fit_results(tmp_path / "fits", ["root"], model)
    with pytest.raises(ValueError, match="no usable fits of classes"):
        poses_from_fit_results(tmp_path / "fits", classes=("horse",))
    main = _build_priors_main()
    out = tmp_path / "prior.npz"
    assert main(["pose-fits", str(tmp_path / "fits"), "--joints", "LEar,REar", "--out",
                 str(out)]) == 0  # fmt: skip
    loaded = load_pose_prior(out, model_name=model.name)
    np.testing.assert_allclose(loaded.means[0, 0].numpy(), rec.means[0, 0], atol=1e-6)
    assert main(["pose-fits", str(tmp_path / "fits"), "--joints", "Nope", "--out",
                 str(out)]) == 2  # fmt: skip


def _build_priors_main():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "scripts" / "build_priors.py"
    spec = importlib.util.spec_from_file_location("build_priors_cli", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.main


def test_the_official_smal_pose_prior_file_is_rotated_into_the_model_frames(quad, tmp_path):
    from priors.io import load_smal_pose_prior_for_model, smal_pose_record
    from tests.conftest import shared_path

    pkl = shared_path("smal_reference", "walking_toy_symmetric_pose_prior_with_cov_35parts.pkl")
    path = tmp_path / "smal_pose.npz"
    save_prior(path, smal_pose_record(pkl))  # what build_priors.py smal-official --pose writes
    _, _, from_file = model_priors(quad, pose_path=path)
    direct = load_smal_pose_prior_for_model(pkl, quad)
    np.testing.assert_allclose(from_file.means.numpy(), direct.means.numpy(), atol=1e-6)
    np.testing.assert_allclose(from_file.whiten.numpy(), direct.whiten.numpy(), atol=1e-4)
    raw = load_pose_prior(path)  # native frames: differs for the built-in (body-frame) model
    assert not np.allclose(raw.means.numpy(), direct.means.numpy(), atol=1e-3)
    fitter = BodyFitter(quad, FitConfig(), pose_prior=from_file)
    assert fitter.priors.l2_joints.sum() == 0  # it covers every joint but the root
    human = BodyModel(load_model("builtin_human"))
    with pytest.raises(ValueError, match="kinematic tree"):
        model_priors(human, pose_path=path)


def test_a_smplify_mixture_file_drives_a_human_fit(tmp_path):
    """build_priors.py smplify-gmm -> --human-pose-prior: a mixture over SMPL's 23 body joints
    (random here, in gmm_08.pkl's layout) is loaded for the built-in human and fitted with."""
    import pickle

    from tests.conftest import fast_fit_config

    rng = np.random.default_rng(2)
    means = rng.normal(size=(2, 69)) * 0.1
    covs = np.stack([np.eye(69) * 0.05, np.eye(69) * 0.2])
    with open(tmp_path / "gmm_02.pkl", "wb") as fh:
        pickle.dump({"means": means, "covars": covs, "weights": np.array([0.6, 0.4])}, fh)
    out = tmp_path / "smplify.npz"
    assert (
        _build_priors_main()(["smplify-gmm", str(tmp_path / "gmm_02.pkl"), "--out", str(out)]) == 0
    )
    human = BodyModel(load_model("builtin_human"))
    shape, limits, pose = model_priors(human, pose_path=out)
    assert pose.joints == list(range(1, 24)) and pose.num_components == 2
    syn = make_synthetic(human, "coco17", 2, seed=1, masks=False)
    cfg = fast_fit_config(10, 20, yaw_hypotheses=4, select_iterations=5, silhouette_iterations=0)
    fit = BodyFitter(human, cfg, shape, limits, pose_prior=pose).fit(syn.obs)
    assert all(q.status == "ok" and q.learned_pose_energy >= -1e-4 for q in fit.quality)
    assert all(q.pose_energy == 0 for q in fit.quality)  # every body joint is the mixture's


def test_learning_rounds_refit_with_the_prior_resume_and_refuse_bad_requests(tmp_path):
    """learn_part_prior: round 1 fits with the tips held out, round 2 refits with round 1's
    prior (combined with the shipped posture prior on the body); a second call refits
    nothing."""
    from pathlib import Path

    from fitting.part_prior import PartConfig, learn_part_prior
    from fitting.run import RunConfig
    from tests.conftest import fast_fit_config

    examples = Path(__file__).resolve().parents[1] / "examples"
    (dog,) = [d for d in json.loads((examples / "annotations.json").read_text())
              if d["instances"][0].get("class") == "dog"]  # fmt: skip
    recs = []
    for k in range(3):
        r = json.loads(json.dumps(dog))
        r["instances"][0]["id"] = f"d{k}"
        recs.append(r)
    ann = tmp_path / "dogs.json"
    ann.write_text(json.dumps(recs))
    fast = fast_fit_config(10, 20, yaw_hypotheses=4, select_iterations=5, silhouette_iterations=5)
    run = RunConfig(quadruped_model="builtin_quadruped", fit=fast, mimic=False, overlays=False,
                    mesh_formats=(), holdout=("chin",))  # fmt: skip
    work, tips = tmp_path / "work", ["left_ear_tip", "right_ear_tip"]
    rec, rounds = learn_part_prior(ann, work, ["LEar", "REar"], tips, run, examples,
                                   PartConfig(rounds=2, iterations=15))  # fmt: skip
    assert len(rounds) == 2 and rounds[1].ids == ["d0", "d1", "d2"]
    for k in (1, 2):
        assert (work / f"round{k}" / "part_prior.npz").is_file()
    # a short fit of a rendered dog: its ear tips cannot all be reached by ear rotations alone
    # (measured 12.8 -> 8.6 px in round 1, 9.3 -> 8.4 px in round 2, whose prior moved them)
    assert rounds[0].err_after.mean() < 0.8 * rounds[0].err_before.mean()
    assert all((r.err_after <= r.err_before + 1e-6).all() for r in rounds)
    assert rounds[1].err_before.mean() < rounds[0].err_before.mean()
    q1 = json.loads((work / "round1" / "instances" / "d0.json").read_text())
    q2 = json.loads((work / "round2" / "instances" / "d0.json").read_text())
    # round 1 fits with the shipped posture prior on the body, round 2 adds the ears' prior
    assert np.isfinite(q1["quality"]["learned_pose_energy"])
    assert np.isfinite(q2["quality"]["learned_pose_energy"])
    assert set(q2["metrics"]) >= {"holdout_pck@0.15"}  # tips and chin held out, evaluated
    assert rec.joints.tolist() == [33, 34]
    stamp = (work / "round2" / "instances" / "d0.json").stat().st_mtime_ns
    again, _ = learn_part_prior(ann, work, ["LEar", "REar"], tips, run, examples,
                                PartConfig(rounds=2, iterations=15))  # fmt: skip
    assert (work / "round2" / "instances" / "d0.json").stat().st_mtime_ns == stamp
    np.testing.assert_allclose(again.means, rec.means)
    from bodymodels.config import save_config

    save_config(tmp_path / "run.json", run)  # the command line, on the same (finished) rounds
    out = tmp_path / "ears.npz"
    argv = ["part-pose", str(ann), "--work", str(work), "--images", str(examples), "--joints",
            "LEar,REar", "--keypoints", ",".join(tips), "--run-config", str(tmp_path / "run.json"),
            "--out", str(out), "--iterations", "15", "--rounds", "2"]  # fmt: skip
    assert _build_priors_main()(argv) == 0
    np.testing.assert_allclose(load_pose_prior(out).means.numpy()[0], rec.means[0], atol=1e-6)
    with pytest.raises(ValueError, match="rounds set it"):
        learn_part_prior(ann, work, ["LEar"], tips, dataclasses.replace(
            run, quadruped_pose_prior="x.npz"), examples)  # fmt: skip
    with pytest.raises(ValueError, match="no single class"):
        learn_part_prior(ann, work, ["LEar"], ["nope"], run, examples)


def test_shape_prior_files_replace_the_shipped_one(quad, tmp_path):
    from priors.io import DEFAULT_QUADRUPED_PRIOR_FILE, load_prior_record

    shipped, _ = default_priors(quad)
    shape, limits, pose = model_priors(quad, shape_path=DEFAULT_QUADRUPED_PRIOR_FILE)
    assert pose.joints == default_pose_prior(quad).joints  # the shipped posture prior
    assert limits is not None and shape.class_names == shipped.class_names
    np.testing.assert_allclose(shape.means.numpy(), shipped.means.numpy())
    rec = load_prior_record(DEFAULT_QUADRUPED_PRIOR_FILE)
    short = dataclasses.replace(
        rec, means=rec.means[..., :5], covs=rec.covs[..., :5, :5], param_names=rec.param_names[:5],
        pooled_mean=None, pooled_cov=None,
    )  # fmt: skip
    save_prior(tmp_path / "short.npz", short)
    with pytest.raises(ValueError, match="over 5 betas"):
        model_priors(quad, shape_path=tmp_path / "short.npz")
