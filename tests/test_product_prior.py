"""ProductPosePrior: independent mixtures scored factor by factor equal their explicit product."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from priors.pose import PosePrior, ProductPosePrior, combine_pose_priors

NJ = 6  # a toy model's joints


def _random_mixture(joints, k, seed):
    rng = np.random.default_rng(seed)
    d = 3 * len(joints)
    means = rng.normal(0.0, 0.4, (k, d))
    a = rng.normal(0.0, 0.3, (k, d, d))
    covs = a @ a.transpose(0, 2, 1) + 0.05 * np.eye(d)
    w = rng.uniform(0.2, 1.0, k)
    return PosePrior(joints, means, covs, w / w.sum(), NJ, dtype=torch.float64)


def _explicit_product(a: PosePrior, b: PosePrior) -> PosePrior:
    """The slow reference: every pair of components, block-diagonal covariances, weights
    multiplied."""
    ma, ca, wa = a._np_means[0], a._np_covs[0], a._np_weights[0]
    mb, cb, wb = b._np_means[0], b._np_covs[0], b._np_weights[0]
    da, db = ma.shape[1], mb.shape[1]
    means, covs, weights = [], [], []
    for i in range(len(wa)):
        for k in range(len(wb)):
            means.append(np.concatenate([ma[i], mb[k]]))
            c = np.zeros((da + db, da + db))
            c[:da, :da], c[da:, da:] = ca[i], cb[k]
            covs.append(c)
            weights.append(wa[i] * wb[k])
    return PosePrior(a.joints + b.joints, np.stack(means), np.stack(covs), np.array(weights),
                     NJ, dtype=torch.float64)  # fmt: skip


@pytest.fixture(scope="module")
def factors():
    return _random_mixture([1, 2], 3, 0), _random_mixture([4, 5], 4, 1)


def test_product_energies_equal_the_explicit_product_mixture(factors):
    a, b = factors
    prod, ref = ProductPosePrior([a, b]), _explicit_product(a, b)
    assert prod.joints == ref.joints and prod.num_components == ref.num_components == 12
    pose = torch.randn(7, NJ, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(2))
    for energy in ("nll", "mahalanobis"):
        torch.testing.assert_close(prod(pose, energy=energy), ref(pose, energy=energy))
    torch.testing.assert_close(prod.log_likelihood(pose), ref.log_likelihood(pose))
    assert prod.nll_floor() == pytest.approx(ref.nll_floor())
    torch.testing.assert_close(prod.select(pose), ref.select(pose))
    # gradients: equal to the reference's, and exact (float64 gradcheck)
    x = pose.clone().requires_grad_(True)
    (g,) = torch.autograd.grad(prod(x).sum(), x)
    (g_ref,) = torch.autograd.grad(ref(x).sum(), x)
    torch.testing.assert_close(g, g_ref)
    small = pose[:2].clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda p: prod(p), (small,))


def test_combine_marginalises_the_base_and_products_the_part(factors):
    a, b = factors
    base = _random_mixture([1, 2, 4, 5], 2, 3)
    comb = combine_pose_priors(base, b)
    assert isinstance(comb, ProductPosePrior) and comb.joints == [1, 2, 4, 5]
    ref = _explicit_product(base.marginal([1, 2]), b)
    pose = torch.randn(5, NJ, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(4))
    torch.testing.assert_close(comb(pose), ref(pose))
    # a part over every joint of the base replaces it
    assert combine_pose_priors(a, _random_mixture([1, 2], 2, 5)).num_components == 2
    # combining onto a product flattens: the tail of a product can be replaced again
    again = combine_pose_priors(comb, _random_mixture([5], 2, 6))
    assert isinstance(again, ProductPosePrior) and len(again.factors) == 3
    assert sorted(again.joints) == [1, 2, 4, 5]


def test_marginal_rotation_dtype_and_errors(factors):
    a, b = factors
    prod = ProductPosePrior([a, b])
    one = prod.marginal([4])
    assert isinstance(one, PosePrior) and one.joints == [4]
    torch.testing.assert_close(one.means, b.marginal([4]).means)
    both = prod.marginal([2, 5])
    assert isinstance(both, ProductPosePrior) and both.joints == [2, 5]
    with pytest.raises(KeyError):
        prod.marginal([3])
    # a rotated frame: the energy of rotated poses is unchanged (axis-angle r -> R r)
    theta = 0.7
    r = np.array([[np.cos(theta), -np.sin(theta), 0], [np.sin(theta), np.cos(theta), 0],
                  [0, 0, 1.0]])  # fmt: skip
    rot = prod.rotated(r)
    pose = torch.randn(4, NJ, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(7))
    torch.testing.assert_close(rot(pose @ torch.as_tensor(r).T), prod(pose))
    f32 = copy.deepcopy(prod).to(dtype=torch.float32)  # (to() works in place)
    assert f32.dtype == torch.float32 and f32(pose.float()).dtype == torch.float32
    with pytest.raises(ValueError, match="overlap"):
        ProductPosePrior([a, _random_mixture([2, 3], 2, 8)])
    other = PosePrior([1], np.zeros((1, 3)), np.eye(3)[None], None, NJ + 1)
    with pytest.raises(ValueError, match="joints cannot be combined"):
        ProductPosePrior([a, other])


def test_product_nll_closed_form_equals_factor_by_factor_autograd(factors):
    """ProductPosePrior's NLL (one hand-written node for all factors) equals the
    sum of its factors' energies bit for bit, values and gradients, matches the autograd
    reference (reference_nll), and refuses second derivatives."""
    a, b = factors
    prod = ProductPosePrior([a, b])
    x = torch.randn(5, NJ, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(9))
    x.requires_grad_(True)
    fast = prod(x)
    by_factor = sum(f(x) for f in prod.factors)
    assert torch.equal(fast, by_factor)
    w = torch.linspace(0.5, 2.0, 5, dtype=torch.float64)
    (g_fast,) = torch.autograd.grad((w * fast).sum(), x)
    (g_fac,) = torch.autograd.grad((w * by_factor).sum(), x)
    assert torch.equal(g_fast, g_fac)
    ref = prod.reference_nll(x)
    torch.testing.assert_close(fast, ref, rtol=1e-12, atol=1e-12)
    (g_ref,) = torch.autograd.grad((w * ref).sum(), x)
    torch.testing.assert_close(g_fast, g_ref, rtol=1e-10, atol=1e-10)
    assert (g_fast[:, [0, 3]] == 0).all()  # joints no factor covers
    with pytest.raises(RuntimeError, match="reference_nll"):
        torch.autograd.grad(prod(x).sum(), x, create_graph=True)
    flat = x.detach().reshape(5, -1)  # (B,3J) and matrices take the same path
    torch.testing.assert_close(prod(flat), fast.detach())
