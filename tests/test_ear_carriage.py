"""The ear-carriage mixture (priors.ear_carriage): census weights, carriages of the generator's
archetypes, energies against an independent reference, gradients, frame independence, and its
use by the fitter (quadrupeds' default, in the silhouette stage; the carriage recorded either
way)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from bodymodels import BodyModel, load_model
from bodymodels.rotations import axis_angle_to_matrix
from fitting import BodyFitter
from fitting.defaults import default_priors
from fitting.report import plausibility_summary
from fitting.synthetic import make_synthetic
from priors.ear_carriage import (
    CARRIAGES,
    FAMILY_CARRIAGE_WEIGHTS,
    STANFORD_DOGS_EAR_CARRIAGE,
    carriage_census,
    ear_carriage_prior_for_model,
)
from tests.official_like import write_official_like

SAMPLES = Path(__file__).resolve().parents[1] / "bodymodels/data/demr_quadruped_family_samples.npz"
FAMILIES = ("cat", "dog", "horse", "cow")


@pytest.fixture(scope="module")
def model():
    return BodyModel(load_model("builtin_quadruped"), torch.float64)


@pytest.fixture(scope="module")
def prior(model):
    return ear_carriage_prior_for_model(model, FAMILIES)


def test_dog_weights_are_the_census_of_the_120_stanford_breeds():
    assert len(STANFORD_DOGS_EAR_CARRIAGE) == 120
    counts = {c.name: 0 for c in CARRIAGES}
    for v in STANFORD_DOGS_EAR_CARRIAGE.values():
        counts[v] += 1
    assert counts == {"erect": 36, "drop": 73, "semi": 11}
    np.testing.assert_allclose(FAMILY_CARRIAGE_WEIGHTS["dog"], [36 / 120, 73 / 120, 11 / 120])
    # a missing carriage keeps the floor weight; unknown names are refused
    w = carriage_census({"a": "drop", "b": "drop"})
    assert min(w) > 0.0 and math.isclose(sum(w), 1.0) and w[1] == max(w)
    with pytest.raises(ValueError, match="unknown ear carriages"):
        carriage_census({"a": "floppy"})
    for fam in FAMILY_CARRIAGE_WEIGHTS.values():
        assert math.isclose(sum(fam), 1.0) and min(fam) > 0


@pytest.mark.parametrize(
    "archetype,carriage",
    [
        ("beagle", "drop"),
        ("dachshund", "drop"),
        ("german_shepherd", "erect"),
        ("chihuahua", "erect"),
        ("cat", "erect"),
        ("horse", "erect"),
        ("cow", "semi"),
        ("greyhound", "semi"),
    ],
)
def test_the_generators_archetypes_carry_their_breeds_ears(model, prior, archetype, carriage):
    z = np.load(SAMPLES)
    rows = np.flatnonzero(z["archetype"] == archetype)
    betas = torch.as_tensor(z["betas"][rows][:, : model.num_betas], dtype=torch.float64)
    eye = torch.eye(3, dtype=torch.float64).expand(len(rows), 2, 3, 3)
    got = prior.classify(betas, eye)
    assert got.count(carriage) >= 0.95 * len(rows)


def _lbs_directions(model, prior, betas, pose):
    """Independent reference: the posed body's ear tips and ear joints (full LBS) in the
    head frame of its posed ear bases and nose."""
    out = model(betas, pose)
    k, joints = out.keypoints("stanford_extra24"), out.joints
    lat = k[:, 14] - k[:, 15]
    lat = lat / lat.norm(dim=-1, keepdim=True)
    fw = k[:, 16] - 0.5 * (k[:, 14] + k[:, 15])
    fw = fw - (fw * lat).sum(-1, keepdim=True) * lat
    fw = fw / fw.norm(dim=-1, keepdim=True)
    up = torch.linalg.cross(fw, lat, dim=-1)
    res = []
    for tip, joint, sign in ((18, prior.ear_joints[0], 1.0), (19, prior.ear_joints[1], -1.0)):
        d = k[:, tip] - joints[:, joint]
        d = d / d.norm(dim=-1, keepdim=True)
        res.append(torch.stack([sign * (d * lat).sum(-1), (d * up).sum(-1), (d * fw).sum(-1)], -1))
    return torch.stack(res, 1)


def _reference_energy(h: np.ndarray, weights) -> float:
    """Twice the two-ear NLL of a vMF mixture above its floor, in numpy."""
    mus = np.array([c.direction for c in CARRIAGES])
    kap = np.array([c.kappa for c in CARRIAGES])

    def density(d):
        return sum(
            w * k / (2 * np.pi * (1 - np.exp(-2 * k))) * np.exp(k * (mu @ d - 1))
            for w, k, mu in zip(weights, kap, mus, strict=True)
        )

    floor = -np.log(max(density(mu) for mu in mus))
    return float(2 * sum(-np.log(density(d)) - floor for d in h))


def test_directions_and_energy_match_an_independent_reference(model, prior):
    g = torch.Generator().manual_seed(0)
    betas = torch.randn(4, model.num_betas, generator=g, dtype=torch.float64) * 0.7
    pose = torch.randn(4, model.num_joints, 3, generator=g, dtype=torch.float64) * 0.3
    ears = axis_angle_to_matrix(pose[:, list(prior.ear_joints)])
    h = prior.directions(betas, ears)
    # the rest-body head frame and the ears' local rotations give the posed body's directions
    torch.testing.assert_close(h, _lbs_directions(model, prior, betas, pose), atol=0.02, rtol=0)
    torch.testing.assert_close(h.norm(dim=-1), torch.ones(4, 2, dtype=torch.float64))
    classes = torch.tensor([0, 1, 3, -1])
    e = prior(betas, ears, classes)
    for i, c in enumerate(classes.tolist()):
        if c >= 0:
            ref = _reference_energy(h[i].numpy(), FAMILY_CARRIAGE_WEIGHTS[FAMILIES[c]])
            assert math.isclose(float(e[i]), ref, rel_tol=1e-9, abs_tol=1e-9)
        else:  # unknown class: the best-fitting family
            refs = [_reference_energy(h[i].numpy(), FAMILY_CARRIAGE_WEIGHTS[f]) for f in FAMILIES]
            assert math.isclose(float(e[i]), min(refs), rel_tol=1e-9, abs_tol=1e-9)
    assert (e >= -1e-9).all()


def test_energy_is_zero_on_a_carriage_and_grows_away_from_it(model, prior):
    """A shape whose ears hang on the drop carriage costs ~0 as a dog; turning them away costs
    more the farther they turn."""
    z = np.load(SAMPLES)
    rows = np.flatnonzero(z["archetype"] == "beagle")[:1]
    betas = torch.as_tensor(z["betas"][rows][:, : model.num_betas], dtype=torch.float64)
    dog = torch.tensor([1])
    costs = []
    for deg in (0.0, 20.0, 40.0, 60.0):
        aa = torch.tensor([0.0, 0.0, math.radians(deg)], dtype=torch.float64)
        rot = axis_angle_to_matrix(torch.stack([aa, -aa]))[None]
        costs.append(float(prior(betas, rot, dog)))
    assert costs[0] < 0.3
    assert costs == sorted(costs) and costs[-1] > costs[0] + 3.0


def test_exact_float64_gradients(model, prior):
    g = torch.Generator().manual_seed(3)
    betas = (torch.randn(2, 6, generator=g, dtype=torch.float64) * 0.5).requires_grad_()
    aa = (torch.randn(2, 2, 3, generator=g, dtype=torch.float64) * 0.4).requires_grad_()
    cls = torch.tensor([1, 0])
    assert torch.autograd.gradcheck(
        lambda b, a: prior(b, axis_angle_to_matrix(a), cls), (betas, aa), eps=1e-6, atol=1e-6
    )


@pytest.mark.parametrize("classes", [None, [1, 0, -1, 3, -1, 2]])
def test_closed_form_gradient_equals_autograd_through_the_directions(model, prior, classes):
    """forward's hand-written value and gradient (_EarEnergy: mixture, head frame, ear
    vectors) equal autograd's through directions() (reference_energy), for every betas
    length, known and unknown classes, and rotations that are not rotations (gradcheck on
    the matrices themselves checks every derivative, not only the tangent ones)."""
    g = torch.Generator().manual_seed(11)
    cls = None if classes is None else torch.tensor(classes)
    rot = axis_angle_to_matrix(torch.randn(6, 2, 3, generator=g, dtype=torch.float64))
    for n_betas in (3, model.num_betas):
        betas = (torch.randn(6, n_betas, generator=g, dtype=torch.float64) * 0.6).requires_grad_()
        r = rot.clone().requires_grad_()
        fast = prior(betas, r, cls)
        slow = prior.reference_energy(betas, r, cls)
        torch.testing.assert_close(fast, slow, rtol=1e-12, atol=1e-12)
        g_fast = torch.autograd.grad(fast.sum(), (betas, r))
        g_slow = torch.autograd.grad(slow.sum(), (betas, r))
        for a, b in zip(g_fast, g_slow, strict=True):
            torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)
    skew = (rot + 0.1 * torch.randn(6, 2, 3, 3, generator=g, dtype=torch.float64))[:2]
    b2 = betas[:2].detach().clone().requires_grad_()
    c2 = None if cls is None else cls[:2]
    assert torch.autograd.gradcheck(
        lambda b, r: prior(b, r, c2), (b2, skew.requires_grad_()), eps=1e-6, atol=1e-6
    )


def test_official_smal_frames_give_the_same_energy(model, prior, tmp_path):
    written = write_official_like("smal", tmp_path / "my_smpl_00781_4_all.pkl")
    off = BodyModel(load_model(str(written.path)), torch.float64)
    p_off = ear_carriage_prior_for_model(off, FAMILIES)
    assert p_off is not None
    f = torch.as_tensor(written.frame, dtype=torch.float64)  # body = F native
    g = torch.Generator().manual_seed(5)
    aa = torch.randn(3, 2, 3, generator=g, dtype=torch.float64) * 0.4
    betas = torch.zeros(3, model.num_betas, dtype=torch.float64)
    r_body = axis_angle_to_matrix(aa)
    r_native = f.T @ r_body @ f
    cls = torch.tensor([1, 1, 0])
    # the official maps' ear-tip and nose vertices are the stand-in's nearest to the built-in
    # keypoints, so the directions agree to their spacing, not exactly
    torch.testing.assert_close(
        p_off.directions(betas, r_native), prior.directions(betas, r_body), atol=0.05, rtol=0
    )
    torch.testing.assert_close(
        p_off(betas, r_native, cls), prior(betas, r_body, cls), atol=0.05, rtol=0.02
    )
    # a native-frame rotation read as if it were a body-frame one would not agree
    assert not torch.allclose(p_off.directions(betas, r_body), prior.directions(betas, r_body),
                              atol=0.1)  # fmt: skip


def test_no_prior_for_a_model_without_ears():
    human = BodyModel(load_model("builtin_human"))
    assert ear_carriage_prior_for_model(human) is None


def _dogs(model, n=2):
    z = np.load(SAMPLES)
    rows = np.flatnonzero(z["archetype"] == "beagle")[:n]
    betas = torch.as_tensor(z["betas"][rows][:, : model.num_betas], dtype=torch.float32)
    syn = make_synthetic(model, "stanford_extra24", n, seed=4, noise_px=1.0, masks=True,
                         betas=betas, yaw=torch.tensor([0.4, -0.7]))  # fmt: skip
    syn.obs.confidence[:, [18, 19]] = 0.0  # ear tips hidden
    syn.obs.class_index = torch.full((n,), FAMILIES.index("dog"))
    return syn


def test_the_fitter_charges_the_carriage_only_where_it_fits_the_silhouette():
    """Quadrupeds charge the carriage mixture by default, in the silhouette stage only: without
    masks a fit is exactly the L2 prior's (the keypoint stages, which choose the posture, are
    unchanged); with masks the ears move and the energy counts it. The energy and the carriage
    are recorded either way; weight 0 turns the prior off."""
    import dataclasses

    from fitting.config import FitConfig
    from tests.conftest import fast_fit_config

    assert FitConfig().quadruped.ear_carriage > 0 and FitConfig().human.ear_carriage == 0
    model = BodyModel(load_model("builtin_quadruped"))
    shape, limits = default_priors(model)
    cfg_off = fast_fit_config(10, 40, silhouette_iterations=15)
    cfg_off.quadruped = dataclasses.replace(cfg_off.quadruped, ear_carriage=0.0)
    off = BodyFitter(model, cfg_off, shape, limits)
    assert off.priors.ear_prior is None
    on = BodyFitter(model, fast_fit_config(10, 40, silhouette_iterations=15), shape, limits)
    assert on.priors.ear_prior is not None
    ears = [j - 1 for j in on.priors.ear_prior.ear_joints]
    assert on.priors.l2_joints is not None and (on.priors.l2_joints[ears] == 0).all()
    assert int((on.priors.l2_joints == 0).sum()) == 2
    assert on.priors.ear_l2_joints is not None
    assert on.priors.ear_l2_joints.nonzero().flatten().tolist() == ears
    syn = _dogs(model)
    unmasked = dataclasses.replace(syn.obs, masks=[None] * syn.obs.batch_size)
    res_off, res_on = off.fit(unmasked), on.fit(unmasked)
    torch.testing.assert_close(res_on.params.pose, res_off.params.pose, rtol=0, atol=0)
    torch.testing.assert_close(res_on.params.betas, res_off.params.betas, rtol=0, atol=0)
    assert [q.ear_carriage for q in res_off.quality] == ["drop", "drop"]  # the shape's own ears
    assert all(math.isnan(q.ear_energy) for q in res_off.quality)
    assert all(math.isfinite(q.ear_energy) and q.ear_energy >= 0 for q in res_on.quality)
    m_off, m_on = off.fit(syn.obs), on.fit(syn.obs)
    ej = list(on.priors.ear_prior.ear_joints)
    moved = (m_on.params.pose[:, ej] - m_off.params.pose[:, ej]).abs().amax()
    assert float(moved) > 1e-4  # the silhouette stage charged the mixture instead of L2
    assert all(math.isfinite(q.ear_energy) for q in m_on.quality)
    summary = plausibility_summary([{"quality": q.__dict__} for q in res_off.quality])
    assert summary["ear_carriage"] == {"drop": 2}


def test_closed_form_priors_refuse_a_second_derivative(model, prior):
    """The closed-form gradients are constants to autograd: asking for a graph through them
    (create_graph=True) raises instead of silently dropping the curvature; the reference
    energies differentiate twice."""
    from fitting.defaults import default_priors
    from priors.gaussian import GaussianBank

    g = torch.Generator().manual_seed(2)
    _, lim = default_priors(model)
    lim = lim.double()
    aa = torch.randn(2, model.num_joints, 3, generator=g, dtype=torch.float64) * 0.8
    rot = axis_angle_to_matrix(aa).requires_grad_(True)
    betas = torch.zeros(2, model.num_betas, dtype=torch.float64, requires_grad=True)
    ears = rot[:, list(prior.ear_joints)]
    bank = GaussianBank(np.zeros((1, 2, 3)), np.stack([np.eye(3)] * 2)[None], dtype=torch.float64)
    x = torch.randn(2, 3, generator=g, dtype=torch.float64, requires_grad=True)
    cases = [
        (lambda: lim.energy_from_matrices(rot), lambda: lim.reference_energy_from_matrices(rot)),
        (lambda: prior(betas, ears), lambda: prior.reference_energy(betas, ears)),
        (lambda: bank.first_class_nll(x), lambda: bank.class_nll(x)[:, 0]),
    ]
    for fast, slow in cases:
        inputs = [t for t in (rot, betas, x) if t.requires_grad]
        with pytest.raises(RuntimeError, match="no second derivative"):
            torch.autograd.grad(fast().sum(), inputs, create_graph=True, allow_unused=True)
        grads = torch.autograd.grad(slow().sum(), inputs, create_graph=True, allow_unused=True)
        assert any(gr is not None and gr.requires_grad for gr in grads)
