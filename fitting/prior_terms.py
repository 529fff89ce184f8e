"""The prior terms of a fit: class-selective shape prior, pose prior (L2 on the local
rotations, or a learned Gaussian/mixture on the joints it covers), the ear-carriage prior
(``priors.ear_carriage``) and joint limits.

:class:`FitPriors` holds the priors of one model and evaluates them per problem; the fitter
(:class:`fitting.fitter.BodyFitter`) weights and adds them to its objective. Pose arguments
are (N,J-1,3) local axis-angle rotations of the non-root joints, radians, in the model's
joint frames; betas (N,S) the model's shape coefficients.
"""

from __future__ import annotations

import copy

import torch

from bodymodels.model import BodyModel
from fitting.objective import pose_l2

__all__ = ["FitPriors", "robust_energy"]


def robust_energy(energy: torch.Tensor, scale: float) -> torch.Tensor:
    """``τ log(1 + E/τ)`` of (B,) energies ``E`` (``τ = scale`` > 0): ``E`` where ``E << τ``,
    growing only logarithmically beyond, with the gradient scaled by ``1/(1 + E/τ)``. For a
    prior learned from a limited set of activities: a pose far in its tails (one it has not
    seen, not necessarily an impossible one) costs a bounded extra, so the keypoints decide.
    ``E`` below ``-τ/2`` (a flow's energy can dip under its floor) is clamped there."""
    return scale * torch.log1p(energy.clamp_min(-0.5 * scale) / scale)


