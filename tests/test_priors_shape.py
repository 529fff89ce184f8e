"""ClassShapePrior: closed-form energies, gradients, selection, truncation, files, official SMAL."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.stats import multivariate_normal

from priors.io import (
    PriorFileError,
    PriorRecord,
    default_shape_prior,
    load_prior_record,
    load_shape_prior,
    load_smal_shape_prior,
    save_prior,
    shape_record_from_prior,
    shipped_priors,
)
from priors.shape import (
    ClassShapePrior,
    PriorModelMismatchError,
    canonical_class_name,
    model_fingerprint,
)
from tests.conftest import shared_path

SMAL_DATA = ("smal_reference", "my_smpl_data_00781_4_all.pkl")


def _spd(d: int, rng: np.random.Generator) -> np.ndarray:
    a = rng.normal(size=(d, d))
    return a @ a.T / d + 0.3 * np.eye(d)


def _prior(c: int = 3, s: int = 5, seed: int = 0, dtype=torch.float64) -> ClassShapePrior:
    rng = np.random.default_rng(seed)
    means = rng.normal(size=(c, s))
    covs = np.stack([_spd(s, rng) for _ in range(c)])
    return ClassShapePrior(["cats", "Dog", "horse"][:c], means, covs, model_name="m", dtype=dtype)


def test_class_names_are_canonical():
    assert [canonical_class_name(n) for n in ["cats", "Dogs", "horses", "cows", "hippos"]] == [
        "cat", "dog", "horse", "cow", "hippo",
    ]  # fmt: skip
    p = _prior()
    assert p.class_names == ["cat", "dog", "horse"]
    assert p.class_index("Horses") == 2
    with pytest.raises(KeyError, match="unknown class 'zebra'.*cat"):
        p.class_index("zebra")


def test_mahalanobis_and_nll_match_closed_form():
    p = _prior()
    rng = np.random.default_rng(1)
    betas = rng.normal(size=(6, 5))
    labels = np.array([0, 1, 2, 2, 1, 0])
    d2 = p.mahalanobis(torch.tensor(betas), torch.tensor(labels)).numpy()
    nll = p.nll(torch.tensor(betas), torch.tensor(labels)).numpy()
    for i, c in enumerate(labels):
        mu, cov = p.class_gaussian(int(c))
        diff = betas[i] - mu
        assert d2[i] == pytest.approx(diff @ np.linalg.inv(cov) @ diff, rel=1e-10)
        assert nll[i] == pytest.approx(-multivariate_normal(mu, cov).logpdf(betas[i]), rel=1e-10)


def test_selection_by_name_index_and_batch_string():
    p = _prior()
    b = torch.randn(4, 5, dtype=torch.float64)
    by_idx = p(b, torch.tensor([1, 1, 1, 1]))
    torch.testing.assert_close(p(b, "dogs"), by_idx)
    torch.testing.assert_close(p(b, ["dog", "Dog", 1, "dogs"]), by_idx)
    torch.testing.assert_close(p(b, 1), by_idx)
    with pytest.raises(ValueError, match="exactly one"):
        p(b)
    with pytest.raises(ValueError, match="3 class labels for a batch of 4"):
        p(b, [0, 1, 2])


def test_soft_selection_equals_hard_for_one_hot():
    p = _prior()
    b = torch.randn(5, 5, dtype=torch.float64)
    labels = torch.tensor([2, 0, 1, 2, 0])
    one_hot = torch.nn.functional.one_hot(labels, 3).double()
    for energy in ("mahalanobis", "nll"):
        torch.testing.assert_close(p(b, probs=one_hot, energy=energy), p(b, labels, energy=energy))
    # and it is the probability-weighted mean otherwise
    probs = torch.softmax(torch.randn(5, 3, dtype=torch.float64), -1)
    expect = (probs * p.energy_all(b)).sum(-1)
    torch.testing.assert_close(p(b, probs=probs), expect)
    with pytest.raises(ValueError, match=r"probs must be \(B,C\)"):
        p(b, probs=probs[:, :2])


def test_gradcheck_hard_soft_and_mixture():
    p = _prior()
    b = torch.randn(3, 5, dtype=torch.float64, requires_grad=True)
    labels = torch.tensor([0, 2, 1])
    assert torch.autograd.gradcheck(lambda x: p(x, labels), (b,))
    assert torch.autograd.gradcheck(lambda x: p(x, labels, energy="nll"), (b,))
    probs = torch.softmax(torch.randn(3, 3, dtype=torch.float64), -1).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x, q: p(x, probs=q), (b, probs))
    rng = np.random.default_rng(3)
    covs = np.stack([[_spd(5, rng) for _ in range(2)]] * 2)
    mix = ClassShapePrior(
        ["a", "b"], rng.normal(size=(2, 2, 5)) * 3, covs,
        weights=np.array([[0.3, 0.7], [0.5, 0.5]]), dtype=torch.float64,
    )  # fmt: skip
    assert torch.autograd.gradcheck(lambda x: mix(x, torch.tensor([0, 1, 1]), energy="nll"), (b,))
    expect = (mix.weights[..., None] * mix.means).sum(1)
    torch.testing.assert_close(mix.class_means(), expect)
    torch.testing.assert_close(p.class_means(), p.means[:, 0])


def test_mixture_energy_is_min_over_component_nll_with_weights():
    covs = np.stack([[np.eye(2) * 0.01, np.eye(2) * 4.0]])
    means = np.array([[[0.0, 0.0], [1.0, 0.0]]])
    mix = ClassShapePrior(["a"], means, covs, weights=np.array([[0.5, 0.5]]), dtype=torch.float64)
    x = torch.tensor([[0.6, 0.0]], dtype=torch.float64)  # nearer to the broad component's mean
    nll = [
        -np.log(0.5) - multivariate_normal(means[0, k], covs[0, k]).logpdf(x[0].numpy())
        for k in range(2)
    ]
    assert mix.nll(x, "a").item() == pytest.approx(min(nll), rel=1e-10)
    assert np.argmin(nll) == 1  # the likelihood picks the broad one despite the narrow one's peak
    exact = -np.log(sum(np.exp(-v) for v in nll))
    assert -mix.class_log_likelihood(x)[0, 0].item() == pytest.approx(exact, rel=1e-10)


def test_truncation_is_the_marginal_gaussian():
    p = _prior()
    t = p.truncated(2)
    x = np.random.default_rng(5).normal(size=(4, 2))
    for c in range(3):
        mu, cov = p.class_gaussian(c)
        ref = -multivariate_normal(mu[:2], cov[:2, :2]).logpdf(x)
        np.testing.assert_allclose(t.nll(torch.tensor(x), c).numpy(), ref, rtol=1e-10)
    with pytest.raises(ValueError, match=r"truncated\(2\)"):
        p(torch.zeros(1, 2, dtype=torch.float64), 0)


def test_for_model_checks_identity_and_size():
    p = _prior()
    assert p.for_model("m", 3).num_betas == 3
    with pytest.raises(PriorModelMismatchError, match="built for model 'm', not 'other'"):
        p.for_model("other", 3)
    with pytest.raises(PriorModelMismatchError, match="covers 5 shape components but 7"):
        p.for_model("m", 7)


def test_file_roundtrip_and_errors(tmp_path):
    p = _prior()
    rec = shape_record_from_prior(p, licence="test")
    save_prior(tmp_path / "p.npz", rec)
    q = load_shape_prior(tmp_path / "p.npz", model_name="m", dtype=torch.float64)
    b = torch.randn(3, 5, dtype=torch.float64)
    torch.testing.assert_close(q(b, [0, 1, 2]), p(b, [0, 1, 2]))
    assert q.class_names == p.class_names and q.model_name == "m"
    with np.load(tmp_path / "p.npz", allow_pickle=False) as z:
        assert int(z["format_version"]) == 1 and str(z["licence"]) == "test"
    with pytest.raises(PriorModelMismatchError, match="not 'other'"):
        load_shape_prior(tmp_path / "p.npz", model_name="other")
    arrays = dict(np.load(tmp_path / "p.npz", allow_pickle=False))
    np.savez(tmp_path / "v2.npz", **(arrays | {"format_version": np.array(2)}))
    with pytest.raises(PriorFileError, match="format_version 2"):
        load_prior_record(tmp_path / "v2.npz")
    np.savez(tmp_path / "nokey.npz", **{k: v for k, v in arrays.items() if k != "covs"})
    with pytest.raises(PriorFileError, match="missing key 'covs'"):
        load_prior_record(tmp_path / "nokey.npz")
    bad = arrays | {"means": np.full_like(arrays["means"], np.nan)}
    np.savez(tmp_path / "nan.npz", **bad)
    with pytest.raises(PriorFileError, match="NaN"):
        load_prior_record(tmp_path / "nan.npz")


def test_non_positive_definite_covariance_is_refused():
    with pytest.raises(ValueError, match="not positive definite"):
        ClassShapePrior(["a"], np.zeros((1, 2)), np.array([[[1.0, 0], [0, 0]]]))
    with pytest.raises(PriorFileError, match="covs .* do not match"):
        PriorRecord("shape", np.zeros((1, 1, 2)), np.zeros((1, 1, 3, 3)), np.ones((1, 1)),
                    ["a"], ["b0", "b1"])  # fmt: skip


def test_fingerprint_refuses_a_regenerated_shape_space(tiny_model):
    from tests.conftest import make_tiny_model

    fp = model_fingerprint(tiny_model)
    assert fp == model_fingerprint(make_tiny_model()) and len(fp) == 16
    other = make_tiny_model(seed=1)
    other.name = tiny_model.name  # same name, new shape space
    assert model_fingerprint(other) != fp
    p = ClassShapePrior(["a"], np.zeros((1, 3)), np.eye(3)[None], model_name="tiny",
                        model_fingerprint=fp)  # fmt: skip
    assert p.for_body_model(tiny_model).num_betas == 3
    assert p.for_body_model(tiny_model, 2).num_betas == 2
    with pytest.raises(PriorModelMismatchError, match="regenerated; rebuild the prior"):
        p.for_body_model(other)


def test_default_shape_prior_lookup():
    shipped = shipped_priors("shape")
    for name in shipped:
        prior = default_shape_prior(name)
        assert prior.model_name == name and prior.num_classes >= 1
    with pytest.raises(FileNotFoundError, match="no shipped shape prior for model 'nope'"):
        default_shape_prior("nope")


def test_shipped_quadruped_prior_matches_the_builtin_model():
    from bodymodels.data import BodyModelData
    from bodymodels.resolve import resolve_model_path

    path = resolve_model_path("builtin_quadruped")
    if not path.is_file():
        pytest.skip(f"built-in quadruped {path} not built yet")
    data = BodyModelData.from_npz(path)
    prior = default_shape_prior(data.name)
    # fails when the model was regenerated without rerunning scripts/build_priors.py quadruped
    p = prior.for_body_model(data)
    assert p.class_names == [canonical_class_name(n) for n in data.family_names]
    assert p.num_betas == data.num_betas
    # one component per breed archetype of the generated samples, weighted by their counts
    samples = (
        Path(__file__).resolve().parents[1] / "bodymodels/data/demr_quadruped_family_samples.npz"
    )
    with np.load(samples) as z:
        fam, arch, names = z["family"], z["archetype"].astype(str), list(z["family_names"])
    for c, name in enumerate(names):
        groups, counts = np.unique(arch[fam == c], return_counts=True)
        w = p.weights[p.class_index(str(name))].numpy()
        np.testing.assert_allclose(w[: len(groups)], counts / counts.sum(), rtol=1e-6)
        assert np.all(w[len(groups) :] == 0)


def test_official_smal_family_prior():
    path = shared_path(*SMAL_DATA)
    prior = load_smal_shape_prior(path, dtype=torch.float64)
    assert prior.class_names == ["cat", "dog", "horse", "cow", "hippo"]
    assert prior.num_betas == 41
    from bodymodels.safe_pickle import load_pickle

    means = torch.as_tensor(load_pickle(path)["cluster_means"], dtype=torch.float64)
    for s in (41, 20):
        p = prior.truncated(s) if s < 41 else prior
        dog_on_dog = p.mahalanobis(means[1:2, :s], "dog").item()
        horse_on_dog = p.mahalanobis(means[2:3, :s], "dogs").item()
        assert dog_on_dog < 1e-6 < horse_on_dog
        assert p.nll(means[1:2, :s], "dog").item() < p.nll(means[2:3, :s], "dog").item()
        # every family's own mean is its most likely under the 5 family priors
        e = p.energy_all(means[:, :s], energy="nll")
        assert torch.equal(e.argmin(1), torch.arange(5))


def test_principal_axes_span_the_class_covariance():
    """Single Gaussians: the full set of scaled axes rebuilds the covariance, largest first.
    Mixtures: the axes are those of the moment-matched Gaussian (checked against samples)."""
    p = _prior(c=2, s=4, seed=3)
    axes = p.principal_axes(4).numpy()  # (C,4,S)
    for c in range(2):
        _, cov = p.class_gaussian(c)
        np.testing.assert_allclose(axes[c].T @ axes[c], cov, atol=1e-10)
        norms = (axes[c] ** 2).sum(-1)
        np.testing.assert_allclose(norms, np.linalg.eigvalsh(cov)[::-1], rtol=1e-10)
    assert p.principal_axes(2).shape == (2, 2, 4)
    rng = np.random.default_rng(4)
    means = np.array([[[0.0, 0.0], [3.0, 1.0]]])
    covs = np.array([[np.diag([0.5, 0.2]), np.diag([0.1, 0.4])]])
    weights = np.array([[0.3, 0.7]])
    mix = ClassShapePrior(["dog"], means, covs, weights=weights, dtype=torch.float64)
    comp = rng.random(400_000) < 0.7
    x = np.where(
        comp[:, None],
        rng.multivariate_normal(means[0, 1], covs[0, 1], comp.size),
        rng.multivariate_normal(means[0, 0], covs[0, 0], comp.size),
    )
    a = mix.principal_axes(2).numpy()[0]
    np.testing.assert_allclose(a.T @ a, np.cov(x.T), atol=0.02)


def test_sample_draws_from_the_class_mixture():
    """Mixture classes: components by weight, then their Gaussians (moments checked); a
    single-Gaussian class gives exactly numpy's multivariate_normal draws."""
    means = np.array([[[0.0, 0.0], [4.0, -2.0]], [[1.0, 1.0], [0.0, 0.0]]])
    covs = np.array([[np.diag([0.5, 0.2]), np.diag([0.1, 0.3])], [np.eye(2), np.eye(2)]])
    weights = np.array([[0.25, 0.75], [1.0, 0.0]])
    p = ClassShapePrior(["dog", "cat"], means, covs, weights=weights, dtype=torch.float64)
    x = p.sample("dog", 200_000, np.random.default_rng(0))
    mean = 0.25 * means[0, 0] + 0.75 * means[0, 1]
    np.testing.assert_allclose(x.mean(0), mean, atol=0.02)
    a = p.principal_axes(2).numpy()[0]
    np.testing.assert_allclose(np.cov(x.T), a.T @ a, atol=0.03)
    y = p.sample("cat", 5, np.random.default_rng(1))
    np.testing.assert_array_equal(
        y, np.random.default_rng(1).multivariate_normal(means[1, 0], covs[1, 0], 5)
    )


