"""Overlay pictures of a fit: image, mesh, keypoints (observed vs fitted), silhouette contour."""

from __future__ import annotations

import cv2
import numpy as np

from bodymodels.layouts import get_layout
from fitting.render import shade_overlay

__all__ = ["draw_overlay"]

_GT = (40, 220, 40)  # observed keypoints (RGB)
_FIT = (230, 40, 40)  # fitted keypoints
_HOLD = (40, 120, 255)  # held-out observed keypoints
_MASK = (255, 230, 0)  # silhouette contour


def draw_overlay(
    image_rgb: np.ndarray,
    verts_px: np.ndarray,
    depth: np.ndarray,
    verts_cam: np.ndarray,
    faces: np.ndarray,
    layout: str,
    kp_obs: np.ndarray,
    conf_obs: np.ndarray,
    kp_fit: np.ndarray,
    holdout: np.ndarray | None = None,
    mask: np.ndarray | None = None,
    color: tuple[float, float, float] = (0.95, 0.75, 0.3),
) -> np.ndarray:
    """Draw one fit over its image.

    Args:
        image_rgb: (H,W,3) uint8.
        verts_px: (V,2) projected vertices, image pixels; ``depth`` (V,) metres;
            ``verts_cam`` (V,3) camera frame (for shading); ``faces`` (F,3).
        layout: keypoint layout (skeleton edges).
        kp_obs, conf_obs: (K,2) observed keypoints and (K,) confidences.
        kp_fit: (K,2) fitted keypoints, pixels (NaN: not defined by the model, not drawn).
        holdout: (K,) bool, keypoints left out of the objective (drawn in blue).
        mask: optional (H,W) bool silhouette (its contour is drawn).

    Returns:
        (H,W,3) uint8 RGB picture.
    """
    out = shade_overlay(image_rgb, verts_px, depth, faces, verts_cam, color=color, alpha=0.6)
    out = np.ascontiguousarray(out)
    h, w = out.shape[:2]
    r = max(2, int(round(max(h, w) / 200)))
    if mask is not None and mask.any():
        cs, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(out, cs, -1, _MASK, max(1, r // 2))
    lay = get_layout(layout)
    hold = np.zeros(len(conf_obs), bool) if holdout is None else holdout
    shift = 4  # cv2 fixed-point subpixel drawing; our pixel centres sit at index + 0.5

    def pt(p):
        return tuple(int(round((c - 0.5) * (1 << shift))) for c in p)

    fitted = np.isfinite(kp_fit).all(-1)  # NaN: a keypoint the model does not define
    for a, b in lay.skeleton:
        if conf_obs[a] > 0 and conf_obs[b] > 0 and fitted[a] and fitted[b]:
            cv2.line(out, pt(kp_fit[a]), pt(kp_fit[b]), _FIT, max(1, r // 2), cv2.LINE_AA, shift)
    for k in range(len(conf_obs)):
        if conf_obs[k] <= 0 or not np.all(np.isfinite(kp_obs[k])):
            continue
        if fitted[k]:
            cv2.line(out, pt(kp_obs[k]), pt(kp_fit[k]), (255, 255, 255), 1, cv2.LINE_AA, shift)
        cv2.circle(
            out, pt(kp_obs[k]), r * (1 << shift), _HOLD if hold[k] else _GT, -1, cv2.LINE_AA, shift
        )
        if fitted[k]:
            cv2.circle(out, pt(kp_fit[k]), r * (1 << shift), _FIT, 1, cv2.LINE_AA, shift)
    return out
