"""Cameras: perspective (the fitter's) and weak-perspective (the regressor's), as pure functions.

Frames (the one place they are defined for :mod:`fitting`):

- **Camera frame**: metres, +X right, +Y down, +Z forward (the optical axis), origin at the
  camera centre. Bodies are placed in it by a root rotation and a translation.
- **Image frame**: pixels, +x right, +y down; pixel ``(i, j)`` (row, column) covers
  ``[j, j+1) x [i, i+1)``, so its centre is at ``(j + 0.5, i + 0.5)``. The principal point
  defaults to the image centre ``(W/2, H/2)``.
- **Normalised crop frame** (weak perspective, HMR/SPIN): a square crop of side ``crop_size``
  pixels maps to ``[-1, 1]^2``; a point ``X`` projects to ``s * (X_xy + t)``.

The body frame (+Y up, facing +Z) differs from the camera frame by a 180° turn about X, which
:data:`BODY_TO_CAMERA` records: a body with root rotation ``BODY_TO_CAMERA`` stands upright in
the image and faces the camera.
"""

from __future__ import annotations

import math

import torch

__all__ = [
    "BODY_TO_CAMERA",
    "DEFAULT_FOCAL_FACTOR",
    "default_focal",
    "project_perspective",
    "project_weak_perspective",
    "weak_perspective_to_translation",
    "translation_to_weak_perspective",
    "world_to_camera",
]

#: Rotation taking the body frame (Y up, facing +Z) to an upright body facing the camera.
BODY_TO_CAMERA = torch.tensor([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])

#: Default focal length in units of the longer image side: f = 1.5·max(H, W), a horizontal
#: field of view of about 37° (a normal lens); the fitter can optimise it.
DEFAULT_FOCAL_FACTOR = 1.5


def default_focal(height: torch.Tensor | float, width: torch.Tensor | float) -> torch.Tensor:
    """Focal length in pixels for images of the given size (scalars or (B,) tensors)."""
    h = torch.as_tensor(height, dtype=torch.float64)
    w = torch.as_tensor(width, dtype=torch.float64)
    return DEFAULT_FOCAL_FACTOR * torch.maximum(h, w)


def project_perspective(
    points: torch.Tensor, focal: torch.Tensor, principal: torch.Tensor, min_depth: float = 1e-3
) -> tuple[torch.Tensor, torch.Tensor]:
    """Pinhole projection.

    Args:
        points: (B,N,3) camera-frame points, metres.
        focal: (B,) or (B,2) focal length in pixels (fx, fy).
        principal: (B,2) principal point in pixels.
        min_depth: depths are clamped to at least this (metres) to keep gradients finite for
            points behind the camera.

    Returns:
        pixels (B,N,2) and depth (B,N) in metres (unclamped).
    """
    depth = points[..., 2]
    z = depth.clamp_min(min_depth)
    f = focal if focal.dim() == 2 else focal[:, None].expand(-1, 2)
    px = points[..., :2] / z[..., None] * f[:, None, :] + principal[:, None, :]
    return px, depth


def project_weak_perspective(
    points: torch.Tensor, scale: torch.Tensor, trans: torch.Tensor
) -> torch.Tensor:
    """Weak-perspective projection into the normalised crop frame.

    Args:
        points: (B,N,3) camera-frame points, metres.
        scale: (B,) crop-normalised scale ``s``.
        trans: (B,2) translation ``t`` (metres, added before scaling).

    Returns:
        (B,N,2) normalised crop coordinates in ``[-1, 1]`` for points inside the crop.
    """
    return scale[:, None, None] * (points[..., :2] + trans[:, None, :])


def weak_perspective_to_translation(
    scale: torch.Tensor, trans: torch.Tensor, focal: torch.Tensor, crop_size: float
) -> torch.Tensor:
    """Perspective translation equivalent to a weak-perspective camera (SPIN's conversion).

    A crop of ``crop_size`` pixels and focal ``focal`` pixels sees an object of scale ``s`` at
    depth ``t_z = 2 f / (crop_size · s)``.

    Args:
        scale: (B,) weak-perspective scale.
        trans: (B,2) weak-perspective translation, metres.
        focal: (B,) focal length, pixels, for the crop.
        crop_size: crop side, pixels.

    Returns:
        (B,3) camera-frame translation, metres, with the crop centre on the optical axis.
    """
    tz = 2.0 * focal / (crop_size * scale.clamp_min(1e-6))
    return torch.cat([trans, tz[:, None]], dim=-1)


def translation_to_weak_perspective(
    transl: torch.Tensor, focal: torch.Tensor, crop_size: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Inverse of :func:`weak_perspective_to_translation`: (B,3) -> scale (B,), trans (B,2)."""
    scale = 2.0 * focal / (crop_size * transl[:, 2].clamp_min(1e-6))
    return scale, transl[:, :2]


def fov_to_focal(fov_deg: float, size_px: float) -> float:
    """Focal length in pixels for a field of view (degrees) across ``size_px`` pixels."""
    return 0.5 * size_px / math.tan(math.radians(fov_deg) / 2)


def world_to_camera(yaw: torch.Tensor, tilt: torch.Tensor) -> torch.Tensor:
    """(N,3,3) rotations from the world frame (+Y up) to the camera frame (+X right, +Y down,
    +Z forward) of a camera at heading ``yaw`` (N,) radians about the vertical, its optical
    axis tilted down by ``tilt`` (N,) radians."""
    fwd = torch.stack(
        [torch.sin(yaw) * torch.cos(tilt), -torch.sin(tilt), torch.cos(yaw) * torch.cos(tilt)], -1
    )
    down = fwd.new_tensor([0.0, -1.0, 0.0]).expand_as(fwd)
    right = torch.nn.functional.normalize(torch.cross(down, fwd, dim=-1), dim=-1)
    cam_down = torch.cross(fwd, right, dim=-1)
    return torch.stack([right, cam_down, fwd], dim=1)
