"""Silhouette targets on a per-instance crop grid, and the silhouette objective terms.

The soft silhouette is rendered on a square grid of ``R x R`` pixels covering the instance's
bbox (enlarged by :data:`CROP_MARGIN`), not on the full image: the cost then depends on the
grid size only, and every instance gets the same resolution.

Two terms compare the mesh with the target mask:

- :func:`silhouette_term`, the paper's negative soft IoU. Its gradient lives within a few blur
  widths of the rendered outline, so a thin part that lies wholly outside its mask region (a
  tail fitted hanging down while the mask's tail curls up) gets no pull towards it.
- :func:`outline_term`, a one-sided chamfer distance from the mask's outline to the mesh: each
  of :data:`OUTLINE_POINTS` points along the target's outer contour is charged its robust
  squared distance to the nearest projected vertex. Uncovered mask regions then cost in
  proportion to how far the mesh is from them, which is what lets the fitter find tails
  (held-out tail-end PCK@0.15 over 100 synthetic dogs 0.32 -> 0.66, ``bench/bench_fit.py``).
  The other direction (mesh outside the mask) is left to the IoU term.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch

from fitting.objective import gmof
from fitting.render import coverage_mask, silhouette_iou_loss, soft_silhouette

__all__ = [
    "BORDER_PX",
    "CROP_MARGIN",
    "OUTLINE_POINTS",
    "CropGrid",
    "make_crop_grid",
    "mask_outline",
    "nearest_vertex_in_grid",
    "outline_term",
    "silhouette_term",
    "hard_iou",
]

#: The crop grid's side is this multiple of the bbox's longer side.
CROP_MARGIN = 1.25
#: Points sampled along each target mask's outline for :func:`outline_term`.
OUTLINE_POINTS = 256
#: A mask with pixels within this many image pixels of an image border touches it: the body
#: may go on beyond it (:attr:`CropGrid.known`).
BORDER_PX = 2


@dataclass
class CropGrid:
    """Crop windows and their target masks.

    Attributes:
        origin: (B,2) image-pixel position of the grid's top-left corner.
        scale: (B,) grid pixels per image pixel.
        resolution: grid side ``R`` in pixels.
        target: (B,R,R) float target silhouettes in [0,1] resampled onto the grid.
        outline: (B,P,2) points along each target's outer contour, grid pixels (x right,
            y down, pixel ``(u, v)`` centred at ``(u + 0.5, v + 0.5)``); see :func:`mask_outline`.
        outline_valid: (B,) bool, False where the target has no outline (empty on the grid).
        known: (B,R,R) float, 1 where the grid pixel's mask value is known, 0 where not, or
            None (known everywhere). Beyond an image border that the mask touches (within
            :data:`BORDER_PX` pixels) the mask is unknown, not empty: a body cut by the border
            goes on outside it, so the silhouette terms count only the known pixels and the
            outline leaves out the mask's edge along that border (not the body's outline).
            Beyond a border the mask does not reach, nothing of the body can be (it would
            have to cross the border), so those pixels are known background.
    """

    origin: torch.Tensor
    scale: torch.Tensor
    resolution: int
    target: torch.Tensor
    outline: torch.Tensor
    outline_valid: torch.Tensor
    known: torch.Tensor | None = None

    def to_grid(self, px: torch.Tensor) -> torch.Tensor:
        """(B,N,2) image pixels -> (B,N,2) grid pixels."""
        return (px - self.origin[:, None, :]) * self.scale[:, None, None]

    def index(self, idx: torch.Tensor) -> CropGrid:
        """The grids of a subset of instances."""
        return CropGrid(
            self.origin[idx],
            self.scale[idx],
            self.resolution,
            self.target[idx],
            self.outline[idx],
            self.outline_valid[idx],
            None if self.known is None else self.known[idx],
        )


def mask_outline(mask: np.ndarray, n: int, keep: np.ndarray | None = None) -> np.ndarray:
    """(n,2) points along the outer contours of a binary mask, or (0,2) for an empty one.

    The contours are OpenCV's external boundaries (every boundary pixel, 8-connected), joined,
    and ``n`` of their pixels are taken at evenly spaced positions along them (repeating pixels
    when there are fewer than ``n``).

    Args:
        mask: (H,W) bool.
        n: number of points.
        keep: (H,W) bool or None: only boundary pixels where it is True count (e.g. away from
            the image border, where the mask's edge is the border's, not the object's).

    Returns:
        pixel centres ``(x + 0.5, y + 0.5)`` of the chosen boundary pixels, float64.
    """
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not contours:
        return np.zeros((0, 2))
    pix = np.concatenate([c[:, 0, :] for c in contours], axis=0)
    if keep is not None:
        pix = pix[keep[pix[:, 1], pix[:, 0]]]
        if not len(pix):
            return np.zeros((0, 2))
    pts = pix.astype(np.float64) + 0.5
    return pts[np.linspace(0, len(pts) - 1, n).round().astype(np.int64)]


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
    known = np.ones(targets.shape, dtype=bool)
    away = np.ones(targets.shape, dtype=bool)  # outline points allowed (off touched borders)
    centres = np.arange(resolution) + 0.5
    for i, m in enumerate(masks):
        # grid column / row centres in image pixels; outline points within 2 grid pixels of
        # a touched border go too
        xy = (origin[i, 0] + centres / scale[i], origin[i, 1] + centres / scale[i])
        known[i], away[i] = _beyond_touched_borders(m, xy, BORDER_PX + 2.0 / scale[i])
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
    outline = np.zeros((len(masks), OUTLINE_POINTS, 2))
    valid = np.zeros(len(masks), dtype=bool)
    for i, t in enumerate(targets):
        pts = mask_outline(t > 0.5, OUTLINE_POINTS, keep=away[i])
        if len(pts):
            outline[i], valid[i] = pts, True
    dev = bbox.device
    return CropGrid(
        torch.as_tensor(origin, dtype=dtype, device=dev),
        torch.as_tensor(scale, dtype=dtype, device=dev),
        resolution,
        torch.as_tensor(targets, dtype=dtype, device=dev),
        torch.as_tensor(outline, dtype=dtype, device=dev),
        torch.as_tensor(valid, device=dev),
        torch.as_tensor(known, dtype=dtype, device=dev),
    )


def _beyond_touched_borders(
    mask: np.ndarray, xy: tuple[np.ndarray, np.ndarray], margin: float
) -> tuple[np.ndarray, np.ndarray]:
    """For a grid whose column and row centres lie at image positions ``xy`` (x (R,), y (R,)
    pixels): (R,R) bool ``known``, False beyond each image border that ``mask`` (H,W) touches
    (within :data:`BORDER_PX`), and ``away``, False within ``margin`` pixels of such a border
    or beyond it."""
    h, w = mask.shape
    b = BORDER_PX
    cut = [np.zeros(len(xy[0]), bool), np.zeros(len(xy[1]), bool)]  # per axis: x, y
    near = [np.zeros(len(xy[0]), bool), np.zeros(len(xy[1]), bool)]
    for axis, size, low_side, high_side in (
        (0, w, mask[:, :b], mask[:, w - b :]),
        (1, h, mask[:b], mask[h - b :]),
    ):
        c = xy[axis]
        if low_side.any():
            cut[axis] |= c < 0
            near[axis] |= c < margin
        if high_side.any():
            cut[axis] |= c > size
            near[axis] |= c > size - margin
    known = ~(cut[1][:, None] | cut[0][None, :])
    away = ~(near[1][:, None] | near[0][None, :])
    return known, away


def _face_mask(depth: torch.Tensor, faces: torch.Tensor) -> torch.Tensor | None:
    """(B,F) faces with all vertices in front of the camera; None (every face) when every
    vertex is (the usual case, without gathering the faces' depths)."""
    front = depth > 1e-3
    if bool(front.all()):
        return None
    return front[:, faces].all(-1)


def silhouette_term(
    verts_px: torch.Tensor,
    depth: torch.Tensor,
    faces: torch.Tensor,
    grid: CropGrid,
    sigma: float,
) -> torch.Tensor:
    """Negative soft IoU (B,) of the projected mesh against the grid targets, over the grid
    pixels whose mask value is known (``grid.known``).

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
    return silhouette_iou_loss(soft, grid.target, grid.known)


def nearest_vertex_in_grid(
    points: torch.Tensor, verts: torch.Tensor, usable: torch.Tensor, resolution: int
) -> torch.Tensor:
    """(B,P) index of a vertex nearest to each point, to within about a grid pixel.

    Each instance's usable vertices are binned into the pixels of the grid extended by
    ``R/4`` on every side (vertices farther out go to its border pixels), and OpenCV's
    labelled distance transform gives every pixel its nearest occupied pixel: ``O(V + R²)``
    per instance instead of the ``O(P V)`` of exact distances (10x faster for 256 points and a
    3.7k-vertex mesh). The chosen vertex is at most ~2 px farther than the nearest one (when
    the vertices lie within the extended grid). Instances without usable vertices get 0.

    Args:
        points: (B,P,2) grid pixels (x right, y down).
        verts: (B,V,2) grid pixels.
        usable: (B,V) bool, vertices that may be chosen (non-finite ones never are).
        resolution: grid side ``R``.
    """
    b, p = points.shape[:2]
    pad = resolution // 4
    side = resolution + 2 * pad
    out = np.zeros((b, p), dtype=np.int64)
    finite = torch.isfinite(verts.detach()).all(-1)
    vi = (verts.detach().nan_to_num(0.0, 0.0, 0.0) + pad).floor().clamp(0, side - 1)
    vi = vi.long().cpu().numpy()
    pi = (points.detach() + pad).floor().clamp(0, side - 1).long().cpu().numpy()
    ok = (usable & finite).cpu().numpy()
    for i in range(b):
        ids = np.flatnonzero(ok[i])
        if not len(ids):
            continue
        owner = np.full((side, side), -1, dtype=np.int64)
        owner[vi[i, ids, 1], vi[i, ids, 0]] = ids  # one vertex per occupied pixel
        _, labels = cv2.distanceTransformWithLabels(
            (owner < 0).astype(np.uint8), cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL
        )
        zy, zx = vi[i, ids, 1], vi[i, ids, 0]  # the occupied pixels (some more than once)
        vertex_of_label = np.zeros(int(labels.max()) + 1, dtype=np.int64)
        vertex_of_label[labels[zy, zx]] = owner[zy, zx]
        out[i] = vertex_of_label[labels[pi[i, :, 1], pi[i, :, 0]]]
    return torch.as_tensor(out, device=points.device)


def outline_term(
    verts_px: torch.Tensor, depth: torch.Tensor, grid: CropGrid, sigma: float
) -> torch.Tensor:
    """One-sided chamfer distance (B,) from each target's outline to the projected mesh.

    ``mean_p ρ(|o_p - g_n(p)|²) / s²`` with ``o_p`` the outline points, ``g_n(p)`` the
    projected vertex nearest to ``o_p`` (:func:`nearest_vertex_in_grid`, found without
    gradient; the gradient is that of the chosen vertex, as for an exact minimum), both in grid
    pixels, and ``ρ`` Geman–McClure with scale ``s = sigma · R``. The value lies in [0, 1): ≈
    mean squared distance / s² for near points, → 1 for far ones. Vertices at or behind the
    camera are never chosen. Instances without an outline (``grid.outline_valid`` False) give 0.

    Args:
        verts_px: (B,V,2) projected vertices, image pixels.
        depth: (B,V) camera-frame depth, metres.
        grid: the instances' crop grids (outline points, resolution ``R``).
        sigma: robust scale as a fraction of the grid side.
    """
    g = grid.to_grid(verts_px)
    pts = grid.outline.to(g.dtype)
    b, p = pts.shape[:2]
    nearest = nearest_vertex_in_grid(pts, g, depth > 1e-3, grid.resolution)
    near = g.gather(1, nearest[..., None].expand(b, p, 2))
    s = sigma * grid.resolution
    rho = gmof(((pts - near) ** 2).sum(-1), s) / (s * s)
    return torch.where(grid.outline_valid, rho.mean(-1), torch.zeros_like(rho[:, 0]))


@torch.no_grad()
def hard_iou(
    verts_px: torch.Tensor, depth: torch.Tensor, faces: torch.Tensor, grid: CropGrid
) -> torch.Tensor:
    """(B,) IoU of the hard-rasterised mesh and the target (> 0.5) on the crop grid, over the
    grid pixels whose mask value is known (``grid.known`` > 0.5)."""
    g = grid.to_grid(verts_px)
    cov = coverage_mask(
        g, faces, (grid.resolution, grid.resolution), face_mask=_face_mask(depth, faces)
    )
    tgt = grid.target > 0.5
    if grid.known is not None:
        cov = cov & (grid.known > 0.5)
    inter = (cov & tgt).flatten(1).sum(1).double()
    union = (cov | tgt).flatten(1).sum(1).double()
    return torch.where(union > 0, inter / union.clamp_min(1), torch.ones_like(union))
