"""Observations and parameters of a batch of independent fitting problems."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import torch

if TYPE_CHECKING:
    from bodymodels.model import BodyModel

__all__ = ["Observations", "BodyParams", "FitQuality", "Initialisation"]


@dataclass
class Observations:
    """What is seen of ``B`` instances fitted with one body model and one keypoint layout.

    Attributes:
        layout: keypoint layout of ``keypoints`` (the model must regress it).
        keypoints: (B,K,2) pixels, image frame (x right, y down).
        confidence: (B,K) in [0,1] used by the objective (0: unlabelled or held out).
        image_size: (B,2) image (H, W) in pixels.
        bbox: (B,4) instance box (x, y, w, h) in pixels.
        masks: per instance an (H,W) bool silhouette or None.
        class_index: (B,) index into the shape prior's classes (-1: unknown, use ``class_probs``
            or the pooled prior).
        class_probs: optional (B,C) class probabilities for a soft class-selective prior.
        focal: optional (B,) focal lengths in pixels (default from the image size).
        principal: optional (B,2) principal points (x, y) in pixels, image frame (default: the
            image centre, :meth:`principal_points`).
        eval_confidence: (B,K) keypoints to evaluate (defaults to ``confidence``); held-out
            keypoints are here but not in ``confidence``.
        sequence_ids: optional (B,) long: instances with the same id are frames of one
            sequence (one subject, e.g. a video track), in batch order; they get one shape and
            temporal smoothness (``FitConfig.sequence_iterations``). None: independent images.
    """

    layout: str
    keypoints: torch.Tensor
    confidence: torch.Tensor
    image_size: torch.Tensor
    bbox: torch.Tensor
    masks: list[np.ndarray | None] = field(default_factory=list)
    class_index: torch.Tensor | None = None
    class_probs: torch.Tensor | None = None
    focal: torch.Tensor | None = None
    principal: torch.Tensor | None = None
    eval_confidence: torch.Tensor | None = None
    sequence_ids: torch.Tensor | None = None

    @property
    def batch_size(self) -> int:
        """``B``."""
        return int(self.keypoints.shape[0])

    def principal_points(self) -> torch.Tensor:
        """(B,2) principal points (x, y), pixels: ``principal``, or the image centres."""
        if self.principal is not None:
            return self.principal
        hw = self.image_size
        return torch.stack([hw[:, 1], hw[:, 0]], -1) / 2

    def index(self, idx) -> Observations:
        """The observations of instances ``idx`` (a sequence of indices or a 1-D long tensor),
        in that order; per-instance fields are taken, ``layout`` is kept."""
        rows = [int(i) for i in idx]
        t = torch.as_tensor(rows, dtype=torch.long)
        taken = {}
        for f in self.__dataclass_fields__:
            v = getattr(self, f)
            taken[f] = v[t] if torch.is_tensor(v) else v
        taken["masks"] = [self.masks[i] for i in rows]
        return Observations(**taken)

    def to(self, device: torch.device | str) -> Observations:
        """A copy with every tensor on ``device`` (masks stay numpy)."""
        moved = {
            f: (
                getattr(self, f).to(device)
                if torch.is_tensor(getattr(self, f))
                else getattr(self, f)
            )
            for f in self.__dataclass_fields__
        }
        return Observations(**moved)

    def __post_init__(self) -> None:
        b = self.keypoints.shape[0]
        if not self.masks:
            self.masks = [None] * b
        if len(self.masks) != b:
            raise ValueError(f"{len(self.masks)} masks for {b} instances")
        if self.eval_confidence is None:
            self.eval_confidence = self.confidence.clone()
        if self.sequence_ids is not None:
            ids = torch.as_tensor(self.sequence_ids)
            if ids.shape != (b,) or ids.is_floating_point() or ids.is_complex():
                raise ValueError(
                    f"sequence_ids must be (B,) = ({b},) integers, got {tuple(ids.shape)} "
                    f"{ids.dtype}"
                )
            self.sequence_ids = ids.long()


@dataclass
class BodyParams:
    """Fitted (or initial) parameters of ``B`` bodies in the camera frame.

    Attributes:
        betas: (B,S) shape coefficients.
        pose: (B,J,3) local axis-angle, radians; joint 0 is the root orientation *in the
            camera frame* (+X right, +Y down, +Z forward).
        transl: (B,3) metres, camera frame.
        focal: (B,) pixels.
    """

    betas: torch.Tensor
    pose: torch.Tensor
    transl: torch.Tensor
    focal: torch.Tensor

    def index(self, idx: torch.Tensor | slice) -> BodyParams:
        """The parameters of a subset of samples."""
        return BodyParams(self.betas[idx], self.pose[idx], self.transl[idx], self.focal[idx])

    def to(self, device: torch.device | str) -> BodyParams:
        """A copy on ``device``."""
        return BodyParams(
            self.betas.to(device),
            self.pose.to(device),
            self.transl.to(device),
            self.focal.to(device),
        )


@dataclass
class Initialisation:
    """A learned initialiser's output for ``B`` instances.

    Attributes:
        params: (B rows) start parameters in the camera frame.
        families: per instance the predicted family (e.g. ``"dog"``) or None when the
            initialiser has no opinion; used for the class-selective shape prior of instances
            whose annotation gives no family.
        family_probs: per instance the probability of ``families[i]`` (NaN when None).
        model: the body model ``params`` are for (e.g. the built-in model a regressor was
            trained on); None: the model of the fit. A fit with another model carries them
            over with :func:`fitting.transfer.transfer_params`.
    """

    params: BodyParams
    families: list[str | None]
    family_probs: list[float]
    model: BodyModel | None = None

    def __post_init__(self) -> None:
        b = self.params.betas.shape[0]
        if len(self.families) != b or len(self.family_probs) != b:
            raise ValueError(
                f"{len(self.families)} families and {len(self.family_probs)} probabilities "
                f"for {b} instances"
            )


@dataclass
class FitQuality:
    """Per-instance quality record of a fit.

    Attributes:
        status: ``"ok"`` or ``"failed"``.
        reason: why it failed (empty when ok).
        kp_err_px: mean pixel error over evaluated keypoints.
        kp_err_norm: ``kp_err_px`` divided by the bbox size (max side).
        iou: silhouette IoU against the mask (NaN without a mask).
        shape_energy: class-selective shape prior energy (squared Mahalanobis; for a mixture
            prior, to the nearest component).
        shape_mahalanobis: squared Mahalanobis distance of the betas from the class as a
            whole (a mixture's moment-matched Gaussian; equal to ``shape_energy`` for
            single-Gaussian classes; NaN without a class prior): its mean over the class's draws
            is S, and pseudo-labels test it against a chi-square(S) quantile.
        pose_energy: L2 pose prior energy (squared norm of the local axis-angle, rad^2) of the
            joints no learned pose prior covers.
        learned_pose_energy: the learned pose prior's energy (squared Mahalanobis distance for
            one Gaussian; NaN when the fit used none).
        limit_energy: joint-limit penalty.
        loss: final objective value.
        converged: whether every stage met its convergence test before its budget.
        hypothesis: index of the chosen start: a given initialisation first (if any), then
            the yaw steps, then each posture's yaw steps (``BodyFitter(postures=...)``).
        iterations: optimiser iterations spent on this instance.
        limit_violations: joint limits exceeded by more than 1 degree
            (:mod:`fitting.plausibility`; 0 when the fit used no limits).
        limit_worst_deg: the largest excess over a joint limit, degrees (0 inside every
            range; NaN without limits or for a failed fit).
        limit_worst_joint: ``"joint:angle"`` of that excess (e.g. ``"LLeg2:sagittal"``);
            empty when no limit is exceeded.
        spine_lateral_deg: total lateral bending of the spine (``pelvis0`` .. ``spine3``):
            the sum of each segment's absolute bend about its dorsal axis, degrees (swing-twist
            about the segment's long axis); NaN for humans.
        spine_torsion_deg: total torsion of the spine, the sum of each segment's absolute
            twist about its long axis, degrees; NaN for humans.
        paw_plane_pct: RMS distance of the four paws to their best-fitting plane, percent of
            the body length (~0 standing on level ground; large when sitting or lying); NaN
            for humans.
        ground_elevation_deg: elevation of the camera above the paws' plane, degrees (+: the
            camera looks down on it; photographs: about 0 to 30-45; meaningful where the paws
            stand on the ground, :mod:`fitting.plausibility`); NaN for humans.
        posture: the posture start that won: ``"stand"`` (the yaw hypotheses start from the
            rest pose), a posture's name (e.g. ``"sit"``), ``"init"`` (the given
            initialisation); empty for a failed fit.
        ear_energy: the ear-carriage prior's energy (``priors.ear_carriage``, twice the NLL
            above its floor); NaN when the fit used none.
        ear_carriage: the carriage both fitted ears are nearest (``"erect"``, ``"drop"``,
            ``"semi"``); empty for a model without ears or a failed fit.
    """

    status: str = "ok"
    reason: str = ""
    kp_err_px: float = float("nan")
    kp_err_norm: float = float("nan")
    iou: float = float("nan")
    shape_energy: float = float("nan")
    shape_mahalanobis: float = float("nan")
    pose_energy: float = float("nan")
    learned_pose_energy: float = float("nan")
    limit_energy: float = float("nan")
    loss: float = float("nan")
    converged: bool = False
    hypothesis: int = -1
    iterations: int = 0
    limit_violations: int = 0
    limit_worst_deg: float = float("nan")
    limit_worst_joint: str = ""
    spine_lateral_deg: float = float("nan")
    spine_torsion_deg: float = float("nan")
    paw_plane_pct: float = float("nan")
    ground_elevation_deg: float = float("nan")
    posture: str = ""
    ear_energy: float = float("nan")
    ear_carriage: str = ""
