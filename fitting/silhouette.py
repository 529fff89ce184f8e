"""Silhouette targets on a per-instance crop grid, and the silhouette objective term.

The soft silhouette is rendered on a square grid of ``R x R`` pixels covering the instance's
bbox (enlarged by :data:`CROP_MARGIN`), not on the full image: the cost then depends on the
grid size only, and every instance gets the same resolution.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch

from fitting.render import coverage_mask, silhouette_iou_loss, soft_silhouette

__all__ = ["CROP_MARGIN", "CropGrid", "make_crop_grid", "silhouette_term", "hard_iou"]

#: The crop grid's side is this multiple of the bbox's longer side.
CROP_MARGIN = 1.25


@dataclass
class CropGrid:
    """Crop windows and their target masks.

    Attributes:
        origin: (B,2) image-pixel position of the grid's top-left corner.
        scale: (B,) grid pixels per image pixel.
        resolution: grid side ``R`` in pixels.
        target: (B,R,R) float target silhouettes in [0,1] resampled onto the grid.
    """

    origin: torch.Tensor
    scale: torch.Tensor
    resolution: int
    target: torch.Tensor

    def to_grid(self, px: torch.Tensor) -> torch.Tensor:
        """(B,N,2) image pixels -> (B,N,2) grid pixels."""
        return (px - self.origin[:, None, :]) * self.scale[:, None, None]

    def index(self, idx: torch.Tensor) -> CropGrid:
        """The grids of a subset of instances."""
        return CropGrid(self.origin[idx], self.scale[idx], self.resolution, self.target[idx])


def make_crop_grid(
    bbox: torch.Tensor, masks: list[np.ndarray], resolution: int, dtype: torch.dtype
) -> CropGrid:
    """Square crop grids around each bbox with the masks resampled onto them.

    Args:
        bbox: (B,4) (x, y, w, h) pixels.
        masks: ``B`` (H,W) bool arrays in image pixels.
        resolution: grid side ``R``.
        dtype: dtype of the returned tensors.
    """
    b = bbox.detach().cpu().double().numpy()
    side = CROP_MARGIN * np.maximum(b[:, 2], b[:, 3])
    cx, cy = b[:, 0] + b[:, 2] / 2, b[:, 1] + b[:, 3] / 2
    origin = np.stack([cx - side / 2, cy - side / 2], 1)
    scale = resolution / side
    targets = np.zeros((len(masks), resolution, resolution), np.float32)
    for i, m in enumerate(masks):
        # grid pixel centre (u+0.5) <-> image position origin + (u+0.5)/scale
        s = scale[i]
        affine = np.array([[s, 0, -origin[i, 0] * s], [0, s, -origin[i, 1] * s]])
        src = m.astype(np.float32)
        if s < 1:  # downsampling: blur to area-average first
            k = int(np.ceil(1 / s)) | 1
            src = cv2.blur(src, (k, k))
        # OpenCV puts pixel centres at integer coordinates; ours are at index + 0.5, so
        # u = s (x + 0.5 - origin) - 0.5 for source index x and grid index u
        affine[:, 2] += 0.5 * (s - 1)
        targets[i] = cv2.warpAffine(
            src,
            affine,
            (resolution, resolution),
            flags=cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=0,
        )
    dev = bbox.device
    return CropGrid(
        torch.as_tensor(origin, dtype=dtype, device=dev),
        torch.as_tensor(scale, dtype=dtype, device=dev),
        resolution,
        torch.as_tensor(targets, dtype=dtype, device=dev),
    )


def _face_mask(depth: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """(B,F) faces with all vertices in front of the camera."""
    return (depth[:, faces] > 1e-3).all(-1)


def silhouette_term(
    verts_px: torch.Tensor,
    depth: torch.Tensor,
    faces: torch.Tensor,
    grid: CropGrid,
    sigma: float,
) -> torch.Tensor:
    """Negative soft IoU (B,) of the projected mesh against the grid targets.

    Args:
        verts_px: (B,V,2) image pixels.
        depth: (B,V) camera-frame depth, metres.
        faces: (F,3).
        grid: the instances' crop grids.
        sigma: soft-silhouette blur in grid pixels.
    """
    g = grid.to_grid(verts_px)
    soft = soft_silhouette(
        g,
        faces,
        (grid.resolution, grid.resolution),
        sigma=sigma,
        face_mask=_face_mask(depth, faces),
    )
    return silhouette_iou_loss(soft, grid.target)


@torch.no_grad()
def hard_iou(
    verts_px: torch.Tensor, depth: torch.Tensor, faces: torch.Tensor, grid: CropGrid
) -> torch.Tensor:
    """(B,) IoU of the hard-rasterised mesh and the target (> 0.5) on the crop grid."""
    g = grid.to_grid(verts_px)
    cov = coverage_mask(
        g, faces, (grid.resolution, grid.resolution), face_mask=_face_mask(depth, faces)
    )
    tgt = grid.target > 0.5
    inter = (cov & tgt).flatten(1).sum(1).double()
    union = (cov | tgt).flatten(1).sum(1).double()
    return torch.where(union > 0, inter / union.clamp_min(1), torch.ones_like(union))
