"""Starting hypotheses from pose exemplars: 2D→3D lifting by search over real poses.

For each image, every exemplar (:mod:`priors.exemplars`: real motion-capture poses) is seen
from a grid of viewpoints (:data:`YAW_STEPS` headings, :data:`TILTS_DEG` downward tilts),
projected orthographically, and aligned to the labelled keypoints by the weighted 2D
similarity (scale and shift) that fits best; the residual left, relative to the keypoints'
own spread, scores it. The best exemplar of each heading is a candidate, and the fitter starts
from the ``m`` best candidates whose headings lie at least :data:`MIN_HEADING_SEPARATION_DEG`
apart: the depth order of each limb and the facing come from a whole real pose that projects
like the image, instead of from the rest pose.

The search is a few batched tensor products: exemplars × viewpoints × keypoints per image
(2000 × 72 × 17 ≈ 2.4 M points, a few milliseconds an image).
"""

from __future__ import annotations

import math

import torch

from bodymodels import BodyModel
from bodymodels.rotations import axis_angle_to_matrix
from bodymodels.skeletons import SMPL_JOINT_NAMES
from fitting.camera import world_to_camera
from priors.exemplars import PoseExemplars, load_exemplars_for_model
from priors.io import DEFAULT_HUMAN_EXEMPLARS_FILE

__all__ = [
    "MIN_HEADING_SEPARATION_DEG",
    "TILTS_DEG",
    "YAW_STEPS",
    "ExemplarSearch",
    "default_exemplars",
]

#: headings searched, evenly over 360° (15° apart)
YAW_STEPS = 24
#: downward tilts of the optical axis searched, degrees (eye level to a raised camera). 40°
#: was added to (0°, 15°) for photographs taken from above: on the real COCO people the 2D
#: error fell 2.38 -> 1.82 px (a crouching baseball catcher seen from behind 10.5 -> 6.5 px, a
#: man on a low stool 4.8 -> 2.2 px), MPII unchanged; on the held-out mocap bench neutral
#: (COCO-17 / limbs regressed, seed 0: 45.1 / 44.5 -> 44.8 / 43.0 mm, seed 1: 48.7 / 51.0 ->
#: 49.1 / 52.6 mm; cameras 0-45° down: 42.7 / 45.2 -> 42.8 / 44.4 mm). A 10° grid up to 40°
#: did the same on COCO but worse on the bench's seed 1 (limbs 53.3 mm).
TILTS_DEG = (0.0, 15.0, 40.0)
#: smallest heading difference between two starts, degrees (the front/back and side
#: ambiguities are far apart in heading; neighbouring headings refine alike)
MIN_HEADING_SEPARATION_DEG = 30.0