def test_hard_selection_scores_only_the_own_class_identically():
    """forward(classes=...) computes the selected class alone; it must equal the full
    per-class table at that class, for mixtures too (values and gradients)."""
    rng = np.random.default_rng(5)
    c, k, s = 3, 4, 5
    means = rng.normal(size=(c, k, s)) * 2
    covs = np.stack([np.stack([_spd(s, rng) for _ in range(k)]) for _ in range(c)])
    weights = rng.uniform(0.1, 1.0, size=(c, k))
    weights[2, 2:] = 0  # a padded class
    p = ClassShapePrior(["cat", "dog", "horse"], means, covs, weights=weights, dtype=torch.float64)
    x = torch.tensor(rng.normal(size=(7, s)) * 2, requires_grad=True)
    idx = torch.tensor([0, 1, 2, 2, 1, 0, 2])
    fast = p(x, classes=idx)
    (g_fast,) = torch.autograd.grad(fast.sum(), x)
    full = p.energy_all(x).gather(1, idx[:, None])[:, 0]
    (g_full,) = torch.autograd.grad(full.sum(), x)
    torch.testing.assert_close(fast, full)
    torch.testing.assert_close(g_fast, g_full)


def test_moment_mahalanobis_is_chi_square_for_class_draws():
    """Single Gaussians: equal to the prior's Mahalanobis energy. Mixtures: the moment-matched
    Gaussian's distance, whose mean over the class's draws is S (as chi-square(S)'s), and which
    stays small between components, where the nearest-component energy is large."""
    p = _prior(c=2, s=4, seed=7)
    b = torch.randn(6, 4, dtype=torch.float64)
    cls = torch.tensor([0, 1, 0, 1, 1, 0])
    torch.testing.assert_close(p.moment_mahalanobis(b, cls), p.mahalanobis(b, cls))
    s = 3
    means = np.array([[[0.0, 0.0, 0.0], [5.0, -3.0, 1.0]]])
    covs = np.array([[np.diag([0.5, 0.2, 1.0]), np.diag([0.1, 0.4, 0.3])]])
    mix = ClassShapePrior(["dog"], means, covs, weights=np.array([[0.4, 0.6]]))
    x = torch.as_tensor(mix.sample("dog", 100_000, np.random.default_rng(2)))
    d = mix.moment_mahalanobis(x, "dog")
    assert abs(d.mean().item() - s) < 0.03 * s
    # a point between the two components is far from both, but inside the class as a whole
    mid = torch.tensor([[2.5, -1.5, 0.5]], dtype=torch.float64)
    assert mix.mahalanobis(mid, "dog").item() > 15 > mix.moment_mahalanobis(mid, "dog").item()


