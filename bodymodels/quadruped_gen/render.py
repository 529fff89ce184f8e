"""Small software renderer for the documentation pictures (numpy + OpenCV).

Orthographic projection, faces painted back to front (depth-sorted), Lambert shading with a
headlight-ish key light, 2x supersampling.
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["VIEWS", "render_mesh", "label", "grid"]

#: view name -> rotation (rows: image right, image up, toward the viewer) in the body frame.
VIEWS = {
    # camera on the animal's left (+X) looking at it: the head (+Z) points to image left
    "side": np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]]),
    # camera in front (+Z) looking back: the animal's left (+X) appears on image right
    "front": np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]),
    "three_quarter": None,  # filled below
}
_c, _s = np.cos(np.radians(-35)), np.sin(np.radians(-35))
_yaw = np.array([[_c, 0, _s], [0, 1, 0], [-_s, 0, _c]])  # turn the body about +Y
_e = np.radians(18)
_pitch = np.array([[1, 0, 0], [0, np.cos(_e), -np.sin(_e)], [0, np.sin(_e), np.cos(_e)]])
#: seen from the front-left and a little above
VIEWS["three_quarter"] = _pitch @ VIEWS["side"] @ _yaw


def render_mesh(
    vertices: np.ndarray,
    faces: np.ndarray,
    view: str | np.ndarray = "side",
    size: tuple[int, int] = (320, 320),
    scale: float | None = None,
    center: np.ndarray | None = None,
    color: tuple[float, float, float] = (0.80, 0.62, 0.45),
    points: np.ndarray | None = None,
    point_color: tuple[int, int, int] = (200, 30, 30),
) -> np.ndarray:
    """Render a mesh to an (H,W,3) uint8 RGB image on white.

    Args:
        vertices: (V,3) metres, body frame.
        faces: (F,3) outward-oriented triangles.
        view: a :data:`VIEWS` name or a (3,3) rotation (rows: right, up, toward viewer).
        size: (H, W) pixels.
        scale: pixels per metre (default: fit the mesh with a margin).
        center: (3,) body-frame point at the image centre (default: bounding-box centre).
        color: base RGB colour in [0,1].
        points: optional (P,3) points drawn as dots on top.
        point_color: dot colour, RGB.
    """
    rot = VIEWS[view] if isinstance(view, str) else np.asarray(view)
    h, w = size
    ss = 2
    cam = vertices @ rot.T
    if center is None:
        center_c = 0.5 * (cam.min(0) + cam.max(0))
    else:
        center_c = np.asarray(center) @ rot.T
    if scale is None:
        ext = cam.max(0) - cam.min(0)
        scale = 0.88 * min(w / max(ext[0], 1e-6), h / max(ext[1], 1e-6))
    px = np.empty((len(cam), 2))
    px[:, 0] = (cam[:, 0] - center_c[0]) * scale * ss + w * ss / 2
    px[:, 1] = -(cam[:, 1] - center_c[1]) * scale * ss + h * ss / 2
    img = np.full((h * ss, w * ss, 3), 255, dtype=np.uint8)
    tri = cam[faces]
    nrm = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True) + 1e-12
    front = nrm[:, 2] > 0
    light = np.array([0.35, 0.55, 0.76])
    light /= np.linalg.norm(light)
    shade = 0.28 + 0.72 * np.clip(nrm @ light, 0.0, 1.0)
    depth = tri[:, :, 2].mean(1)
    order = np.argsort(depth)
    base = np.array(color) * 255.0
    pts_all = np.round(px * 4).astype(np.int32)  # 2 fractional bits for cv2 shift
    for fi in order:
        if not front[fi]:
            continue
        col = tuple(float(c) for c in np.clip(base * shade[fi], 0, 255))
        cv2.fillConvexPoly(img, pts_all[faces[fi]], col, lineType=cv2.LINE_AA, shift=2)
    if points is not None:
        pc = np.asarray(points) @ rot.T
        for p in pc:
            x = int((p[0] - center_c[0]) * scale * ss + w * ss / 2)
            y = int(-(p[1] - center_c[1]) * scale * ss + h * ss / 2)
            cv2.circle(img, (x, y), 3 * ss, point_color, -1, lineType=cv2.LINE_AA)
    return cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)


def label(img: np.ndarray, text: str, scale: float = 0.5) -> np.ndarray:
    """Write ``text`` in the top-left corner (returns a copy)."""
    out = img.copy()
    cv2.putText(out, text, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, scale, (20, 20, 20), 1, cv2.LINE_AA)
    return out


def grid(rows: list[list[np.ndarray]]) -> np.ndarray:
    """Tile equally sized images into one picture."""
    return np.concatenate([np.concatenate(r, axis=1) for r in rows], axis=0)
