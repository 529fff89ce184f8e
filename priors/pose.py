"""Pose priors over axis-angle joint rotations: one Gaussian, or a Gaussian mixture.

The prior covers a subset of joints (``joints``, indices into the model's ``J`` joints, in the
order their 3 axis-angle components are stacked into the ``D = 3M`` vector). Usually the root
(joint 0, the global orientation) is left out: it describes the camera/world, not the body.

Energies (``energy=``):
- ``"nll"`` (default): negative log-likelihood; for mixtures SMPLify's max-mixture energy
  ``min_k [d2_k/2 + log|Sigma_k|/2 + D log(2 pi)/2 - log w_k]`` (Bogo et al. 2016);
- ``"mahalanobis"``: squared Mahalanobis distance to the (max-mixture) component — for one
  Gaussian this is SMALify's pose prior ``|P^T (theta - mu)|^2`` with ``P P^T = Sigma^{-1}``.

Inputs: pose ``(B,J,3)`` axis-angle radians, ``(B,3J)`` flat, or ``(B,J,3,3)`` rotation
matrices (converted with :func:`bodymodels.rotations.matrix_to_axis_angle`).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from bodymodels.rotations import matrix_to_axis_angle
from priors.closed_form import energy_with_gradient
from priors.gaussian import GaussianBank, first_class_nll_and_grad

__all__ = [
    "PosePrior",
    "GaussianPosePrior",
    "MixturePosePrior",
    "combine_pose_priors",
    "ProductPosePrior",
    "pose_to_axis_angle",
]


def pose_to_axis_angle(pose: torch.Tensor, num_joints: int | None = None) -> torch.Tensor:
    """(B,J,3) | (B,3J) | (B,J,3,3) -> (B,J,3) axis-angle."""
    if pose.dim() == 4 and pose.shape[-2:] == (3, 3):
        return matrix_to_axis_angle(pose)
    if pose.dim() == 2 and pose.shape[1] % 3 == 0:
        return pose.reshape(pose.shape[0], -1, 3)
    if pose.dim() == 3 and pose.shape[2] == 3:
        return pose
    raise ValueError(
        f"pose of shape {tuple(pose.shape)} is not (B,J,3) axis-angle, (B,3J) flat axis-angle or "
        "(B,J,3,3) rotation matrices"
    )


def proper_rotation(rotation) -> np.ndarray:
    """``rotation`` as a (3,3) float64 array; ValueError unless it is a proper rotation."""
    r = np.asarray(rotation, dtype=np.float64)
    if r.shape != (3, 3) or not np.allclose(r @ r.T, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0:
        raise ValueError("rotation must be a (3,3) proper rotation matrix")
    return r


class PosePrior(GaussianBank):
    """Gaussian-mixture prior over the axis-angle rotations of ``M`` joints.

    Args:
        joints: (M,) joint indices the prior covers, in stacking order.
        means: (K,3M) component means.
        covs: (K,3M,3M) component covariances.
        weights: (K,) mixture weights (None: uniform).
        num_joints: ``J`` of the model the indices refer to (checked against inputs).
        joint_names: (J,) names of that model's joints (for reports/serialisation).
        model_kind: ``"smpl"`` or ``"smal"`` (the kinematic tree the prior belongs to).
        model_name: identity of the body model whose joint frames the prior is expressed in
            (``""``: any model of that kind).
        provenance: how the prior was made.
        dtype: buffer dtype.
    """

    def __init__(
        self,
        joints: Sequence[int],
        means: np.ndarray,
        covs: np.ndarray,
        weights: np.ndarray | None = None,
        num_joints: int | None = None,
        joint_names: Sequence[str] = (),
        model_kind: str = "",
        model_name: str = "",
        provenance: str = "",
        dtype: torch.dtype = torch.float32,
    ) -> None:
        means = np.asarray(means, dtype=np.float64)
        covs = np.asarray(covs, dtype=np.float64)
        if means.ndim == 1:
            means, covs = means[None], covs[None]
        w = None if weights is None else np.asarray(weights, dtype=np.float64)[None]
        super().__init__(means[None], covs[None], w, dtype=dtype)
        joints = [int(j) for j in joints]
        if 3 * len(joints) != self.dim:
            raise ValueError(
                f"{len(joints)} joints need a {3 * len(joints)}-D prior, got {self.dim}"
            )
        if num_joints is not None and joints and max(joints) >= num_joints:
            raise ValueError(f"joint index {max(joints)} out of range for {num_joints} joints")
        self.joints = joints
        self.num_model_joints = num_joints
        self.joint_names = list(joint_names)
        self.model_kind = model_kind
        self.model_name = model_name
        self.provenance = provenance
        self.register_buffer("joint_index", torch.as_tensor(joints, dtype=torch.long))

    @property
    def dtype(self) -> torch.dtype:
        """Dtype of the buffers (the energies')."""
        return self.means.dtype

    def nll_floor(self) -> float:
        """The smallest max-mixture NLL (nats): the lowest component constant, reached at that
        component's mean. The fitter charges twice the NLL above it."""
        return float(self.nll_const[0].min())

    def select(self, pose: torch.Tensor) -> torch.Tensor:
        """(B,J,3) | (B,3J) | (B,J,3,3) pose -> (B,3M) the prior's variables."""
        aa = pose_to_axis_angle(pose)
        if self.num_model_joints is not None and aa.shape[1] != self.num_model_joints:
            raise ValueError(
                f"pose has {aa.shape[1]} joints, the prior's model has {self.num_model_joints}"
            )
        return aa[:, self.joint_index].reshape(aa.shape[0], -1)

    def forward(self, pose: torch.Tensor, energy: str = "nll") -> torch.Tensor:
        """Pose energy per sample.

        Args:
            pose: (B,J,3) axis-angle radians, (B,3J), or (B,J,3,3) rotation matrices.
            energy: ``"nll"`` (max-mixture NLL, nats) or ``"mahalanobis"``.

        Returns:
            (B,) energy.
        """
        x = self.select(pose)
        if energy == "nll":
            return self.first_class_nll(x)
        if energy == "mahalanobis":
            return self.class_mahalanobis(x)[:, 0]
        raise ValueError(f"unknown energy {energy!r}; choose 'nll' or 'mahalanobis'")

    def log_likelihood(self, pose: torch.Tensor) -> torch.Tensor:
        """(B,) exact mixture log-likelihood (logsumexp over components)."""
        return self.class_log_likelihood(self.select(pose))[:, 0]

    def rotated(self, rotation: np.ndarray) -> PosePrior:
        """The same prior expressed in a rotated model frame.

        When a model's coordinates are changed by a fixed rotation ``R`` (e.g. SMAL's native
        frame to DeMR's body frame), every local joint rotation becomes ``R Q R^T``, whose
        axis-angle is ``R r``. The prior's means and covariances transform block-wise:
        ``mu' = (I (x) R) mu``, ``Sigma' = (I (x) R) Sigma (I (x) R)^T``.

        Args:
            rotation: (3,3) proper rotation from the prior's frame to the new frame.
        """
        r = proper_rotation(rotation)
        big = np.kron(np.eye(len(self.joints)), r)
        m = self._np_means[0] @ big.T
        c = big[None] @ self._np_covs[0] @ big.T[None]
        return PosePrior(
            self.joints, m, c, self._np_weights[0], self.num_model_joints, self.joint_names,
            self.model_kind, self.model_name, self.provenance, dtype=self.means.dtype,
        )  # fmt: skip

    def marginal(self, joints: Sequence[int]) -> PosePrior:
        """Marginal prior over a subset of the covered joints (exact for Gaussians/mixtures)."""
        pos = []
        for j in joints:
            if int(j) not in self.joints:
                raise KeyError(f"joint {j} is not covered by this prior (covers {self.joints})")
            k = self.joints.index(int(j))
            pos += [3 * k, 3 * k + 1, 3 * k + 2]
        m = self._np_means[0][:, pos]
        c = self._np_covs[0][:, pos][:, :, pos]
        return PosePrior(
            list(joints), m, c, self._np_weights[0], self.num_model_joints, self.joint_names,
            self.model_kind, self.model_name, self.provenance, dtype=self.means.dtype,
        )  # fmt: skip

    def extra_repr(self) -> str:
        return (
            f"joints={len(self.joints)}, dim={self.dim}, components={self.num_components}, "
            f"kind={self.model_kind!r}"
        )


def GaussianPosePrior(  # noqa: N802  (constructor-style factory)
    mean: np.ndarray, cov: np.ndarray, joints: Sequence[int], **kwargs
) -> PosePrior:
    """One-Gaussian pose prior: ``mean`` (3M,), ``cov`` (3M,3M) over ``joints`` (M,)."""
    return PosePrior(joints, np.asarray(mean)[None], np.asarray(cov)[None], None, **kwargs)


def MixturePosePrior(  # noqa: N802
    means: np.ndarray, covs: np.ndarray, weights: np.ndarray, joints: Sequence[int], **kwargs
) -> PosePrior:
    """Gaussian-mixture pose prior: means (K,3M), covs (K,3M,3M), weights (K,)."""
    return PosePrior(joints, means, covs, weights, **kwargs)


class ProductPosePrior(torch.nn.Module):
    """Independent pose priors over disjoint joints, as one prior: the energy is the sum of
    theirs.

    For Gaussian mixtures this is exactly the mixture whose components are every tuple of
    the factors' components (means side by side, block-diagonal covariances, weights
    multiplied): its log-likelihood is the sum of the factors' and its max-mixture energy the
    sum of their max-mixture energies (the minimum over tuples of a sum is the sum of the
    minima). Evaluated factor by factor, it costs what the factors cost, not their product
    (a 9-component posture prior times a 9-component tail prior: 18 components to score,
    not 81).

    Args:
        factors: priors (``PosePrior`` or ``ProductPosePrior``, flattened) of one model, over
            disjoint joints.
    """

    def __init__(self, factors: Sequence[PosePrior | ProductPosePrior]) -> None:
        super().__init__()
        flat: list[PosePrior] = []
        for f in factors:
            flat += list(f.factors) if isinstance(f, ProductPosePrior) else [f]
        if not flat:
            raise ValueError("a product pose prior needs at least one factor")
        nj = {f.num_model_joints for f in flat}
        if len(nj) > 1:
            raise ValueError(f"pose priors of models with {sorted(nj)} joints cannot be combined")
        seen: set[int] = set()
        for f in flat:
            both = seen & set(f.joints)
            if both:
                raise ValueError(f"pose prior factors overlap on joints {sorted(both)}")
            seen |= set(f.joints)
        self.factors = torch.nn.ModuleList(flat)
        first = flat[0]
        self.joints = [j for f in flat for j in f.joints]
        self.num_model_joints = first.num_model_joints
        self.joint_names = next((f.joint_names for f in flat if f.joint_names), [])
        self.model_kind = next((f.model_kind for f in flat if f.model_kind), "")
        self.model_name = next((f.model_name for f in reversed(flat) if f.model_name), "")
        self.provenance = " + ".join(f.provenance for f in flat if f.provenance)

    @property
    def dtype(self) -> torch.dtype:
        """Dtype of the buffers (the energies')."""
        return self.factors[0].dtype

    @property
    def num_components(self) -> int:
        """Components of the equivalent mixture (the product of the factors')."""
        return int(np.prod([f.num_components for f in self.factors]))

    def nll_floor(self) -> float:
        """The smallest energy (nats): the sum of the factors'."""
        return float(sum(f.nll_floor() for f in self.factors))

    def select(self, pose: torch.Tensor) -> torch.Tensor:
        """(B,J,3) | (B,3J) | (B,J,3,3) pose -> (B,3M) the prior's variables (``joints``
        order)."""
        return torch.cat([f.select(pose) for f in self.factors], dim=1)

    def forward(self, pose: torch.Tensor, energy: str = "nll") -> torch.Tensor:
        """(B,) the sum of the factors' energies (see :meth:`PosePrior.forward`); the NLL's
        gradient in closed form, all factors in one node
        (``priors.closed_form.energy_with_gradient``)."""
        if energy != "nll":
            return sum(f(pose, energy=energy) for f in self.factors)
        aa = pose_to_axis_angle(pose)
        if self.num_model_joints is not None and aa.shape[1] != self.num_model_joints:
            raise ValueError(
                f"pose has {aa.shape[1]} joints, the prior's model has {self.num_model_joints}"
            )
        factors = tuple(self.factors)
        return energy_with_gradient(
            aa.to(self.dtype),
            lambda v: _product_nll_and_grad(factors, v),
            "ProductPosePrior (energy='nll')",
            "ProductPosePrior.reference_nll",
        )

    def reference_nll(self, pose: torch.Tensor) -> torch.Tensor:
        """(B,) :meth:`forward`'s NLL through each factor's :meth:`GaussianBank.class_nll` by
        autograd (the reference its closed-form gradient is tested against)."""
        return sum(f.class_nll(f.select(pose))[:, 0] for f in self.factors)

    def log_likelihood(self, pose: torch.Tensor) -> torch.Tensor:
        """(B,) exact log-likelihood: the sum of the factors'."""
        return sum(f.log_likelihood(pose) for f in self.factors)

    def rotated(self, rotation: np.ndarray) -> ProductPosePrior:
        """The same prior in a rotated model frame (every factor rotated)."""
        return ProductPosePrior([f.rotated(rotation) for f in self.factors])

    def marginal(self, joints: Sequence[int]) -> PosePrior | ProductPosePrior:
        """Exact marginal over some of the covered joints: each factor's marginal over its
        share of them (one factor: that factor's marginal)."""
        joints = [int(j) for j in joints]
        missing = [j for j in joints if j not in self.joints]
        if missing:
            raise KeyError(f"joints {missing} are not covered by this prior")
        parts = [f.marginal([j for j in joints if j in f.joints])
                 for f in self.factors if any(j in f.joints for j in joints)]  # fmt: skip
        return parts[0] if len(parts) == 1 else ProductPosePrior(parts)

    def extra_repr(self) -> str:
        return f"joints={len(self.joints)}, factors={len(self.factors)}"


def combine_pose_priors(
    base: PosePrior | ProductPosePrior, part: PosePrior | ProductPosePrior
) -> PosePrior | ProductPosePrior:
    """``part`` on the joints it covers and ``base``, marginalised, on the others.

    The two are independent: the result is their :class:`ProductPosePrior` (exactly the
    mixture whose components are every pair of a ``base`` and a ``part`` component, scored
    factor by factor). E.g. the quadruped posture prior over the body with an ear prior
    learned from fits (``scripts/build_priors.py part-pose``). When ``part`` covers all of
    ``base``'s joints it is returned as it is.

    Args:
        base: prior over some joints (e.g. the posture prior).
        part: prior over some joints of the same model; it wins where they overlap.

    Returns:
        a prior over ``base``'s remaining joints followed by ``part``'s.
    """
    if base.num_model_joints != part.num_model_joints:
        raise ValueError(
            f"pose priors of models with {base.num_model_joints} and {part.num_model_joints} "
            "joints cannot be combined"
        )
    rest = [j for j in base.joints if j not in part.joints]
    if not rest:
        return part
    return ProductPosePrior([base.marginal(rest), part])


def _product_nll_and_grad(factors, aa: torch.Tensor):
    """(B,) the factors' summed max-mixture NLL of (B,J,3) axis-angle and (B,J,3) its
    gradient, each factor's ``W_k^T W_k (x - mu_k)`` on its own joints (the factors never
    overlap): values and gradients bit-identical to summing :meth:`PosePrior.forward`."""
    b = aa.shape[0]
    grad = torch.zeros_like(aa)
    total = 0
    for f in factors:
        nll, g = first_class_nll_and_grad(f, aa[:, f.joint_index].reshape(b, -1))
        total = total + nll
        grad[:, f.joint_index] = g.view(b, -1, 3)
    return total, grad
