"""Estimators of priors.estimate: Ledoit–Wolf, eigenvalue floor, trimming, EM, convergence rate."""

from __future__ import annotations

import numpy as np
import pytest

from priors.estimate import (
    InsufficientSamplesError,
    estimate_gaussian,
    fit_gmm,
    floor_eigenvalues,
    gaussian_logpdf,
    kfold_indices,
    ledoit_wolf,
)


def _random_cov(d: int, rng: np.random.Generator, scale: float = 1.0) -> np.ndarray:
    a = rng.normal(size=(d, d))
    return scale * (a @ a.T / d + 0.2 * np.eye(d))


def _lw_literal(x: np.ndarray) -> tuple[np.ndarray, float]:
    """Ledoit & Wolf (2004), Sec. 3.3, transcribed literally with the norm <A,B> = tr(AB^T)/p."""
    n, p = x.shape
    xc = x - x.mean(0)
    s = sum(np.outer(r, r) for r in xc) / n

    def ip(a, b):
        return np.trace(a @ b.T) / p

    m = ip(s, np.eye(p))
    d2 = ip(s - m * np.eye(p), s - m * np.eye(p))
    b2_bar = sum(ip(np.outer(r, r) - s, np.outer(r, r) - s) for r in xc) / n**2
    b2 = min(b2_bar, d2)
    a2 = d2 - b2
    return b2 / d2 * m * np.eye(p) + a2 / d2 * s, b2 / d2


@pytest.mark.parametrize("n,p", [(5, 3), (12, 8), (40, 4), (3, 10)])
def test_ledoit_wolf_matches_closed_form(n, p):
    rng = np.random.default_rng(n * 100 + p)
    x = rng.multivariate_normal(rng.normal(size=p), _random_cov(p, rng), size=n)
    cov, a = ledoit_wolf(x)
    ref, a_ref = _lw_literal(x)
    assert a == pytest.approx(a_ref, rel=1e-10, abs=1e-12)
    np.testing.assert_allclose(cov, ref, rtol=1e-10, atol=1e-12)
    assert 0.0 <= a <= 1.0


def test_ledoit_wolf_shrinks_more_for_isotropic_truth():
    rng = np.random.default_rng(1)
    iso = rng.normal(size=(50, 10))
    aniso = iso * np.geomspace(0.05, 5.0, 10)
    assert ledoit_wolf(iso)[1] > 0.5
    assert ledoit_wolf(aniso)[1] < 0.1


def test_ledoit_wolf_makes_few_sample_covariance_invertible():
    rng = np.random.default_rng(2)
    x = rng.normal(size=(4, 20))  # sample covariance has rank 3
    cov, a = ledoit_wolf(x)
    assert 0 < a <= 1
    assert np.linalg.eigvalsh(cov)[0] > 0


def test_covariance_error_shrinks_like_inverse_sqrt_n():
    rng = np.random.default_rng(3)
    d = 5
    true_cov = _random_cov(d, rng)
    ns = [100, 400, 1600, 6400]
    errs = []
    for n in ns:
        e = []
        for _ in range(20):
            x = rng.multivariate_normal(np.zeros(d), true_cov, size=n)
            g = estimate_gaussian(x, shrinkage="none", eig_floor=1e-9)
            e.append(np.linalg.norm(g.cov - true_cov) / np.linalg.norm(true_cov))
        errs.append(np.mean(e))
    slope = np.polyfit(np.log(ns), np.log(errs), 1)[0]
    assert -0.62 < slope < -0.38, (errs, slope)
    # quadrupling N halves the error (within sampling noise)
    ratios = np.array(errs[:-1]) / np.array(errs[1:])
    assert np.all((ratios > 1.6) & (ratios < 2.5)), ratios


def test_recovers_known_gaussian_with_ledoit_wolf():
    rng = np.random.default_rng(4)
    d = 6
    mean, cov = rng.normal(size=d), _random_cov(d, rng)
    x = rng.multivariate_normal(mean, cov, size=20000)
    g = estimate_gaussian(x)
    np.testing.assert_allclose(g.mean, mean, atol=0.05)
    assert np.linalg.norm(g.cov - cov) / np.linalg.norm(cov) < 0.03


def test_floor_eigenvalues():
    rng = np.random.default_rng(5)
    v = np.linalg.qr(rng.normal(size=(4, 4)))[0]
    cov = (v * np.array([1e-9, 1e-4, 0.5, 2.0])) @ v.T
    out, raised = floor_eigenvalues(cov, 1e-2)
    assert raised == 2
    np.testing.assert_allclose(np.linalg.eigvalsh(out), [1e-2, 1e-2, 0.5, 2.0], rtol=1e-9)
    same, none = floor_eigenvalues(out, 1e-3)
    assert none == 0
    np.testing.assert_allclose(same, out)


def test_trimming_removes_planted_outliers():
    rng = np.random.default_rng(6)
    x = rng.normal(size=(200, 3))
    x[:6] += 25.0
    g = estimate_gaussian(x, trim_quantile=0.999)
    assert not g.kept[:6].any() and g.kept[6:].all()
    assert np.abs(g.mean).max() < 0.3
    plain = estimate_gaussian(x)
    assert np.abs(plain.mean).max() > 0.5


def test_insufficient_samples_message_names_shrinkage():
    x = np.random.default_rng(7).normal(size=(5, 10))
    with pytest.raises(InsufficientSamplesError, match="shrinkage .* would allow as few as 2"):
        estimate_gaussian(x, shrinkage="none")
    assert estimate_gaussian(x).cov.shape == (10, 10)  # Ledoit-Wolf copes


def test_nan_rows_are_reported():
    x = np.zeros((10, 3))
    x[4, 1] = np.nan
    with pytest.raises(ValueError, match=r"NaN.*\[4\]"):
        estimate_gaussian(x)


def test_gaussian_logpdf_matches_scipy():
    from scipy.stats import multivariate_normal

    rng = np.random.default_rng(8)
    mean, cov = rng.normal(size=4), _random_cov(4, rng)
    x = rng.normal(size=(7, 4))
    np.testing.assert_allclose(
        gaussian_logpdf(x, mean, cov), multivariate_normal(mean, cov).logpdf(x), rtol=1e-10
    )


def test_gmm_recovers_two_components():
    rng = np.random.default_rng(9)
    a = rng.multivariate_normal([-4, 0], [[1, 0.3], [0.3, 0.5]], size=600)
    b = rng.multivariate_normal([4, 2], [[0.4, 0], [0, 1.5]], size=300)
    g = fit_gmm(np.concatenate([a, b]), 2, seed=0)
    order = np.argsort(g.means[:, 0])
    np.testing.assert_allclose(g.means[order], [[-4, 0], [4, 2]], atol=0.15)
    np.testing.assert_allclose(g.weights[order], [2 / 3, 1 / 3], atol=0.03)
    np.testing.assert_allclose(g.covs[order[1]], [[0.4, 0], [0, 1.5]], atol=0.2)
    assert g.converged


def test_kfold_indices_partition():
    folds = kfold_indices(23, 5, seed=1)
    tests = np.concatenate([t for _, t in folds])
    assert sorted(tests.tolist()) == list(range(23))
    for train, test in folds:
        assert not set(train) & set(test) and len(train) + len(test) == 23
