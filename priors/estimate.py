"""Robust Gaussian and Gaussian-mixture estimation in numpy (no scikit-learn).

Everything here works on a sample matrix ``x`` of shape (N,D) (one row per sample) and returns
float64 arrays. The estimators:

- :func:`ledoit_wolf`: the Ledoit–Wolf (2004) shrinkage covariance towards ``mu·I``
  (``mu = trace(S)/D``) with the closed-form optimal shrinkage intensity, computed from the
  maximum-likelihood sample covariance ``S = Xc^T Xc / N``;
- :func:`floor_eigenvalues`: clip the spectrum of a symmetric matrix from below, so a class with
  few samples still gives a well-conditioned (invertible) covariance;
- :func:`estimate_gaussian`: mean + covariance with a choice of shrinkage, the eigenvalue floor
  and optional iterative Mahalanobis trimming of outliers;
- :func:`fit_gmm`: EM for a full-covariance Gaussian mixture (k-means++ initialisation,
  covariance floor on every M-step);
- :func:`gaussian_logpdf` / :func:`gmm_logpdf`: per-sample log densities (nats);
- :func:`kfold_indices`: deterministic folds for held-out evaluation.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
from scipy.special import logsumexp
from scipy.stats import chi2

__all__ = [
    "InsufficientSamplesError",
    "ledoit_wolf",
    "floor_eigenvalues",
    "condition_number",
    "min_samples_required",
    "GaussianEstimate",
    "estimate_gaussian",
    "GMMEstimate",
    "fit_gmm",
    "gaussian_logpdf",
    "gmm_logpdf",
    "kfold_indices",
]

log = logging.getLogger(__name__)

SHRINKAGE_MODES = ("ledoit_wolf", "fixed", "none")


class InsufficientSamplesError(ValueError):
    """Too few samples for the requested covariance estimate; the message says what would work."""


def _check_samples(x: np.ndarray, what: str = "samples") -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2:
        raise ValueError(f"{what} must be a (N,D) matrix, got shape {x.shape}")
    if not np.all(np.isfinite(x)):
        bad = np.unique(np.nonzero(~np.isfinite(x))[0])
        raise ValueError(
            f"{what} contain NaN or inf in {len(bad)} row(s) (first rows: {bad[:5].tolist()}); "
            "remove or repair them before estimating a prior"
        )
    return x


def ledoit_wolf(x: np.ndarray) -> tuple[np.ndarray, float]:
    """Ledoit–Wolf shrinkage covariance.

    ``Sigma = (1 - a) S + a mu I`` with ``S`` the maximum-likelihood covariance of the centred
    samples, ``mu = tr(S)/D`` and the estimated optimal intensity
    ``a = min(b2, d2) / d2``, where ``d2 = ||S - mu I||_F^2 / D`` and
    ``b2 = sum_k ||x_k x_k^T - S||_F^2 / (N^2 D)`` (Ledoit & Wolf 2004, Lemma 3.2–3.4).

    Args:
        x: (N,D) samples, N >= 2.

    Returns:
        (cov (D,D), shrinkage intensity in [0,1]).
    """
    x = _check_samples(x)
    n, d = x.shape
    if n < 2:
        raise InsufficientSamplesError(f"Ledoit–Wolf needs at least 2 samples, got {n}")
    xc = x - x.mean(0)
    s = xc.T @ xc / n
    mu = np.trace(s) / d
    d2 = np.sum((s - mu * np.eye(d)) ** 2) / d
    # sum_k ||x_k x_k^T - S||_F^2 = sum_k |x_k|^4 - N ||S||_F^2   (since mean_k x_k x_k^T = S)
    sq = np.sum(xc * xc, axis=1)
    b2_bar = (np.sum(sq**2) - n * np.sum(s * s)) / (n * n * d)
    b2 = min(max(b2_bar, 0.0), d2)
    a = 0.0 if d2 <= 0 else b2 / d2
    return (1 - a) * s + a * mu * np.eye(d), float(a)


def floor_eigenvalues(cov: np.ndarray, floor: float) -> tuple[np.ndarray, int]:
    """Symmetrise ``cov`` and raise every eigenvalue below ``floor`` to ``floor``.

    Args:
        cov: (D,D) symmetric matrix.
        floor: minimum eigenvalue (> 0), in the units of the variables squared.

    Returns:
        (floored covariance (D,D), number of eigenvalues that were raised).
    """
    if not floor > 0:
        raise ValueError(f"eigenvalue floor must be > 0, got {floor}")
    cov = 0.5 * (cov + cov.T)
    w, v = np.linalg.eigh(cov)
    raised = int(np.sum(w < floor))
    if raised == 0:
        return cov, 0
    w = np.maximum(w, floor)
    out = (v * w) @ v.T
    return 0.5 * (out + out.T), raised


def condition_number(cov: np.ndarray) -> float:
    """Ratio of the largest to the smallest eigenvalue of a symmetric matrix (inf if singular)."""
    w = np.linalg.eigvalsh(0.5 * (cov + cov.T))
    return float(w[-1] / w[0]) if w[0] > 0 else math.inf


def min_samples_required(dim: int, shrinkage: str) -> int:
    """Fewest samples that give a usable covariance over ``dim`` components.

    Without shrinkage the sample covariance is singular below ``dim + 1`` samples; with
    shrinkage (Ledoit–Wolf or fixed) two samples suffice (the estimate is then mostly the
    shrinkage target, i.e. an isotropic Gaussian with the sample's average variance).
    """
    return dim + 1 if shrinkage == "none" else 2


@dataclass
class GaussianEstimate:
    """A fitted Gaussian.

    Attributes:
        mean: (D,) mean.
        cov: (D,D) covariance after shrinkage and the eigenvalue floor.
        shrinkage: the shrinkage intensity used (0 when none).
        n_used: samples kept after trimming.
        n_total: samples given.
        kept: (N,) bool mask of the samples kept.
        floored: eigenvalues raised by the floor.
    """

    mean: np.ndarray
    cov: np.ndarray
    shrinkage: float
    n_used: int
    n_total: int
    kept: np.ndarray
    floored: int


def _cov(x: np.ndarray, shrinkage: str, fixed: float) -> tuple[np.ndarray, float]:
    n, d = x.shape
    if shrinkage == "ledoit_wolf":
        return ledoit_wolf(x)
    xc = x - x.mean(0)
    if shrinkage == "none":
        return xc.T @ xc / max(n - 1, 1), 0.0
    if shrinkage == "fixed":
        if not 0 <= fixed <= 1:
            raise ValueError(f"fixed shrinkage must be in [0,1], got {fixed}")
        s = xc.T @ xc / n
        return (1 - fixed) * s + fixed * np.trace(s) / d * np.eye(d), float(fixed)
    raise ValueError(f"unknown shrinkage {shrinkage!r}; choose one of {SHRINKAGE_MODES}")


def estimate_gaussian(
    x: np.ndarray,
    shrinkage: str = "ledoit_wolf",
    fixed_shrinkage: float = 0.1,
    eig_floor: float = 1e-3,
    trim_quantile: float | None = None,
    trim_max_fraction: float = 0.2,
    trim_max_iter: int = 5,
    name: str = "samples",
) -> GaussianEstimate:
    """Mean and covariance of ``x`` with shrinkage, eigenvalue floor and optional trimming.

    Trimming (when ``trim_quantile`` is set): fit, drop samples whose squared Mahalanobis
    distance exceeds the ``trim_quantile`` quantile of a chi-square with D degrees of freedom,
    refit on the rest; repeat until nothing changes, ``trim_max_iter`` rounds, or
    ``trim_max_fraction`` of the samples would be gone (the most outlying are dropped first).

    Args:
        x: (N,D) samples.
        shrinkage: ``"ledoit_wolf"``, ``"fixed"`` (intensity ``fixed_shrinkage``) or ``"none"``
            (unbiased sample covariance).
        fixed_shrinkage: intensity for ``shrinkage="fixed"``.
        eig_floor: minimum eigenvalue of the returned covariance.
        trim_quantile: chi-square quantile for outlier rejection, e.g. 0.999; None disables.
        trim_max_fraction: at most this fraction of the samples is ever dropped.
        trim_max_iter: trimming rounds.
        name: what the samples are (for error messages), e.g. ``"class 'dog'"``.

    Raises:
        InsufficientSamplesError: fewer samples than the chosen estimator needs.
        ValueError: NaN/inf in ``x`` or bad options.
    """
    x = _check_samples(x, name)
    n, d = x.shape
    if trim_quantile is not None and not 0 < trim_quantile < 1:
        raise ValueError(f"trim_quantile must be in (0,1), got {trim_quantile}")
    need = min_samples_required(d, shrinkage)
    if n < need:
        hint = (
            f"; shrinkage ('ledoit_wolf' or 'fixed') would allow as few as "
            f"{min_samples_required(d, 'ledoit_wolf')}"
            if shrinkage == "none"
            else ""
        )
        raise InsufficientSamplesError(
            f"{name} has {n} sample(s); a {d}-component covariance with shrinkage={shrinkage!r} "
            f"needs at least {need}{hint}"
        )
    kept = np.ones(n, dtype=bool)
    max_drop = int(math.floor(trim_max_fraction * n))
    for _ in range(trim_max_iter if trim_quantile is not None else 0):
        mean = x[kept].mean(0)
        cov, _ = _cov(x[kept], shrinkage, fixed_shrinkage)
        cov, _ = floor_eigenvalues(cov, eig_floor)
        d2 = _mahalanobis_sq(x, mean, cov)
        thresh = chi2.ppf(trim_quantile, d)
        order = np.argsort(-d2)
        new = np.ones(n, dtype=bool)
        out = [i for i in order[:max_drop] if d2[i] > thresh]
        new[out] = False
        if new.sum() < need:
            break
        if np.array_equal(new, kept):
            break
        kept = new
    xk = x[kept]
    cov, a = _cov(xk, shrinkage, fixed_shrinkage)
    cov, floored = floor_eigenvalues(cov, eig_floor)
    if n - kept.sum():
        log.info("%s: trimmed %d of %d samples as outliers", name, n - kept.sum(), n)
    return GaussianEstimate(xk.mean(0), cov, a, int(kept.sum()), n, kept, floored)


def _mahalanobis_sq(x: np.ndarray, mean: np.ndarray, cov: np.ndarray) -> np.ndarray:
    chol = np.linalg.cholesky(cov)
    z = np.linalg.solve(chol, (x - mean).T)  # (D,N)
    return np.sum(z * z, axis=0)


def gaussian_logpdf(x: np.ndarray, mean: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """(N,) log N(x | mean, cov) in nats for (N,D) ``x``."""
    x = np.atleast_2d(np.asarray(x, dtype=np.float64))
    d = x.shape[1]
    chol = np.linalg.cholesky(cov)
    logdet = 2 * np.sum(np.log(np.diag(chol)))
    z = np.linalg.solve(chol, (x - mean).T)
    return -0.5 * (np.sum(z * z, axis=0) + logdet + d * math.log(2 * math.pi))


@dataclass
class GMMEstimate:
    """A fitted Gaussian mixture.

    Attributes:
        weights: (K,) mixture weights summing to 1.
        means: (K,D).
        covs: (K,D,D), each with the eigenvalue floor applied.
        log_likelihood: mean per-sample log-likelihood on the training data (nats).
        n_iter: EM iterations run.
        converged: whether the log-likelihood change fell below the tolerance.
    """

    weights: np.ndarray
    means: np.ndarray
    covs: np.ndarray
    log_likelihood: float
    n_iter: int
    converged: bool


def gmm_logpdf(
    x: np.ndarray, weights: np.ndarray, means: np.ndarray, covs: np.ndarray
) -> np.ndarray:
    """(N,) log sum_k w_k N(x | mu_k, Sigma_k) for (N,D) ``x``."""
    comp = np.stack(
        [
            np.log(w) + gaussian_logpdf(x, m, c)
            for w, m, c in zip(weights, means, covs, strict=True)
        ],
        axis=1,
    )
    return logsumexp(comp, axis=1)


def _kmeans_pp(x: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    centres = [x[rng.integers(len(x))]]
    for _ in range(1, k):
        d2 = np.min(((x[:, None] - np.array(centres)[None]) ** 2).sum(-1), axis=1)
        p = d2 / d2.sum() if d2.sum() > 0 else np.full(len(x), 1 / len(x))
        centres.append(x[rng.choice(len(x), p=p)])
    return np.array(centres)


def fit_gmm(
    x: np.ndarray,
    n_components: int,
    eig_floor: float = 1e-3,
    max_iter: int = 200,
    tol: float = 1e-6,
    seed: int = 0,
    name: str = "samples",
) -> GMMEstimate:
    """Full-covariance Gaussian mixture by EM.

    Initialisation: k-means++ centres, hard assignment, per-cluster covariance. Each M-step
    floors every covariance's eigenvalues at ``eig_floor`` (so no component collapses onto a
    sample). Components whose responsibility mass drops below one sample are re-seeded at the
    worst-explained sample.

    Args:
        x: (N,D) samples, ``N >= 2 * n_components``.
        n_components: ``K``.
        eig_floor: minimum eigenvalue of every component covariance.
        max_iter: EM iterations at most.
        tol: stop when the mean log-likelihood improves by less than this (nats/sample).
        seed: RNG seed for the initialisation.
        name: for error messages.
    """
    x = _check_samples(x, name)
    n, d = x.shape
    if n_components < 1:
        raise ValueError(f"n_components must be >= 1, got {n_components}")
    if n < 2 * n_components:
        raise InsufficientSamplesError(
            f"{name} has {n} sample(s); a {n_components}-component mixture needs at least "
            f"{2 * n_components} (use fewer components or a single Gaussian)"
        )
    rng = np.random.default_rng(seed)
    centres = _kmeans_pp(x, n_components, rng)
    assign = np.argmin(((x[:, None] - centres[None]) ** 2).sum(-1), axis=1)
    resp = np.eye(n_components)[assign]
    prev = -math.inf
    ll = -math.inf
    converged = False
    it = 0
    while it < max_iter:
        it += 1
        # M-step
        nk = resp.sum(0)
        for k in np.nonzero(nk < 1.0)[0]:  # re-seed starved components
            worst = np.argmax(np.min(((x[:, None] - centres[None]) ** 2).sum(-1), axis=1))
            resp[:, k] = 0.0
            resp[worst] = 0.0
            resp[worst, k] = 1.0
            nk = resp.sum(0)
        weights = nk / n
        means = (resp.T @ x) / nk[:, None]
        covs = np.empty((n_components, d, d))
        for k in range(n_components):
            xc = x - means[k]
            covs[k], _ = floor_eigenvalues((resp[:, k, None] * xc).T @ xc / nk[k], eig_floor)
        centres = means
        # E-step
        comp = np.stack(
            [
                np.log(weights[k]) + gaussian_logpdf(x, means[k], covs[k])
                for k in range(n_components)
            ],
            axis=1,
        )
        lse = logsumexp(comp, axis=1)
        resp = np.exp(comp - lse[:, None])
        ll = float(lse.mean())
        if ll - prev < tol:
            converged = True
            break
        prev = ll
    return GMMEstimate(weights, means, covs, ll, it, converged)


def kfold_indices(n: int, k: int, seed: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
    """``k`` (train, test) index splits of ``range(n)`` after a seeded shuffle (k <= n)."""
    if not 2 <= k <= n:
        raise ValueError(f"k-fold needs 2 <= k <= n, got k={k}, n={n}")
    perm = np.random.default_rng(seed).permutation(n)
    folds = np.array_split(perm, k)
    return [(np.concatenate(folds[:i] + folds[i + 1 :]), folds[i]) for i in range(k)]