def test_hard_selection_closed_form_equals_autograd_of_every_class_energy():
    """The hard-class Mahalanobis energy (GaussianBank.selected_mahalanobis, a hand-written
    gradient) equals class_mahalanobis' value and autograd gradient for one Gaussian and for
    a mixture with a padding component, in float64 and float32; a second derivative raises."""
    rng = np.random.default_rng(7)
    covs = np.stack([[_spd(5, rng) for _ in range(3)] for _ in range(2)])
    mix = ClassShapePrior(
        ["a", "b"], rng.normal(size=(2, 3, 5)), covs,
        weights=np.array([[0.3, 0.0, 0.7], [0.2, 0.3, 0.5]]), dtype=torch.float64,
    )  # fmt: skip
    for p in (_prior(), mix):
        x = torch.tensor(rng.normal(size=(6, 5)), requires_grad=True)
        labels = torch.tensor([0, 1, 1, 0, 1, 0])
        fast = p(x, labels)
        slow = p.class_mahalanobis(x).gather(1, labels[:, None])[:, 0]
        torch.testing.assert_close(fast, slow, rtol=1e-12, atol=1e-12)
        (gf,) = torch.autograd.grad(fast.sum(), x)
        (gs,) = torch.autograd.grad(slow.sum(), x)
        torch.testing.assert_close(gf, gs, rtol=1e-10, atol=1e-10)
        assert torch.autograd.gradcheck(lambda b, lab=labels, pr=p: pr(b, lab), (x,))
        p32 = copy.deepcopy(p).to(dtype=torch.float32)
        torch.testing.assert_close(
            p32(x.detach().float(), labels), fast.detach().float(), rtol=1e-5, atol=1e-4
        )
        with pytest.raises(RuntimeError, match="class_mahalanobis"):
            torch.autograd.grad(p(x, labels).sum(), x, create_graph=True)