class ExemplarSearch:
    """The exemplars of one model, their projections cached per keypoint layout.

    Args:
        model: the body model the exemplars are poses of (its joint frames).
        exemplars: the poses (:func:`priors.exemplars.load_exemplars_for_model`).
    """

    def __init__(self, model: BodyModel, exemplars: PoseExemplars) -> None:
        if len(exemplars.joint_names) != model.num_joints:
            raise ValueError(
                f"exemplars of {len(exemplars.joint_names)} joints for model {model.name!r} "
                f"of {model.num_joints}"
            )
        dt = model.v_template.dtype
        self.model = model
        self.root = axis_angle_to_matrix(torch.as_tensor(exemplars.root, dtype=torch.float64))
        self.body = torch.as_tensor(exemplars.body, dtype=dt)
        yaw = torch.arange(YAW_STEPS, dtype=torch.float64) * (2 * math.pi / YAW_STEPS)
        tilt = torch.deg2rad(torch.tensor(TILTS_DEG, dtype=torch.float64))
        self.yaw = yaw.repeat_interleave(len(tilt))  # (V,) viewpoints: yaw-major
        self.cams = world_to_camera(self.yaw, tilt.repeat(YAW_STEPS))  # (V,3,3)
        self._xy: dict[str, torch.Tensor] = {}

    def __len__(self) -> int:
        return len(self.body)

    def _projections(self, layout: str) -> torch.Tensor:
        """(V,N,K,2) orthographic camera-frame x, y of each exemplar's keypoints (pelvis at
        the origin, mean shape) from each viewpoint, metres."""
        if layout not in self._xy:
            dt = self.model.v_template.dtype
            rot = torch.cat([self.root.to(dt)[:, None], axis_angle_to_matrix(self.body)], 1)
            with torch.no_grad():
                kp, joints = self.model.keypoints(
                    layout,
                    torch.zeros(len(self), self.model.num_betas, dtype=dt),
                    rot,
                    torch.zeros(len(self), 3, dtype=dt),
                )
            kp = (kp - joints[:, :1]).double()
            xy = torch.einsum("vij,nkj->vnki", self.cams[:, :2], kp)
            self._xy[layout] = xy.float()
        return self._xy[layout]

    def scores(self, layout: str, keypoints: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
        """(B,V,N) residual of the best weighted 2D similarity from each exemplar's projection
        to the keypoints, over the keypoints' weighted spread (0: exact; 1: no better than
        their centre).

        Args:
            layout: the keypoints' layout.
            keypoints: (B,K,2) pixels.
            weights: (B,K) >= 0, 0 for unlabelled keypoints.
        """
        xy = self._projections(layout)
        q = keypoints.float()
        w = weights.float()
        tot = w.sum(-1).clamp_min(1e-9)  # (B,)
        qc = q - (w[..., None] * q).sum(1, keepdim=True) / tot[:, None, None]
        qq = (w * (qc * qc).sum(-1)).sum(-1).clamp_min(1e-9)  # (B,)
        wq = w[..., None] * qc  # (B,K,2)
        cross = torch.einsum("vnkd,bkd->bvn", xy, wq)  # the centred query absorbs p's mean
        pbar = torch.einsum("vnkd,bk->bvnd", xy, w) / tot[:, None, None, None]
        pp = torch.einsum("vnk,bk->bvn", (xy * xy).sum(-1), w) - tot[:, None, None] * (
            pbar * pbar
        ).sum(-1)
        gain = torch.where(cross > 0, cross * cross / pp.clamp_min(1e-12), torch.zeros_like(pp))
        return (1.0 - gain / qq[:, None, None]).clamp_min(0.0)

    def starts(
        self, layout: str, keypoints: torch.Tensor, weights: torch.Tensor, m: int
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The ``m`` starts of each instance.

        Args: as :meth:`scores`; ``m`` starts per instance (at most the headings searched).

        Returns:
            roots: (B,m,3,3) root rotations, camera frame.
            body: (B,m,J-1,3) local axis-angle, the model's joint frames.
            score: (B,m) their :meth:`scores`, ascending.
        """
        s = self.scores(layout, keypoints, weights)  # (B,V,N)
        b, v, n = s.shape
        per_yaw = s.reshape(b, YAW_STEPS, v // YAW_STEPS * n)
        best, arg = per_yaw.min(-1)  # (B,Y) the best viewpoint-exemplar of each heading
        m = min(m, YAW_STEPS)
        sep = int(math.ceil(MIN_HEADING_SEPARATION_DEG / (360.0 / YAW_STEPS) - 1e-9))
        picks = torch.zeros(b, m, dtype=torch.long)
        for i in range(b):
            order = torch.argsort(best[i]).tolist()
            chosen: list[int] = []
            for y in order:
                if all(min((y - c) % YAW_STEPS, (c - y) % YAW_STEPS) >= sep for c in chosen):
                    chosen.append(y)
                if len(chosen) == m:
                    break
            chosen += [y for y in order if y not in chosen][: m - len(chosen)]
            picks[i] = torch.tensor(sorted(chosen, key=lambda y: float(best[i, y])))
        flat = arg.gather(1, picks)  # (B,m) index into (tilts x exemplars)
        view = picks * (v // YAW_STEPS) + flat // n
        ex = flat % n
        dt = self.model.v_template.dtype
        roots = (self.cams[view] @ self.root[ex]).to(dt)
        return roots, self.body[ex], best.gather(1, picks)


def default_exemplars(model: BodyModel) -> PoseExemplars | None:
    """The shipped exemplars (:data:`priors.io.DEFAULT_HUMAN_EXEMPLARS_FILE`, real motion
    capture) for an SMPL-tree human (the built-in human, official SMPL files), in its joint
    frames; None for other bodies."""
    if model.body_class != "human" or tuple(model.joint_names) != tuple(SMPL_JOINT_NAMES):
        return None
    return load_exemplars_for_model(DEFAULT_HUMAN_EXEMPLARS_FILE, model)
