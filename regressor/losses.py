"""DeMR training losses (BMVC 2021, Eq. 1-3 and supplement).

``L = a (l_f^h L_full^h + l_s L_sub^h) + (1 - a)(l_f^a L_full^a + l_s L_sub^a)
+ l_sil L_sil + l_sh^a L_sh^a`` plus pose/shape priors for both branches and the
classification cross-entropy; ``a`` is the human indicator of each sample.

- ``L_full``: visibility-weighted mean squared 2D error between the sample's keypoints and the
  weak-perspective projection of its own class's body, in the normalised crop frame.
- ``L_sub``: the same on the sub-keypoints (:mod:`bodymodels.subkeypoints`) with the *other*
  class's body (the mimic): ``L_sub^h`` compares a human's sub-keypoints with the quadruped
  branch, ``L_sub^a`` an animal's with the human branch.
- ``L_sil``: negative IoU (:func:`fitting.render.silhouette_iou_loss`) between the soft
  silhouette of the projected quadruped mesh and the crop mask (animals with a mask).
- ``L_sh^a``: class-selective Mahalanobis shape prior of the quadruped betas under the
  ground-truth animal class (``priors`` ``ClassShapePrior``).
- Priors: joint-limit penalties (:mod:`priors.joint_limits`) and a small L2 on the local pose
  for both bodies, L2 on the human betas, the quadruped prior's best class for the mimic
  quadruped of human samples.
- Optional synthetic 3D supervision (off in the paper's setting): root-relative joints,
  rotations and betas of synthetic samples.

Per-sample terms are averaged over the whole batch (terms that do not apply count as zero).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
import torch.nn.functional as F  # noqa: N812

from bodymodels.model import BodyModel
from bodymodels.rotations import axis_angle_to_matrix, matrix_to_axis_angle
from bodymodels.subkeypoints import subkeypoint_pairs
from fitting.camera import project_weak_perspective
from fitting.render import silhouette_iou_loss, soft_silhouette
from regressor.data import LAYOUT_NAMES
from regressor.model import BranchOutput, DeMROutput

__all__ = ["LossConfig", "DeMRLoss", "MIMIC_LAYOUTS", "project_branch"]

#: layout regressed from each body for the sub-keypoint (mimic) loss
MIMIC_LAYOUTS = {"human": "coco17", "quadruped": "stanford_extra24"}


#: Largest |normalised crop coordinate| of a quadruped vertex for the silhouette term (the
#: crop spans [-1, 1]).
_MAX_NDC = 4.0


@dataclass
class LossConfig:
    """Loss weights (defaults: the paper's supplement) and options."""

    full_human: float = field(default=15.0, metadata={"help": "lambda_f^h, human keypoints"})
    full_animal: float = field(default=5.0, metadata={"help": "lambda_f^a, animal keypoints"})
    sub: float = field(default=0.1, metadata={"help": "lambda_s, sub-keypoint (mimic) loss"})
    subkeypoints: int = field(
        default=10, metadata={"help": "sub-keypoint setting: 0 (none), 6, 10 (paper) or 15"}
    )
    silhouette: float = field(default=0.0075, metadata={"help": "lambda_sil, animal -IoU"})
    shape_animal: float = field(
        default=1e-5, metadata={"help": "lambda_sh^a, class-selective Mahalanobis shape prior"}
    )
    shape_human: float = field(default=1e-3, metadata={"help": "L2 prior on human betas"})
    shape_mimic: float = field(
        default=1e-5,
        metadata={"help": "quadruped shape prior (best class) for the mimic body of human samples"},
    )
    joint_limits: float = field(default=0.1, metadata={"help": "joint-limit penalty, both"})
    pose_l2: float = field(default=1e-3, metadata={"help": "L2 on local (non-root) pose"})
    classification: float = field(default=1.0, metadata={"help": "cross-entropy weight"})
    silhouette_sigma: float = field(default=1.0, metadata={"help": "soft silhouette blur, px"})
    joints3d: float = field(
        default=0.0,
        metadata={"help": "synthetic 3D supervision: root-relative joints (m^2); 0 in the paper"},
    )
    rotations3d: float = field(
        default=0.0,
        metadata={"help": "synthetic 3D supervision: rotation-matrix MSE; 0 in the paper"},
    )
    betas3d: float = field(
        default=0.0, metadata={"help": "synthetic 3D supervision: betas MSE; 0 in the paper"}
    )


def project_branch(model: BodyModel, br: BranchOutput, layouts: list[str]):
    """Pose a branch's bodies and project keypoints with its weak-perspective camera.

    Returns:
        (output of the body model, ``{layout: (B,K,2) normalised crop coords}``).
    """
    out = model(br.betas, br.rotmats)
    s, t = br.cam[:, 0], br.cam[:, 1:]
    kps = {lay: project_weak_perspective(out.keypoints(lay), s, t) for lay in layouts}
    return out, kps


def _kp_err(pred: torch.Tensor, gt: torch.Tensor, vis: torch.Tensor) -> torch.Tensor:
    """(B,N,2),(B,N,2),(B,N) -> (B,) mean over N of vis * squared error."""
    if pred.shape[1] == 0:
        return pred.new_zeros(pred.shape[0])
    return (vis * ((pred - gt) ** 2).sum(-1)).mean(-1)


class DeMRLoss(torch.nn.Module):
    """The total DeMR loss.

    Args:
        cfg: weights.
        human: human body model; animal: quadruped body model.
        class_names: the network's classes.
        shape_prior: quadruped ``ClassShapePrior`` (its classes must include the animal
            classes) or None (then ``L_sh^a`` is an L2 on the betas).
        human_limits, animal_limits: optional ``JointLimitPrior``.
    """

    def __init__(
        self,
        cfg: LossConfig,
        human: BodyModel,
        animal: BodyModel,
        class_names,
        shape_prior=None,
        human_limits=None,
        animal_limits=None,
    ) -> None:
        super().__init__()
        self.cfg = cfg
        self.human, self.animal = human, animal
        self.shape_prior = shape_prior
        self.human_limits, self.animal_limits = human_limits, animal_limits
        self.class_names = [c.lower() for c in class_names]
        prior_idx = []
        for c in self.class_names:
            if shape_prior is not None and c in shape_prior.class_names:
                prior_idx.append(shape_prior.class_index(c))
            else:
                prior_idx.append(-1)
        self.register_buffer("prior_index", torch.tensor(prior_idx))

    # ------------------------------------------------------------------------------------
    def _branch_terms(
        self,
        model,
        br: BranchOutput,
        batch,
        own: torch.Tensor,
        body: str,
        terms: dict[str, torch.Tensor],
    ) -> torch.Tensor:
        """Keypoint losses of one branch; returns the posed body output."""
        cfg = self.cfg
        b = own.shape[0]
        lids = batch["layout_id"]
        own_layouts = sorted({LAYOUT_NAMES[int(i)] for i in lids[own]})
        other_layouts = sorted({LAYOUT_NAMES[int(i)] for i in lids[~own]})
        mimic = MIMIC_LAYOUTS[body]
        need = set(own_layouts) | ({mimic} if cfg.subkeypoints and other_layouts else set())
        out, kps = project_branch(model, br, sorted(need))
        full = br.cam.new_zeros(b)
        sub = br.cam.new_zeros(b)
        gt, vis = batch["keypoints"], batch["kp_vis"]
        for lay in own_layouts:
            sel = own & (lids == LAYOUT_NAMES.index(lay))
            k = kps[lay].shape[1]
            full = torch.where(sel, _kp_err(kps[lay], gt[:, :k], vis[:, :k]), full)
        if cfg.subkeypoints:
            for lay in other_layouts:
                pairs = subkeypoint_pairs(cfg.subkeypoints, lay, mimic)
                if not len(pairs):
                    continue
                sel = ~own & (lids == LAYOUT_NAMES.index(lay))
                si, ti = list(pairs.source_index), list(pairs.target_index)
                err = _kp_err(kps[mimic][:, ti], gt[:, si], vis[:, si])
                sub = torch.where(sel, err, sub)
        terms[f"full_{body}"] = full
        terms[f"sub_from_{body}"] = sub  # sub-keypoints of the *other* class, this body
        return out

    def forward(
        self, pred: DeMROutput, batch: dict[str, torch.Tensor]
    ) -> tuple[torch.Tensor, dict[str, float]]:
        """Total loss (scalar) and a dict of its (batch-mean, weighted) components."""
        cfg = self.cfg
        alpha = batch["is_human"].bool()
        a = alpha.to(pred.logits.dtype)
        t: dict[str, torch.Tensor] = {}
        out_h = self._branch_terms(self.human, pred.human, batch, alpha, "human", t)
        out_a = self._branch_terms(self.animal, pred.animal, batch, ~alpha, "quadruped", t)
        comp: dict[str, torch.Tensor] = {}
        comp["full_h"] = cfg.full_human * (a * t["full_human"]).mean()
        comp["full_a"] = cfg.full_animal * ((1 - a) * t["full_quadruped"]).mean()
        # L_sub^h: human sample's sub-keypoints by the quadruped body, and vice versa
        comp["sub_h"] = cfg.sub * (a * t["sub_from_quadruped"]).mean()
        comp["sub_a"] = cfg.sub * ((1 - a) * t["sub_from_human"]).mean()
        comp["sil"] = cfg.silhouette * self._silhouette(out_a, pred.animal, batch, ~alpha)
        comp.update(self._priors(pred, batch, alpha))
        comp["cls"] = cfg.classification * F.cross_entropy(pred.logits, batch["class_index"])
        if cfg.joints3d or cfg.rotations3d or cfg.betas3d:
            comp.update(self._synthetic_3d(pred, out_h, out_a, batch, alpha))
        total = sum(comp.values())
        return total, {k: float(v.detach()) for k, v in comp.items()}

    # ------------------------------------------------------------------------------------
    def _silhouette(self, out_a, br: BranchOutput, batch, animal: torch.Tensor) -> torch.Tensor:
        sel = animal & batch["has_mask"].bool()
        b = animal.shape[0]
        if self.cfg.silhouette == 0 or not bool(sel.any()):
            return br.cam.new_zeros(())
        m = batch["mask"].shape[-1]
        idx = torch.nonzero(sel).squeeze(1)
        s, tr = br.cam[idx, 0], br.cam[idx, 1:]
        ndc = project_weak_perspective(out_a.vertices[idx], s, tr)
        # a degenerate camera (non-positive or runaway scale, body far outside the crop) gets
        # no silhouette term: it carries no useful gradient, and a mesh many crops wide makes
        # every outline edge span the whole mask, which is very slow to rasterise
        sane = (s > 0) & torch.isfinite(ndc).all(-1).all(-1)
        sane &= ndc.detach().abs().amax((-1, -2)) < _MAX_NDC
        if not bool(sane.any()):
            return br.cam.new_zeros(())
        idx, ndc = idx[sane], ndc[sane]
        px = (ndc + 1.0) * (m / 2.0)
        soft = soft_silhouette(px, self.animal.faces, (m, m), sigma=self.cfg.silhouette_sigma)
        loss = silhouette_iou_loss(soft, batch["mask"][idx])
        return loss.sum() / b

    def _priors(self, pred: DeMROutput, batch, alpha: torch.Tensor) -> dict[str, torch.Tensor]:
        cfg = self.cfg
        a = alpha.to(pred.logits.dtype)
        out: dict[str, torch.Tensor] = {}
        lim = pred.logits.new_zeros(())
        l2 = pred.logits.new_zeros(())
        for br, limits in ((pred.human, self.human_limits), (pred.animal, self.animal_limits)):
            aa = matrix_to_axis_angle(br.rotmats)
            if limits is not None and cfg.joint_limits:
                lim = lim + limits(aa).mean()
            l2 = l2 + (aa[:, 1:] ** 2).sum((-1, -2)).mean()
        out["limits"] = cfg.joint_limits * lim
        out["pose_l2"] = cfg.pose_l2 * l2
        out["shape_h"] = cfg.shape_human * (pred.human.betas**2).sum(-1).mean()
        betas_a = pred.animal.betas
        cls = batch["class_index"]
        pidx = self.prior_index[cls]
        if self.shape_prior is not None:
            nb = self.shape_prior.num_betas
            e_all = self.shape_prior.energy_all(betas_a[:, :nb])  # (B,C_prior)
            known = pidx >= 0
            e_own = e_all.gather(1, pidx.clamp_min(0)[:, None]).squeeze(1)
            e_own = torch.where(known, e_own, e_all.min(1).values)
            e_best = e_all.min(1).values
        else:
            e_own = e_best = (betas_a**2).sum(-1)
        out["shape_a"] = cfg.shape_animal * ((1 - a) * e_own).mean()
        out["shape_mimic"] = cfg.shape_mimic * (a * e_best).mean()
        return out

    def _synthetic_3d(self, pred, out_h, out_a, batch, alpha) -> dict[str, torch.Tensor]:
        cfg = self.cfg
        has = batch["has_3d"].bool()
        b = alpha.shape[0]
        jl = pred.logits.new_zeros(())
        rl = pred.logits.new_zeros(())
        bl = pred.logits.new_zeros(())
        for own, out, br, model in (
            (alpha, out_h, pred.human, self.human),
            (~alpha, out_a, pred.animal, self.animal),
        ):
            sel = torch.nonzero(own & has).squeeze(1)
            if sel.numel() == 0:
                continue
            nj, ns = model.num_joints, model.num_betas
            pj = out.joints[sel]
            gj = batch["gt_joints"][sel, :nj]
            pj = pj - pj[:, :1]
            gj = gj - gj[:, :1]
            jl = jl + ((pj - gj) ** 2).sum(-1).mean(-1).sum() / b
            gr = axis_angle_to_matrix(batch["gt_pose"][sel, :nj])
            rl = rl + ((br.rotmats[sel] - gr) ** 2).sum((-1, -2)).mean(-1).sum() / b
            bl = bl + ((br.betas[sel] - batch["gt_betas"][sel, :ns]) ** 2).mean(-1).sum() / b
        return {
            "joints3d": cfg.joints3d * jl,
            "rot3d": cfg.rotations3d * rl,
            "betas3d": cfg.betas3d * bl,
        }
