"""Batched, differentiable Gaussian / Gaussian-mixture energies over a bank of classes.

A :class:`GaussianBank` holds ``C`` classes, each a mixture of up to ``K`` full-covariance
Gaussians over ``D`` variables (``K = 1``: one Gaussian per class). It caches, per component,
the whitening matrix ``W = L^{-1}`` (``L`` the lower Cholesky factor of the covariance, so the
precision is ``W^T W``) and the log normaliser, so every energy is one matmul:

- squared Mahalanobis distance ``d2_k(x) = |W_k (x - mu_k)|^2``;
- component negative log-likelihood ``nll_k = d2_k / 2 + log|Sigma_k| / 2 + D log(2 pi) / 2
  - log w_k``;
- the *max-mixture* energy of SMPLify (Bogo et al. 2016): ``min_k nll_k`` — an upper bound of
  the mixture NLL that keeps the weight and log-determinant constants, so the closest component
  in the likelihood sense (not the Euclidean one) wins.

A pose prior's energy is evaluated every fit iteration: :meth:`GaussianBank.first_class_nll`
gives class 0's max-mixture NLL with its gradient ``W_k^T W_k (x - mu_k)`` in closed form.

Shapes: ``B`` batch, ``C`` classes, ``K`` components, ``D`` variables. Covariances are given in
float64 numpy and factorised there; buffers take the module's dtype (``.to(torch.float64)``
for gradcheck).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from priors.closed_form import energy_with_gradient

__all__ = ["GaussianBank", "factorise_covariances"]


def factorise_covariances(
    covs: np.ndarray, what: str = "covariance"
) -> tuple[np.ndarray, np.ndarray]:
    """Cholesky-factorise a stack of covariances.

    Args:
        covs: (...,D,D) symmetric positive-definite matrices.
        what: name for error messages.

    Returns:
        (whitening ``L^{-1}`` (...,D,D), log-determinants (...)).

    Raises:
        ValueError: a matrix is not symmetric positive definite (names which one).
    """
    covs = np.asarray(covs, dtype=np.float64)
    flat = covs.reshape(-1, *covs.shape[-2:])
    whiten = np.empty_like(flat)
    logdet = np.empty(len(flat))
    eye = np.eye(covs.shape[-1])
    for i, c in enumerate(flat):
        if not np.all(np.isfinite(c)):
            raise ValueError(f"{what} #{i} contains NaN or inf")
        c = 0.5 * (c + c.T)
        try:
            chol = np.linalg.cholesky(c)
        except np.linalg.LinAlgError:
            w = np.linalg.eigvalsh(c)
            raise ValueError(
                f"{what} #{i} is not positive definite (smallest eigenvalue {w[0]:.3g}); "
                "floor its eigenvalues (priors.estimate.floor_eigenvalues) or use shrinkage"
            ) from None
        whiten[i] = np.linalg.solve(chol, eye)
        logdet[i] = 2 * np.sum(np.log(np.diag(chol)))
    return whiten.reshape(covs.shape), logdet.reshape(covs.shape[:-2])


class GaussianBank(nn.Module):
    """``C`` classes x ``K`` Gaussian components over ``D`` variables.

    Args:
        means: (C,K,D) component means.
        covs: (C,K,D,D) component covariances (symmetric positive definite where active).
        weights: (C,K) mixture weights; a weight of 0 marks an unused (padding) component.
            Each class's active weights are renormalised to sum to 1.
        dtype: dtype of the buffers.
    """

    def __init__(
        self,
        means: np.ndarray,
        covs: np.ndarray,
        weights: np.ndarray | None = None,
        dtype: torch.dtype = torch.float32,
    ) -> None:
        super().__init__()
        means = np.asarray(means, dtype=np.float64)
        covs = np.asarray(covs, dtype=np.float64)
        if means.ndim != 3:
            raise ValueError(f"means must be (C,K,D), got {means.shape}")
        c, k, d = means.shape
        if covs.shape != (c, k, d, d):
            raise ValueError(f"covs must be ({c},{k},{d},{d}), got {covs.shape}")
        weights = np.ones((c, k)) if weights is None else np.asarray(weights, dtype=np.float64)
        if weights.shape != (c, k) or np.any(weights < 0) or np.any(weights.sum(1) <= 0):
            raise ValueError(
                f"weights must be (C,K)=({c},{k}), >= 0, with a positive sum per class"
            )
        if not np.all(np.isfinite(means)):
            raise ValueError("means contain NaN or inf")
        weights = weights / weights.sum(1, keepdims=True)
        active = weights > 0
        safe_covs = np.where(active[..., None, None], covs, np.eye(d))
        whiten, logdet = factorise_covariances(safe_covs)
        log_w = np.where(active, np.log(np.where(active, weights, 1.0)), -np.inf)
        # component NLL constant: log|Sigma|/2 + D log(2pi)/2 - log w  (inf for padding)
        const = 0.5 * logdet + 0.5 * d * math.log(2 * math.pi) - log_w
        self._np_means, self._np_covs, self._np_weights = means, safe_covs, weights
        self.register_buffer("means", torch.as_tensor(means, dtype=dtype))
        self.register_buffer("whiten", torch.as_tensor(whiten, dtype=dtype))
        self.register_buffer("logdet", torch.as_tensor(logdet, dtype=dtype))
        self.register_buffer("nll_const", torch.as_tensor(const, dtype=dtype))
        self.register_buffer("active", torch.as_tensor(active))
        # W x - W mu of every component as one matrix product: W's rows stacked (C*K*D, D)
        # and -W mu (C*K*D,), computed in float64
        w_mu = np.einsum("ckij,ckj->cki", whiten, means)
        self.register_buffer("whiten_rows", torch.as_tensor(whiten.reshape(-1, d), dtype=dtype))
        self.register_buffer("neg_whiten_mean", torch.as_tensor(-w_mu.reshape(-1), dtype=dtype))

    # ------------------------------------------------------------------ sizes
    @property
    def num_classes(self) -> int:
        """``C``."""
        return int(self.means.shape[0])

    @property
    def num_components(self) -> int:
        """``K`` (padded)."""
        return int(self.means.shape[1])

    @property
    def dim(self) -> int:
        """``D``."""
        return int(self.means.shape[2])

    @property
    def covariances(self) -> torch.Tensor:
        """(C,K,D,D) covariances (identity for padding components), buffer dtype."""
        return torch.as_tensor(self._np_covs, dtype=self.means.dtype, device=self.means.device)

    @property
    def precisions(self) -> torch.Tensor:
        """(C,K,D,D) precision matrices ``W^T W``."""
        return self.whiten.transpose(-1, -2) @ self.whiten

    @property
    def weights(self) -> torch.Tensor:
        """(C,K) normalised mixture weights."""
        return torch.as_tensor(self._np_weights, dtype=self.means.dtype, device=self.means.device)

    # ------------------------------------------------------------------ energies
    def _check_x(self, x: torch.Tensor) -> None:
        if x.dim() != 2 or x.shape[1] != self.dim:
            raise ValueError(f"expected (B,{self.dim}) inputs, got {tuple(x.shape)}")

    def component_mahalanobis(self, x: torch.Tensor) -> torch.Tensor:
        """(B,D) -> (B,C,K) squared Mahalanobis distance to every component of every class."""
        self._check_x(x)
        z = torch.addmm(self.neg_whiten_mean, x.to(self.means.dtype), self.whiten_rows.T)
        return z.view(x.shape[0], *self.means.shape).square().sum(-1)  # W (x - mu) per comp.

    def selected_mahalanobis(self, x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        """(B,D), (B,) class per sample -> (B,) :meth:`class_mahalanobis` of each sample's
        own class only (cheaper than scoring every class), with its gradient in closed form
        (``priors.closed_form.energy_with_gradient``; a shape prior's energy, evaluated every
        fit iteration; the same value and gradient as :meth:`class_mahalanobis` by autograd)."""
        self._check_x(x)
        return energy_with_gradient(
            x.to(self.means.dtype),
            lambda v: _selected_mahalanobis_and_grad(self, v, idx),
            "GaussianBank.selected_mahalanobis",
            "GaussianBank.class_mahalanobis",
        )

    def component_nll(self, x: torch.Tensor) -> torch.Tensor:
        """(B,D) -> (B,C,K) per-component NLL including ``-log w_k`` (inf for padding)."""
        return 0.5 * self.component_mahalanobis(x) + self.nll_const[None]

    def first_class_nll(self, x: torch.Tensor) -> torch.Tensor:
        """(B,D) -> (B,) :meth:`class_nll` of class 0 alone, with its gradient in closed form
        (``priors.closed_form.energy_with_gradient``; a pose prior's energy, evaluated every
        fit iteration; the same value and gradient as :meth:`class_nll` by autograd)."""
        self._check_x(x)
        return energy_with_gradient(
            x.to(self.means.dtype),
            lambda v: first_class_nll_and_grad(self, v),
            "GaussianBank.first_class_nll",
            "GaussianBank.class_nll",
        )

    def class_nll(self, x: torch.Tensor) -> torch.Tensor:
        """(B,D) -> (B,C) max-mixture NLL ``min_k nll_k`` per class (exact NLL when K=1)."""
        return self.component_nll(x).min(-1).values

    def class_mahalanobis(self, x: torch.Tensor) -> torch.Tensor:
        """(B,D) -> (B,C) squared Mahalanobis distance to the max-mixture component per class.

        With ``K = 1`` this is exactly ``(x - mu_c)^T Sigma_c^{-1} (x - mu_c)``.
        """
        d2 = self.component_mahalanobis(x)
        if self.num_components == 1:
            return d2[..., 0]
        best = (0.5 * d2 + self.nll_const[None]).argmin(-1, keepdim=True)
        return d2.gather(-1, best)[..., 0]

    def class_log_likelihood(self, x: torch.Tensor) -> torch.Tensor:
        """(B,D) -> (B,C) exact mixture log-likelihood ``log sum_k w_k N(x|mu_k,Sigma_k)``."""
        return torch.logsumexp(-self.component_nll(x), dim=-1)


def _selected_mahalanobis_and_grad(bank: GaussianBank, x: torch.Tensor, idx: torch.Tensor):
    """(B,) each sample's squared Mahalanobis distance ``|W_k (x - mu_k)|²`` to the
    max-mixture component ``k`` of its own class ``idx`` (ties to the first component, as
    ``torch.argmin``'s) and (B,D) its gradient ``2 W_k^T W_k (x - mu_k)``."""
    diff = x[:, None, :] - bank.means[idx]  # (B,K,D)
    whiten = bank.whiten[idx]  # (B,K,D,D)
    z = (whiten @ diff[..., None])[..., 0]
    d2 = (z * z).sum(-1)  # (B,K)
    rows = torch.arange(x.shape[0], device=x.device)
    if bank.num_components == 1:
        best = torch.zeros_like(idx)
    else:
        best = (0.5 * d2 + bank.nll_const[idx]).argmin(-1)
    zb = z[rows, best]  # (B,D)
    return d2[rows, best], 2.0 * (zb[:, None, :] @ whiten[rows, best])[:, 0]  # 2 z^T W


def first_class_nll_and_grad(bank: GaussianBank, x: torch.Tensor):
    """(B,) class 0's max-mixture NLL ``min_k nll_k`` of (B,D) ``x`` (no graph) and (B,D) its
    gradient ``W_k^T W_k (x - mu_k)`` at the winning component ``k`` (ties to the first)."""
    k, d = bank.means.shape[1:]
    rows = bank.whiten_rows[: k * d]  # class 0's W stacked (K*D, D)
    z = torch.addmm(bank.neg_whiten_mean[: k * d], x, rows.T).view(-1, k, d)
    nll = 0.5 * (z * z).sum(-1) + bank.nll_const[0]  # (B,K)
    best = nll.argmin(-1)
    idx = torch.arange(x.shape[0], device=x.device)
    return nll[idx, best], (z[idx, best, None, :] @ bank.whiten[0, best])[:, 0]  # z^T W
