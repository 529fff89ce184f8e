"""Class-selective shape prior: one Gaussian (or Gaussian mixture) over shape parameters per class.

DeMR's class-selective shape prior loss (paper, Sec. 3) is the squared Mahalanobis distance of
the predicted betas to the Gaussian of the subject's class,
``L = sum_c 1[y = c] (beta - mu_c)^T Sigma_c^{-1} (beta - mu_c)``.
:class:`ClassShapePrior` evaluates it batched and differentiably, with the class given

- by index (``(B,)`` LongTensor) or by name (a string or a list of ``B`` strings), or
- softly, as class probabilities ``(B,C)`` (e.g. a classifier's softmax): the energy is the
  expectation ``sum_c p_c E_c(beta)`` over classes, which equals the hard selection for
  one-hot probabilities and is linear in ``p`` (so the class posterior gets a gradient too).

Energies (``energy=``): ``"mahalanobis"`` — the paper's loss; ``"nll"`` — the negative
log-likelihood, ``d2/2 + log|Sigma|/2 + S log(2 pi)/2`` (with mixtures: SMPLify's max-mixture
``min_k`` of the component NLLs including ``-log w_k``).

Class names are canonicalised (lower case, plural ``s`` dropped), so ``"dogs"``, ``"Dog"`` and
``"dog"`` select the same class.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence

import numpy as np
import torch

from priors.gaussian import GaussianBank

__all__ = [
    "ClassShapePrior",
    "canonical_class_name",
    "model_fingerprint",
    "PriorModelMismatchError",
]

ENERGIES = ("mahalanobis", "nll")


class PriorModelMismatchError(ValueError):
    """A prior was built for another body model (identity or shape-space size differs)."""


def model_fingerprint(model) -> str:
    """Short hash of a body model's shape space (template + shape basis, as float32).

    Two models with the same name but a regenerated shape space get different fingerprints,
    so a prior estimated in one is refused for the other.

    Args:
        model: :class:`bodymodels.model.BodyModel` or :class:`bodymodels.data.BodyModelData`.
    """
    data = getattr(model, "data", model)
    h = hashlib.sha256()
    for arr in (data.v_template, data.shapedirs):
        a = np.ascontiguousarray(np.asarray(arr, dtype=np.float32))
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()[:16]


_IRREGULAR = {"hippopotami": "hippo", "hippopotamus": "hippo", "people": "human", "mice": "mouse"}


def canonical_class_name(name: str) -> str:
    """``"Dogs"`` -> ``"dog"``, ``"hippos"`` -> ``"hippo"``, ``"horses"`` -> ``"horse"``."""
    n = str(name).strip().lower().replace(" ", "_")
    if n in _IRREGULAR:
        return _IRREGULAR[n]
    if n.endswith(("xes", "ches", "shes")):
        return n[:-2]
    if n.endswith("s") and not n.endswith(("ss", "us")) and len(n) > 3:
        return n[:-1]
    return n


class ClassShapePrior(GaussianBank):
    """Per-class Gaussian (mixture) prior over ``S`` shape parameters.

    Args:
        class_names: ``C`` class names (canonicalised).
        means: (C,S) or (C,K,S) means.
        covs: (C,S,S) or (C,K,S,S) covariances.
        weights: (C,K) mixture weights (mixtures only).
        model_name: identity of the body model whose shape space this is (``""``: any).
        counts: (C,) samples each class was estimated from (informational).
        provenance: how the prior was made.
        model_fingerprint: :func:`model_fingerprint` of that model (``""``: not recorded).
        dtype: buffer dtype.
    """

    def __init__(
        self,
        class_names: Sequence[str],
        means: np.ndarray,
        covs: np.ndarray,
        weights: np.ndarray | None = None,
        model_name: str = "",
        counts: np.ndarray | None = None,
        provenance: str = "",
        model_fingerprint: str = "",
        dtype: torch.dtype = torch.float32,
    ) -> None:
        means = np.asarray(means, dtype=np.float64)
        covs = np.asarray(covs, dtype=np.float64)
        if means.ndim == 2:
            means, covs = means[:, None], covs[:, None]
        super().__init__(means, covs, weights, dtype=dtype)
        names = [canonical_class_name(n) for n in class_names]
        if len(names) != self.num_classes:
            raise ValueError(f"{len(names)} class names for {self.num_classes} classes")
        if len(set(names)) != len(names):
            raise ValueError(f"duplicate class names after canonicalisation: {names}")
        self.class_names = names
        self.model_name = str(model_name)
        self.counts = None if counts is None else np.asarray(counts, dtype=np.int64)
        self.provenance = provenance
        self.model_fingerprint = model_fingerprint

    # ------------------------------------------------------------------ selection
    @property
    def num_betas(self) -> int:
        """``S``, the shape components the prior covers."""
        return self.dim

    def class_index(self, name: str | int) -> int:
        """Index of a class given by name (any plural/case) or index; KeyError lists the classes."""
        if isinstance(name, int | np.integer):
            if not 0 <= int(name) < self.num_classes:
                raise KeyError(f"class index {name} out of range 0..{self.num_classes - 1}")
            return int(name)
        key = canonical_class_name(name)
        if key not in self.class_names:
            raise KeyError(f"unknown class {name!r}; this prior has classes {self.class_names}")
        return self.class_names.index(key)

    def _indices(self, classes: torch.Tensor | str | int | Sequence, b: int) -> torch.Tensor:
        dev = self.means.device
        if isinstance(classes, str | int | np.integer):
            return torch.full((b,), self.class_index(classes), dtype=torch.long, device=dev)
        if torch.is_tensor(classes):
            idx = classes.to(device=dev, dtype=torch.long).reshape(-1)
        else:
            idx = torch.tensor([self.class_index(c) for c in classes], dtype=torch.long, device=dev)
        if idx.numel() == 1 and b != 1:
            idx = idx.expand(b)
        if idx.shape != (b,):
            raise ValueError(f"got {idx.numel()} class labels for a batch of {b}")
        if idx.numel() and (idx.min() < 0 or idx.max() >= self.num_classes):
            raise KeyError(f"class index out of range 0..{self.num_classes - 1}")
        return idx

    # ------------------------------------------------------------------ energies
    def _per_class(self, betas: torch.Tensor, energy: str) -> torch.Tensor:
        self._check_betas(betas)
        if energy == "mahalanobis":
            return self.class_mahalanobis(betas)
        if energy == "nll":
            return self.class_nll(betas)
        raise ValueError(f"unknown energy {energy!r}; choose one of {ENERGIES}")

    def _check_betas(self, betas: torch.Tensor) -> None:
        if betas.dim() != 2 or betas.shape[1] != self.num_betas:
            got = tuple(betas.shape)
            hint = (
                f"; use prior.truncated({betas.shape[-1]}) to marginalise to the first "
                f"{betas.shape[-1]} components"
                if betas.dim() == 2 and betas.shape[1] < self.num_betas
                else ""
            )
            raise ValueError(f"betas must be (B,{self.num_betas}), got {got}{hint}")

    def energy_all(self, betas: torch.Tensor, energy: str = "mahalanobis") -> torch.Tensor:
        """(B,S) betas -> (B,C) energy under every class."""
        return self._per_class(betas, energy)

    def mahalanobis(self, betas: torch.Tensor, classes) -> torch.Tensor:
        """(B,S) betas, classes (index/name per sample) -> (B,) squared Mahalanobis distance."""
        return self(betas, classes, energy="mahalanobis")

    def nll(self, betas: torch.Tensor, classes) -> torch.Tensor:
        """(B,S) betas, classes -> (B,) negative log-likelihood (nats)."""
        return self(betas, classes, energy="nll")

    def forward(
        self,
        betas: torch.Tensor,
        classes: torch.Tensor | str | int | Sequence | None = None,
        probs: torch.Tensor | None = None,
        energy: str = "mahalanobis",
    ) -> torch.Tensor:
        """Class-selective energy per sample.

        Args:
            betas: (B,S) shape parameters.
            classes: hard selection — (B,) LongTensor of class indices, one name/index for the
                whole batch, or a list of ``B`` names/indices.
            probs: soft selection — (B,C) class probabilities (rows should sum to 1); the
                energy is ``sum_c probs[:, c] * E_c(betas)``.
            energy: ``"mahalanobis"`` (paper's loss) or ``"nll"``.

        Returns:
            (B,) energy.
        """
        b = betas.shape[0]
        if (classes is None) == (probs is None):
            raise ValueError("give exactly one of classes= (hard) or probs= (soft selection)")
        if probs is None and energy == "mahalanobis":  # score only each sample's own class
            self._check_betas(betas)
            return self.selected_mahalanobis(betas, self._indices(classes, b))
        per_class = self._per_class(betas, energy)  # (B,C)
        if probs is not None:
            if probs.shape != (b, self.num_classes):
                raise ValueError(
                    f"probs must be (B,C)=({b},{self.num_classes}) over classes "
                    f"{self.class_names}, got {tuple(probs.shape)}"
                )
            return (probs.to(per_class.dtype) * per_class).sum(-1)
        idx = self._indices(classes, b)
        return per_class.gather(1, idx[:, None])[:, 0]

    # ------------------------------------------------------------------ derived priors
    def truncated(self, num_betas: int) -> ClassShapePrior:
        """Marginal prior over the first ``num_betas`` components (leading mean/cov block).

        Marginalising a Gaussian (or each component of a mixture) keeps the leading block of the
        mean and covariance; mixture weights are unchanged. This is how the official 41-beta
        SMAL priors apply to a model using its first 20 components.
        """
        if not 1 <= num_betas <= self.num_betas:
            raise ValueError(f"can truncate to 1..{self.num_betas} components, not {num_betas}")
        s = num_betas
        return ClassShapePrior(
            self.class_names, self._np_means[..., :s], self._np_covs[..., :s, :s],
            self._np_weights, self.model_name, self.counts, self.provenance,
            self.model_fingerprint, dtype=self.means.dtype,
        )  # fmt: skip

    def subset(self, classes: Sequence[str | int]) -> ClassShapePrior:
        """Prior restricted to some classes, in the given order (e.g. to match a classifier)."""
        idx = [self.class_index(c) for c in classes]
        return ClassShapePrior(
            [self.class_names[i] for i in idx], self._np_means[idx], self._np_covs[idx],
            self._np_weights[idx], self.model_name,
            None if self.counts is None else self.counts[idx], self.provenance,
            self.model_fingerprint, dtype=self.means.dtype,
        )  # fmt: skip

    def for_model(self, model_name: str, num_betas: int, fingerprint: str = "") -> ClassShapePrior:
        """Check the prior suits a model and marginalise to its shape-space size.

        Args:
            model_name: the model's identity (``BodyModel.name``).
            num_betas: betas the caller optimises (``<=`` the prior's ``S``).
            fingerprint: the model's :func:`model_fingerprint` (checked when both the prior
                and the caller have one).

        Raises:
            PriorModelMismatchError: different model identity or shape space, or the prior
                covers fewer components than requested.
        """
        if fingerprint and self.model_fingerprint and fingerprint != self.model_fingerprint:
            raise PriorModelMismatchError(
                f"shape prior was built for another shape space of model {self.model_name!r} "
                f"(fingerprint {self.model_fingerprint}, the model has {fingerprint}): the model "
                "was regenerated; rebuild the prior (scripts/build_priors.py)"
            )
        if self.model_name and model_name != self.model_name:
            raise PriorModelMismatchError(
                f"shape prior was built for model {self.model_name!r}, not {model_name!r}; "
                "build one for this model (scripts/build_priors.py) or pass the matching prior"
            )
        if num_betas > self.num_betas:
            raise PriorModelMismatchError(
                f"shape prior covers {self.num_betas} shape components but {num_betas} were "
                "requested; optimise at most that many betas or rebuild the prior"
            )
        return self if num_betas == self.num_betas else self.truncated(num_betas)

    def for_body_model(self, model, num_betas: int | None = None) -> ClassShapePrior:
        """:meth:`for_model` for a :class:`~bodymodels.model.BodyModel` (name, size, fingerprint).

        Args:
            model: the body model (or its ``BodyModelData``).
            num_betas: betas optimised; the model's ``S`` when None.
        """
        data = getattr(model, "data", model)
        s = data.num_betas if num_betas is None else num_betas
        return self.for_model(data.name, s, model_fingerprint(data))

    def class_means(self) -> torch.Tensor:
        """(C,S) mean betas per class (mixtures: the weight-averaged component means)."""
        return (self.weights[..., None] * self.means).sum(1)

    def class_gaussian(self, name: str | int) -> tuple[np.ndarray, np.ndarray]:
        """(mean (S,), cov (S,S)) of a single-Gaussian class, float64 numpy."""
        i = self.class_index(name)
        if self.num_components != 1:
            raise ValueError("class_gaussian needs a single-Gaussian prior (K = 1)")
        return self._np_means[i, 0].copy(), self._np_covs[i, 0].copy()

    def sample(self, name: str | int, n: int, rng: np.random.Generator) -> np.ndarray:
        """(n,S) float64 draws from a class (its mixture: a component by weight, then its
        Gaussian)."""
        i = self.class_index(name)
        w = self._np_weights[i] / self._np_weights[i].sum()
        if np.count_nonzero(w) == 1:  # one Gaussian: the same draws as multivariate_normal
            return rng.multivariate_normal(
                self._np_means[i, w.argmax()], self._np_covs[i, w.argmax()], n
            )
        comp = rng.choice(len(w), size=n, p=w)
        out = np.empty((n, self.dim))
        for k in np.unique(comp):
            sel = comp == k
            out[sel] = rng.multivariate_normal(
                self._np_means[i, k], self._np_covs[i, k], int(sel.sum())
            )
        return out

    def _moments(self) -> tuple[np.ndarray, np.ndarray]:
        """(C,S) mean and (C,S,S) covariance of each class (its mixture's, for mixtures)."""
        w = self._np_weights / self._np_weights.sum(-1, keepdims=True)  # (C,K)
        mu = self._np_means
        mean = (w[..., None] * mu).sum(1)
        d = mu - mean[:, None]
        cov = (w[..., None, None] * (self._np_covs + d[..., :, None] * d[..., None, :])).sum(1)
        return mean, cov

    def moment_mahalanobis(self, betas: torch.Tensor, classes) -> torch.Tensor:
        """(B,S) betas -> (B,) squared Mahalanobis distance from each sample's class as a whole:
        its single Gaussian, or for a mixture the moment-matched Gaussian (the mixture's mean
        and covariance). Its mean over the class's draws is S (exactly chi-square(S) for a
        single Gaussian), and unlike the max-mixture energy (distance to the *nearest*
        component) it stays small for shapes between components — e.g. a real dog between two
        breed archetypes — so it suits plausibility tests. Not differentiable (quality
        records, not objectives).

        Args:
            betas: (B,S) shape parameters.
            classes: as in :meth:`forward` (indices, one name/index, or a list).
        """
        self._check_betas(betas)
        idx = self._indices(classes, betas.shape[0]).cpu().numpy()
        mean, cov = self._moments()
        d = betas.detach().cpu().double().numpy() - mean[idx]  # (B,S)
        sol = np.linalg.solve(cov[idx], d[..., None])[..., 0]
        return torch.as_tensor((d * sol).sum(-1), dtype=betas.dtype, device=betas.device)

    def principal_axes(self, n: int) -> torch.Tensor:
        """(C,n,S) each class's ``n`` leading principal directions, scaled to one standard
        deviation (of the moment-matched single Gaussian for mixtures), largest first."""
        evals, evecs = np.linalg.eigh(self._moments()[1])  # ascending
        n = min(n, self.dim)
        axes = evecs[..., ::-1][..., :n] * np.sqrt(np.clip(evals[:, ::-1][:, :n], 0, None))[:, None]
        return torch.as_tensor(axes.transpose(0, 2, 1).copy(), dtype=self.means.dtype)

    def extra_repr(self) -> str:
        return (
            f"classes={self.class_names}, num_betas={self.num_betas}, "
            f"components={self.num_components}, model={self.model_name!r}"
        )