class FitPriors:
    """The priors of one body model.

    Args:
        model: the body model.
        shape_prior: a class-selective prior (``priors.ClassShapePrior``) over the model's
            betas, or None for a standard normal prior (betas ~ N(0, I)).
        joint_limits: a ``priors.JointLimitPrior`` for the model's joints, or None.
        pose_prior: a learned pose prior in the model's joint frames — a ``priors.PosePrior``
            (Gaussian or mixture) or a ``priors.flow.FlowPosePrior`` — or None. Either has
            ``joints``, ``num_model_joints``, ``model_kind``, ``model_name``, ``provenance``,
            ``dtype``, ``nll_floor()`` and ``prior(pose, energy="nll")`` (B,) nats. The joints
            it covers are charged its energy instead of the L2 prior; it must leave the root
            out. One of another dtype is copied (the caller's stays as it was).
        pose_robust_scale: ``τ`` > 0 charges the learned prior's energy ``E`` as
            :func:`robust_energy` ``τ log(1 + E/τ)`` (0: ``E`` itself).
        ear_prior: a ``priors.ear_carriage.EarCarriagePrior`` of this model, or None. The ear
            joints it covers leave the ``pose`` L2 term; :meth:`pose_terms` returns their
            squared norm apart (``ears_l2``), so that a stage can charge the L2 prior or the
            carriage mixture on them (their twist stays within the joint limits either way).
    """

    def __init__(
        self,
        model: BodyModel,
        shape_prior=None,
        joint_limits=None,
        pose_prior=None,
        pose_robust_scale: float = 0.0,
        ear_prior=None,
    ) -> None:
        self.model = model
        self.dtype = model.v_template.dtype
        self.shape_prior = shape_prior
        self.joint_limits = joint_limits
        #: (J-1,) 1 for the joints the L2 prior charges (None: all of them).
        self.l2_joints: torch.Tensor | None = None
        self.pose_prior = None
        self._pose_nll_floor = 0.0
        if pose_robust_scale < 0:
            raise ValueError(f"pose_robust_scale must be >= 0, got {pose_robust_scale}")
        self.pose_robust_scale = float(pose_robust_scale)
        if pose_prior is not None:
            self._use_pose_prior(pose_prior)
        self.ear_prior = None
        #: (J-1,) 1 for the ear prior's joints (None without an ear prior).
        self.ear_l2_joints: torch.Tensor | None = None
        if ear_prior is not None:
            self._use_ear_prior(ear_prior)

    def _use_ear_prior(self, prior) -> None:
        """Take ``prior`` (a copy in this model's dtype if it is in another; the caller's stays
        as it was); its ear joints leave the L2 prior."""
        nj = self.model.num_joints
        if max(prior.ear_joints) >= nj or 0 in prior.ear_joints:
            raise ValueError(f"ear prior joints {prior.ear_joints} do not fit a {nj}-joint model")
        if prior.rest_template.dtype != self.dtype:
            prior = copy.deepcopy(prior).to(dtype=self.dtype)
        self.ear_prior = prior
        before = self.l2_joints
        self._leave_l2(prior.ear_joints)
        ears = torch.zeros_like(self.l2_joints)
        ears[torch.as_tensor(prior.ear_joints) - 1] = 1.0
        # the ears the L2 prior charged (not those a learned prior covers)
        self.ear_l2_joints = ears if before is None else ears * before

    def _leave_l2(self, joints) -> None:
        """Take the model joints ``joints`` (indices with the root at 0) out of the L2 prior."""
        keep = self.l2_joints
        if keep is None:
            keep = torch.ones(
                self.model.num_joints - 1, dtype=self.dtype, device=self.model.v_template.device
            )
        keep = keep.clone()
        keep[torch.as_tensor(joints) - 1] = 0.0
        self.l2_joints = keep

    def ear_energy(
        self,
        betas: torch.Tensor,
        body_rot: torch.Tensor,
        cls: torch.Tensor | None,
        probs: torch.Tensor | None,
    ) -> torch.Tensor | None:
        """(N,) ear-carriage energy (twice the NLL above its floor) of shapes (N,S) and local
        rotations (N,J-1,3,3) of the non-root joints, each row weighted by its class's
        carriages (:meth:`classes_of`); None without an ear prior."""
        if self.ear_prior is None:
            return None
        ears = body_rot[:, [j - 1 for j in self.ear_prior.ear_joints]]
        classes = self.classes_of(betas, cls, probs) if self.shape_prior is not None else None
        return self.ear_prior(betas, ears, classes)

    def _use_pose_prior(self, prior) -> None:
        """Check ``prior`` against the model; the L2 prior keeps only the joints it leaves."""
        nj, where = self.model.num_joints, f"pose prior ({prior.provenance or 'no provenance'})"
        if prior.num_model_joints is not None and prior.num_model_joints != nj:
            raise ValueError(
                f"{where} is for a model of {prior.num_model_joints} joints; "
                f"{self.model.name!r} has {nj}"
            )
        if prior.model_name and prior.model_name != self.model.name:
            raise ValueError(
                f"{where} was built for model {prior.model_name!r}, not {self.model.name!r}"
            )
        if prior.model_kind and prior.model_kind != self.model.kind:
            raise ValueError(
                f"{where} is for the {prior.model_kind!r} kinematic tree; {self.model.name!r} "
                f"is {self.model.kind!r}"
            )
        if 0 in prior.joints or max(prior.joints) >= nj:
            raise ValueError(
                f"{where} covers joints {prior.joints}: it must leave out the root (0), which "
                f"the fitter keeps free, and stay below {nj}"
            )
        if prior.dtype != self.dtype:  # a converted copy; the caller's stays as it was
            prior = copy.deepcopy(prior).to(dtype=self.dtype)
        self.pose_prior = prior
        self._pose_nll_floor = self.pose_prior.nll_floor()
        self._leave_l2(prior.joints)

    def pose_terms(self, body_aa: torch.Tensor) -> dict[str, torch.Tensor]:
        """Pose prior terms of (B,J-1,3) local axis-angle (radians): ``pose``, the squared
        norm over the joints no learned prior covers, and ``learned_pose``, twice the learned
        prior's negative log-likelihood above its ``nll_floor()`` — for a Gaussian or mixture
        the (max-mixture) NLL above its minimum over components' means, the squared
        Mahalanobis distance for one Gaussian; for a flow the NLL above its value at the
        flow's centre (absent without a learned prior); with ``pose_robust_scale`` that
        energy through :func:`robust_energy`; and ``ears_l2``, the squared norm over the ear
        prior's joints (absent without an ear prior)."""
        terms = {"pose": pose_l2(body_aa, self.l2_joints)}
        if self.ear_l2_joints is not None:
            terms["ears_l2"] = pose_l2(body_aa, self.ear_l2_joints)
        if self.pose_prior is not None:
            full = torch.cat([body_aa.new_zeros(body_aa.shape[0], 1, 3), body_aa], dim=1)
            nll = self.pose_prior(full, energy="nll")
            energy = 2.0 * (nll - self._pose_nll_floor)
            if self.pose_robust_scale > 0:
                energy = robust_energy(energy, self.pose_robust_scale)
            terms["learned_pose"] = energy
        return terms

    def shape_energy(
        self, betas: torch.Tensor, cls: torch.Tensor | None, probs: torch.Tensor | None
    ) -> torch.Tensor:
        """(N,) shape-prior energy of (N,S) betas: the class prior's of each row's class
        ``cls`` (N,) long, or its mixture under ``probs`` (N,C); a row of unknown class (-1, or
        no ``cls``: class 0) takes its best-fitting class; ``|betas|²`` without a prior."""
        if self.shape_prior is None:
            return (betas * betas).sum(-1)
        if probs is not None:
            return self.shape_prior(betas, probs=probs)
        idx = cls if cls is not None else torch.zeros(betas.shape[0], dtype=torch.long)
        known = idx >= 0
        e = self.shape_prior(betas, classes=idx.clamp_min(0))
        if (~known).any():  # unknown class: the best-fitting class (a soft, data-driven choice)
            e_all = self.shape_prior.energy_all(betas)
            e = torch.where(known, e, e_all.min(-1).values)
        return e

    def classes_of(
        self, betas: torch.Tensor, cls: torch.Tensor | None, probs: torch.Tensor | None
    ) -> torch.Tensor:
        """(n,) the shape-prior class of each row: the given class, the most probable one with
        class probabilities, else (unknown, -1, or none given) the best-fitting one."""
        if probs is not None:
            return probs.argmax(-1)
        if cls is not None and bool((cls >= 0).all()):
            return cls
        with torch.no_grad():
            best = self.shape_prior.energy_all(betas).argmin(-1)
        return best if cls is None else torch.where(cls >= 0, cls, best)

    def moment_mahalanobis(
        self, betas: torch.Tensor, cls: torch.Tensor | None, probs: torch.Tensor | None
    ) -> torch.Tensor:
        """(N,) float64 CPU :meth:`ClassShapePrior.moment_mahalanobis` of each row's class
        (:meth:`classes_of`); NaN without a shape prior."""
        if self.shape_prior is None:
            return torch.full((betas.shape[0],), float("nan"), dtype=torch.float64)
        idx = self.classes_of(betas, cls, probs)
        return self.shape_prior.moment_mahalanobis(betas, idx).double().cpu()

    def initial_betas(self, cls: torch.Tensor | None, n: int) -> torch.Tensor:
        """(n,S) starting shapes: the class means of the rows' known classes, else zeros."""
        betas = torch.zeros(n, self.model.num_betas, dtype=self.dtype)
        if self.shape_prior is None or cls is None:
            return betas
        means = self.shape_prior.class_means().to(self.dtype)  # (C,S)
        known = cls >= 0
        betas[known] = means[cls[known]]
        return betas

    def shape_offsets(
        self,
        betas: torch.Tensor,
        cls: torch.Tensor | None,
        probs: torch.Tensor | None,
        n_axes: int,
        sigma: float,
    ) -> torch.Tensor:
        """(N,2A,S) shape restarts for rows with ``betas`` (N,S): ``±sigma`` along the ``A``
        leading principal axes of each row's class prior (:meth:`classes_of`; the first
        betas' axes without a prior), ``+`` steps first.

        Args:
            betas: (N,S) shapes the restarts are about (only their classes matter).
            cls: (N,) long class of each row (-1 unknown) or None.
            probs: (N,C) class probabilities or None.
            n_axes: ``A`` (capped at ``S``; 0 gives no restarts).
            sigma: step in prior standard deviations.
        """
        n_axes = min(n_axes, self.model.num_betas)
        nb, s = betas.shape
        if n_axes <= 0:
            return betas.new_zeros(nb, 0, s)
        if self.shape_prior is None:
            axes = torch.eye(s, dtype=betas.dtype)[None, :n_axes].expand(nb, -1, -1)
        else:
            cls = self.classes_of(betas, cls, probs)
            axes = self.shape_prior.principal_axes(n_axes).to(betas)[cls]  # (nb,A,S)
        step = sigma * axes
        return torch.cat([step, -step], dim=1)

    def limit_energy(
        self, body_aa: torch.Tensor, body_rot: torch.Tensor | None = None
    ) -> torch.Tensor:
        """(N,) joint-limit energy of (N,J-1,3) local axis-angle (0 without limits).

        ``body_rot`` (N,J-1,3,3): the same rotations as matrices, when the caller has them;
        limits that read angles from matrices (``energy_from_matrices``) then skip their own
        Rodrigues (the same value)."""
        if self.joint_limits is None:
            return torch.zeros(body_aa.shape[0], dtype=body_aa.dtype)
        if body_rot is not None and hasattr(self.joint_limits, "energy_from_matrices"):
            eye = torch.eye(3, dtype=body_rot.dtype, device=body_rot.device)
            root = eye.expand(body_rot.shape[0], 1, 3, 3)
            return self.joint_limits.energy_from_matrices(torch.cat([root, body_rot], dim=1))
        root = torch.zeros_like(body_aa[:, :1])
        return self.joint_limits(torch.cat([root, body_aa], dim=1))
