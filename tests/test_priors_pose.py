"""Pose priors (Gaussian, max-mixture, official SMAL) and joint limits (SMAL, SMPL)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.stats import multivariate_normal

from bodymodels.rotations import axis_angle_to_matrix
from bodymodels.skeletons import SMAL_JOINT_NAMES, SMPL_JOINT_NAMES
from priors.build_pose import fit_pose_prior
from priors.config import ShapeFitConfig
from priors.io import load_pose_prior, load_smal_pose_prior, save_prior
from priors.joint_limits import (
    SMAL_LIMITS_NATIVE,
    SMAL_NATIVE_TO_BODY,
    SMPL_LIMITS,
    JointLimitPrior,
    joint_limits_for_model,
    smal_joint_limits,
    smpl_joint_limits,
)
from priors.pose import GaussianPosePrior, MixturePosePrior
from tests.conftest import shared_path

SMAL_POSE = ("smal_reference", "walking_toy_symmetric_pose_prior_with_cov_35parts.pkl")


def _spd(d: int, rng: np.random.Generator, s: float = 0.05) -> np.ndarray:
    a = rng.normal(size=(d, d))
    return s * (a @ a.T / d + 0.3 * np.eye(d))


def test_gaussian_pose_prior_closed_form_and_inputs():
    rng = np.random.default_rng(0)
    joints = [1, 3]
    mean, cov = rng.normal(size=6) * 0.2, _spd(6, rng)
    p = GaussianPosePrior(mean, cov, joints, num_joints=4, dtype=torch.float64)
    pose = torch.tensor(rng.normal(size=(5, 4, 3)) * 0.3)
    x = pose[:, joints].reshape(5, -1).numpy()
    ref_d2 = np.einsum("bi,ij,bj->b", x - mean, np.linalg.inv(cov), x - mean)
    np.testing.assert_allclose(p(pose, energy="mahalanobis").numpy(), ref_d2, rtol=1e-10)
    np.testing.assert_allclose(
        p(pose).numpy(), -multivariate_normal(mean, cov).logpdf(x), rtol=1e-10
    )
    # flat and rotation-matrix inputs give the same energy
    torch.testing.assert_close(p(pose.reshape(5, -1)), p(pose))
    torch.testing.assert_close(p(axis_angle_to_matrix(pose)), p(pose), rtol=1e-8, atol=1e-8)
    with pytest.raises(ValueError, match="pose has 3 joints"):
        p(pose[:, :3])


def test_max_mixture_includes_weight_and_logdet_constants():
    joints = [0]
    means = np.array([[0.0, 0, 0], [0.5, 0, 0]])
    covs = np.stack([np.eye(3) * 1e-3, np.eye(3) * 1.0])
    p = MixturePosePrior(means, covs, np.array([0.9, 0.1]), joints, dtype=torch.float64)
    x = torch.tensor([[[0.2, 0.0, 0.0]]], dtype=torch.float64)
    comp = [
        -np.log(w) - multivariate_normal(m, c).logpdf(x[0, 0].numpy())
        for w, m, c in zip([0.9, 0.1], means, covs, strict=True)
    ]
    assert p(x).item() == pytest.approx(min(comp), rel=1e-10)
    # Euclidean-nearest mean is component 0, but the likelihood picks the broad component 1
    assert int(np.argmin(comp)) == 1


def test_pose_prior_gradcheck():
    rng = np.random.default_rng(1)
    means = rng.normal(size=(3, 6)) * 0.3
    covs = np.stack([_spd(6, rng) for _ in range(3)])
    p = MixturePosePrior(means, covs, np.array([0.2, 0.5, 0.3]), [0, 2], dtype=torch.float64)
    pose = torch.tensor(rng.normal(size=(4, 3, 3)) * 0.3, requires_grad=True)
    assert torch.autograd.gradcheck(lambda q: p(q), (pose,))
    assert torch.autograd.gradcheck(lambda q: p(q, energy="mahalanobis"), (pose,))


def test_closed_form_nll_equals_autograd_with_padding_components():
    """The pose prior's energy (GaussianBank.first_class_nll, a hand-written gradient) equals
    class_nll's value and autograd gradient, and never picks a padding (weight 0) component
    even where its mean is the nearest."""
    from priors.gaussian import GaussianBank

    rng = np.random.default_rng(4)
    means = rng.normal(size=(2, 4, 6)) * 0.3
    covs = np.stack([[_spd(6, rng) for _ in range(4)] for _ in range(2)])
    weights = np.array([[0.3, 0.0, 0.5, 0.2], [0.25, 0.25, 0.25, 0.25]])
    bank = GaussianBank(means, covs, weights, dtype=torch.float64)
    x = torch.tensor(rng.normal(size=(7, 6)) * 0.3, requires_grad=True)
    x_pad = torch.tensor(means[0, 1:2], requires_grad=True)  # on the padding mean
    for pts in (x, x_pad):
        fast, slow = bank.first_class_nll(pts), bank.class_nll(pts)[:, 0]
        assert torch.isfinite(fast).all()
        torch.testing.assert_close(fast, slow, rtol=1e-12, atol=1e-12)
        (g_fast,) = torch.autograd.grad(fast.sum(), pts)
        (g_slow,) = torch.autograd.grad(slow.sum(), pts)
        torch.testing.assert_close(g_fast, g_slow, rtol=1e-10, atol=1e-10)
    assert torch.autograd.gradcheck(bank.first_class_nll, (x,))


def test_rotated_prior_matches_conjugated_rotations():
    rng = np.random.default_rng(2)
    p = GaussianPosePrior(rng.normal(size=6) * 0.2, _spd(6, rng), [0, 1], dtype=torch.float64)
    r = SMAL_NATIVE_TO_BODY
    pr = p.rotated(r)
    pose = torch.tensor(rng.normal(size=(3, 2, 3)) * 0.3)
    rot = axis_angle_to_matrix(pose)
    rt = torch.tensor(r)
    conj = rt @ rot @ rt.T  # the same physical rotations expressed in the rotated frame
    torch.testing.assert_close(pr(conj), p(pose), rtol=1e-8, atol=1e-8)


def test_fit_pose_prior_roundtrip(tmp_path):
    rng = np.random.default_rng(3)
    mean, cov = rng.normal(size=6) * 0.2, _spd(6, rng)
    x = rng.multivariate_normal(mean, cov, size=5000)
    poses = np.zeros((5000, 3, 3))
    poses[:, [1, 2]] = x.reshape(-1, 2, 3)
    rec = fit_pose_prior(poses, [1, 2], ShapeFitConfig(eig_floor=1e-6), ["r", "a", "b"], "test")
    save_prior(tmp_path / "pose.npz", rec)
    p = load_pose_prior(tmp_path / "pose.npz", dtype=torch.float64)
    assert p.joints == [1, 2] and p.num_model_joints == 3
    np.testing.assert_allclose(p.means[0, 0].numpy(), mean, atol=0.02)
    np.testing.assert_allclose(p.covariances[0, 0].numpy(), cov, atol=0.01)


def test_official_smal_pose_prior_matches_smalify_masked_energy():
    path = shared_path(*SMAL_POSE)
    from bodymodels.safe_pickle import load_pickle

    raw = load_pickle(path)
    pic, mean = np.asarray(raw["pic"]), np.asarray(raw["mean_pose"])
    rng = np.random.default_rng(4)
    pose = rng.normal(size=(3, 35, 3)) * 0.2
    flat = pose.reshape(3, -1)
    res = (flat - mean) @ pic  # SMALify: |(x - mu)^T pic|^2 with the root columns masked
    smalify = (res[:, 3:] ** 2).sum(1)
    p = load_smal_pose_prior(path, dtype=torch.float64)
    assert p.joints == list(range(1, 35)) and p.dim == 102
    np.testing.assert_allclose(
        p(torch.tensor(pose), energy="mahalanobis").numpy(), smalify, rtol=1e-6
    )
    # the root slot does not influence the default (root-marginalised) prior
    moved = pose.copy()
    moved[:, 0] += 1.0
    torch.testing.assert_close(p(torch.tensor(moved)), p(torch.tensor(pose)))
    full = load_smal_pose_prior(path, include_root=True, dtype=torch.float64)
    np.testing.assert_allclose(
        full(torch.tensor(pose), energy="mahalanobis").numpy(), (res**2).sum(1), rtol=1e-6
    )


# ---------------------------------------------------------------------- joint limits
def test_joint_limit_penalty_closed_form_and_gradcheck():
    lower = np.array([[-0.5, -0.2, 0.0], [0.0, 0.0, 0.0]])
    upper = np.array([[0.5, 0.2, 1.0], [0.0, 0.0, 0.0]])
    active = np.array([[True, True, True], [False, False, False]])
    lim = JointLimitPrior(lower, upper, active, ["a", "b"], dtype=torch.float64)
    pose = torch.tensor([[[0.7, -0.5, 0.4], [3.0, -3.0, 3.0]]], dtype=torch.float64)
    expect = 0.2**2 + 0.3**2  # x over by 0.2, y under by 0.3, z inside; joint b free
    assert lim(pose).item() == pytest.approx(expect, rel=1e-12)
    assert lim(torch.zeros(1, 2, 3, dtype=torch.float64)).item() == 0.0
    assert lim.report(pose) == [
        "a axis x: +0.700 rad outside [-0.50, +0.50]",
        "a axis y: -0.500 rad outside [-0.20, +0.20]",
    ]
    q = (torch.randn(4, 2, 3, dtype=torch.float64) * 0.8).requires_grad_(True)
    assert torch.autograd.gradcheck(lim, (q,))


def test_smpl_knees_and_elbows_bend_one_way():
    lim = smpl_joint_limits(dtype=torch.float64)
    j = {n: i for i, n in enumerate(SMPL_JOINT_NAMES)}

    def energy(joint: str, aa: list[float]) -> float:
        pose = torch.zeros(1, 24, 3, dtype=torch.float64)
        pose[0, j[joint]] = torch.tensor(aa, dtype=torch.float64)
        return lim(pose).item()

    assert energy("left_knee", [1.5, 0, 0]) == 0 and energy("right_knee", [1.5, 0, 0]) == 0
    assert energy("left_knee", [-0.6, 0, 0]) > 0.2 and energy("right_knee", [-0.6, 0, 0]) > 0.2
    assert energy("left_elbow", [0, -1.5, 0]) == 0 and energy("left_elbow", [0, 1.0, 0]) > 0.5
    assert energy("right_elbow", [0, 1.5, 0]) == 0 and energy("right_elbow", [0, -1.0, 0]) > 0.5
    assert energy("pelvis", [3.0, 1.0, -2.0]) == 0  # the global orientation is free
    assert not lim.active[0].any() and lim.active[1:].all()


def test_smpl_table_is_left_right_mirrored():
    for name, rng in SMPL_LIMITS.items():
        if name.startswith("left_"):
            (xl, xh), (yl, yh), (zl, zh) = rng
            assert SMPL_LIMITS["right_" + name[5:]] == ((xl, xh), (-yh, -yl), (-zh, -zl))


def test_smal_limits_cover_the_35_joint_tree_and_map_frames():
    assert set(SMAL_LIMITS_NATIVE) == set(SMAL_JOINT_NAMES[1:])
    native = smal_joint_limits(native_to_model=None, dtype=torch.float64)
    body = smal_joint_limits(dtype=torch.float64)  # model authored in DeMR's body frame
    assert not native.active[0].any() and native.active[1:].all()
    rng = np.random.default_rng(5)
    pose = torch.tensor(rng.normal(size=(6, 35, 3)) * 0.8)
    r = torch.tensor(SMAL_NATIVE_TO_BODY)
    in_body = axis_angle_to_matrix(pose)
    in_body = r @ in_body @ r.T  # same physical pose, body-frame local rotations
    torch.testing.assert_close(body(in_body), native(pose), rtol=1e-7, atol=1e-9)
    assert native(pose).min() > 0  # random poses violate limits; zero pose does not
    assert native(torch.zeros(1, 35, 3, dtype=torch.float64)).item() == 0


def test_joint_limits_for_model_uses_the_frame_rotation(tiny_model):
    class FakeSmal:
        kind = "smal"
        joint_names = list(SMAL_JOINT_NAMES)
        frame_rotation = SMAL_NATIVE_TO_BODY  # an official file kept in SMAL's native frame

    official = joint_limits_for_model(FakeSmal(), dtype=torch.float64, table="smalst")
    torch.testing.assert_close(official.to_table, torch.eye(3, dtype=torch.float64))
    FakeSmal.frame_rotation = None  # a built-in model authored in the body frame
    builtin = joint_limits_for_model(FakeSmal(), dtype=torch.float64, table="smalst")
    torch.testing.assert_close(builtin.to_table, torch.tensor(SMAL_NATIVE_TO_BODY).T)
    with pytest.raises(ValueError, match="no joint-limit table for model kind 'test'"):
        joint_limits_for_model(tiny_model)
    with pytest.raises(ValueError, match="no rest skeleton"):  # anatomical limits measure it
        joint_limits_for_model(FakeSmal(), dtype=torch.float64)


def test_smplify_gmm_pickle_loads_as_max_mixture(tmp_path):
    import pickle

    from priors.io import smplify_gmm_record

    rng = np.random.default_rng(6)
    means = rng.normal(size=(3, 69)) * 0.2
    covs = np.stack([_spd(69, rng) for _ in range(3)])
    weights = np.array([0.5, 0.3, 0.2])
    with open(tmp_path / "gmm_03.pkl", "wb") as fh:
        pickle.dump({"means": means, "covars": covs, "weights": weights}, fh)
    prior = smplify_gmm_record(tmp_path / "gmm_03.pkl").to_pose_prior(torch.float64)
    assert prior.joints == list(range(1, 24)) and prior.model_kind == "smpl"
    pose = torch.tensor(rng.normal(size=(2, 24, 3)) * 0.2)
    x = pose[:, 1:].reshape(2, -1).numpy()
    ref = np.min(
        [
            -np.log(w) - multivariate_normal(m, c).logpdf(x)
            for w, m, c in zip(weights, means, covs, strict=True)
        ],
        axis=0,
    )
    np.testing.assert_allclose(prior(pose).numpy(), ref, rtol=1e-9)


def test_smal_pose_prior_for_model_frames():
    path = shared_path(*SMAL_POSE)
    from priors.io import load_smal_pose_prior_for_model

    class Model:
        kind = "smal"
        name = "smal_like"
        joint_names = list(SMAL_JOINT_NAMES)
        frame_rotation = SMAL_NATIVE_TO_BODY  # official file: local rotations stay native

    native = load_smal_pose_prior(path, dtype=torch.float64)
    official = load_smal_pose_prior_for_model(path, Model(), torch.float64)
    Model.frame_rotation = None  # built-in model authored in DeMR's body frame
    builtin = load_smal_pose_prior_for_model(path, Model(), torch.float64)
    pose = torch.tensor(np.random.default_rng(7).normal(size=(2, 35, 3)) * 0.2)
    torch.testing.assert_close(official(pose), native(pose))
    r = torch.tensor(SMAL_NATIVE_TO_BODY)
    in_body = r @ axis_angle_to_matrix(pose) @ r.T
    torch.testing.assert_close(builtin(in_body), native(pose), rtol=1e-7, atol=1e-7)
    Model.kind = "smpl"
    with pytest.raises(ValueError, match="SMAL-tree model"):
        load_smal_pose_prior_for_model(path, Model())


def test_smpl_limits_allow_anatomical_bending_on_the_builtin_human():
    from bodymodels.model import BodyModel
    from bodymodels.resolve import resolve_model_path

    path = resolve_model_path("builtin_human")
    if not path.is_file():
        pytest.skip(f"built-in human {path} not built yet")
    from bodymodels.data import BodyModelData

    data = BodyModelData.from_npz(path)
    model = BodyModel(data, dtype=torch.float64)
    lim = joint_limits_for_model(model, dtype=torch.float64)
    j = {n: i for i, n in enumerate(data.joint_names)}

    def posed(joint: str, aa: list[float]) -> tuple[np.ndarray, float]:
        pose = torch.zeros(1, 24, 3, dtype=torch.float64)
        pose[0, j[joint]] = torch.tensor(aa, dtype=torch.float64)
        return model(pose=pose).joints[0].numpy(), lim(pose).item()

    rest = model().joints[0].numpy()
    # allowed knee flexion swings the ankle backward (-Z); the opposite bend is penalised
    ankle, e = posed("left_knee", [1.2, 0, 0])
    assert e == 0 and ankle[j["left_ankle"], 2] < rest[j["left_ankle"], 2] - 0.2
    assert posed("left_knee", [-0.8, 0, 0])[1] > 0.4
    # allowed elbow flexion brings the wrists forward (+Z) on both sides
    for side, sign in (("left", -1), ("right", 1)):
        wrist, e = posed(f"{side}_elbow", [0, sign * 1.2, 0])
        assert e == 0 and wrist[j[f"{side}_wrist"], 2] > rest[j[f"{side}_wrist"], 2] + 0.1
        assert posed(f"{side}_elbow", [0, -sign * 1.0, 0])[1] > 0.5
