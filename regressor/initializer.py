"""Learned initialisation for the fitter: the DeMR regressor's class probabilities and both
bodies, converted to the fitter's perspective camera (``fitting.problem.BodyParams``).

Conversion (per instance): the network sees a square crop of side ``L`` px centred at
``(cx, cy)``. Its weak-perspective camera ``(s, tx, ty)`` is that of a virtual camera looking
at the crop centre; that camera is the image camera (focal ``F = focal_factor * max(H, W)``,
principal point at the image centre) rotated by ``R_crop``, the smallest rotation taking the
optical axis to the ray through the crop centre, with focal ``F_eff = F / cos(angle)``. So
``t_virtual = weak_perspective_to_translation(s, t, F_eff, L)`` and, in the camera frame,
``transl = R_crop t_virtual`` and ``root = R_crop root_virtual``.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from bodymodels.rotations import matrix_to_axis_angle
from fitting.camera import DEFAULT_FOCAL_FACTOR, weak_perspective_to_translation
from fitting.problem import BodyParams
from regressor.data import crop_geometry, crop_image
from regressor.model import BranchOutput, is_human_class

__all__ = [
    "DEFAULT_CHECKPOINT",
    "RegressorPrediction",
    "RegressorInitializer",
    "crop_rotation",
    "branch_to_camera",
]

log = logging.getLogger(__name__)

#: the shipped compact regressor
DEFAULT_CHECKPOINT = Path(__file__).resolve().parent / "data" / "demr_regressor_small.pt"


@dataclass
class RegressorPrediction:
    """The regressor's output for one instance.

    Attributes:
        class_names: (C,) the network's classes.
        class_probs: (C,) probabilities.
        class_name: the most probable class.
        body_class: ``"human"`` or ``"quadruped"`` by the summed class probabilities.
        human: BodyParams of one human body (batch 1), camera frame.
        quadruped: BodyParams of one quadruped body (batch 1), camera frame.
    """

    class_names: tuple[str, ...]
    class_probs: torch.Tensor
    class_name: str
    body_class: str
    human: BodyParams
    quadruped: BodyParams

    def params_for(self, body_class: str) -> BodyParams:
        """The body of ``body_class`` (``"human"`` / ``"quadruped"``)."""
        if body_class not in ("human", "quadruped"):
            raise ValueError(f"body_class must be 'human' or 'quadruped', got {body_class!r}")
        return self.human if body_class == "human" else self.quadruped


def crop_rotation(
    centre_px: torch.Tensor, principal: torch.Tensor, focal: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Rotation from a virtual camera looking at the crop centre to the image camera.

    Args:
        centre_px: (B,2) crop centres, pixels; principal: (B,2) pixels; focal: (B,) pixels.

    Returns:
        ``R`` (B,3,3) with ``R @ (0,0,1) = ray direction``, and ``F_eff`` (B,) = focal * |ray|.
    """
    ray = torch.cat([(centre_px - principal) / focal[:, None], torch.ones_like(focal)[:, None]], -1)
    norm = ray.norm(dim=-1)
    d = ray / norm[:, None]
    z = torch.zeros_like(d)
    z[:, 2] = 1.0
    axis = torch.linalg.cross(z, d)
    sin = axis.norm(dim=-1).clamp_min(1e-12)
    angle = torch.atan2(sin, d[:, 2])
    aa = axis / sin[:, None] * angle[:, None]
    aa = torch.where((axis.norm(dim=-1) > 1e-12)[:, None], aa, torch.zeros_like(aa))
    from bodymodels.rotations import axis_angle_to_matrix

    return axis_angle_to_matrix(aa), focal * norm


def branch_to_camera(
    br: BranchOutput,
    centre_px: torch.Tensor,
    side_px: torch.Tensor,
    image_size: torch.Tensor,
    focal: torch.Tensor,
    root_joint: torch.Tensor,
) -> BodyParams:
    """Convert one branch's crop-frame prediction to the image camera.

    Args:
        br: (B,...) branch output (root in the crop camera frame, weak-perspective camera).
        centre_px: (B,2) crop centres; side_px: (B,) crop sides, pixels.
        image_size: (B,2) (H, W); focal: (B,) pixels.
        root_joint: (B,3) rest position of the root joint for ``br.betas`` (the root rotation
            turns the body about it, so rotating the whole body by ``R_crop`` also moves the
            translation by ``R_crop j0 - j0``).
    """
    dt = torch.float64
    principal = torch.stack([image_size[:, 1], image_size[:, 0]], -1).to(dt) / 2
    rot, f_eff = crop_rotation(centre_px.to(dt), principal, focal.to(dt))
    s, t = br.cam[:, 0].to(dt), br.cam[:, 1:].to(dt)
    tv = (
        torch.stack(
            [
                weak_perspective_to_translation(
                    s[i : i + 1], t[i : i + 1], f_eff[i : i + 1], float(side_px[i])
                )[0]
                for i in range(s.shape[0])
            ]
        )
        if s.shape[0]
        else t.new_zeros(0, 3)
    )
    j0 = root_joint.to(dt)
    transl = (rot @ (tv + j0)[..., None])[..., 0] - j0
    rotmats = br.rotmats.to(dt).clone()
    rotmats[:, 0] = rot @ rotmats[:, 0]
    pose = matrix_to_axis_angle(rotmats)
    return BodyParams(br.betas.to(dt).clone(), pose, transl, focal.to(dt).clone())


class RegressorInitializer:
    """Run a trained DeMR regressor to initialise the fitter.

    Args:
        checkpoint_path: checkpoint (full or compact); None: the shipped default
            (:data:`DEFAULT_CHECKPOINT`).
        device: torch device.
        focal_factor: focal length as a multiple of the longer image side (the fitter's
            ``FitConfig.focal_factor``).
        crop_scale: crop side / bbox side; None: the value the network was trained with.
        batch_size: crops per forward pass.
    """

    def __init__(
        self,
        checkpoint_path: str | Path | None = None,
        device: str = "cpu",
        focal_factor: float = DEFAULT_FOCAL_FACTOR,
        crop_scale: float | None = None,
        batch_size: int = 32,
    ) -> None:
        from regressor.train import load_checkpoint, load_regressor

        path = Path(checkpoint_path) if checkpoint_path is not None else DEFAULT_CHECKPOINT
        if not path.is_file():
            raise FileNotFoundError(f"regressor checkpoint {path} not found")
        self.net, self.cfg, self.human_model, self.quadruped_model = load_regressor(path, device)
        if crop_scale is None:
            data = load_checkpoint(path)["config"].get("data", {})
            crop_scale = float(data.get("crop_scale", 1.2))
        self.crop_scale = crop_scale
        self.focal_factor = focal_factor
        self.device = device
        self.batch_size = batch_size
        self.path = path

    @property
    def class_names(self) -> tuple[str, ...]:
        """The network's classes."""
        return tuple(self.cfg.class_names)

    def predict(self, instances: Sequence) -> list[RegressorPrediction]:
        """Predictions for ``fitting.readers.Instance`` records (images read from disk; an
        instance without a box uses the whole image)."""
        images, boxes, sizes = [], [], []
        for inst in instances:
            img = inst.load_image()
            h, w = img.shape[:2]
            images.append(img)
            boxes.append(inst.bbox if inst.bbox is not None else (0.0, 0.0, float(w), float(h)))
            sizes.append((h, w))
        return self.predict_images(images, boxes, sizes)

    @staticmethod
    def _root_joint(model, betas: torch.Tensor) -> torch.Tensor:
        """(B,3) rest root-joint position of ``model`` for ``betas``."""
        return model(betas.to(model.v_template.dtype)).joints[:, 0]

    @torch.no_grad()
    def predict_images(
        self,
        images: Sequence[np.ndarray],
        bboxes: Sequence[Sequence[float]],
        image_sizes: Sequence[tuple[int, int]] | None = None,
    ) -> list[RegressorPrediction]:
        """Predictions for images with one box each.

        Args:
            images: (H,W,3) uint8 RGB arrays.
            bboxes: (x, y, w, h) pixel boxes, one per image.
            image_sizes: (H, W) per image (default: the arrays' sizes).
        """
        if len(bboxes) != len(images):
            raise ValueError(f"{len(images)} images but {len(bboxes)} boxes")
        sizes = [tuple(im.shape[:2]) for im in images] if image_sizes is None else image_sizes
        res: list[RegressorPrediction] = []
        s = self.cfg.input_size
        for start in range(0, len(images), self.batch_size):
            sl = slice(start, start + self.batch_size)
            geo = [crop_geometry(b, self.crop_scale) for b in bboxes[sl]]
            crops = np.stack(
                [
                    crop_image(np.asarray(im), cx, cy, side, s)
                    for im, (cx, cy, side) in zip(images[sl], geo, strict=True)
                ]
            )
            x = torch.from_numpy(crops).permute(0, 3, 1, 2).float().div(255).to(self.device)
            out = self.net(x)
            probs = out.logits.softmax(-1).double().cpu()
            centre = torch.tensor([[g[0], g[1]] for g in geo], dtype=torch.float64)
            side = torch.tensor([g[2] for g in geo], dtype=torch.float64)
            hw = torch.tensor([list(z) for z in sizes[sl]], dtype=torch.float64)
            focal = self.focal_factor * hw.max(-1).values
            cpu = {
                k: BranchOutput(b.rotmats.cpu(), b.betas.cpu(), b.cam.cpu())
                for k, b in (("h", out.human), ("a", out.animal))
            }
            hum = branch_to_camera(
                cpu["h"],
                centre,
                side,
                hw,
                focal,
                self._root_joint(self.human_model, cpu["h"].betas),
            )
            quad = branch_to_camera(
                cpu["a"],
                centre,
                side,
                hw,
                focal,
                self._root_joint(self.quadruped_model, cpu["a"].betas),
            )
            mask_h = torch.tensor([is_human_class(c) for c in self.class_names])
            for i in range(probs.shape[0]):
                p = probs[i]
                ph = float(p[mask_h].sum())
                res.append(
                    RegressorPrediction(
                        self.class_names,
                        p,
                        self.class_names[int(p.argmax())],
                        "human" if ph >= 0.5 else "quadruped",
                        hum.index(slice(i, i + 1)),
                        quad.index(slice(i, i + 1)),
                    )
                )
        return res
