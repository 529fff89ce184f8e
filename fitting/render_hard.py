"""Hard (non-differentiable) triangle rasterisation: coverage, z-buffer and overlay shading.

Pixel convention (shared by everything in ``fitting.render``)
-------------------------------------------------------------
Vertices arrive already projected to *continuous pixel coordinates* ``(x, y)``: x grows to the
right, y grows **down**, the origin is the top-left corner of the top-left pixel. Pixel
``(row i, column j)`` is the unit square ``[j, j+1) x [i, i+1)`` and its centre, where coverage
is sampled, is ``(j + 0.5, i + 0.5)``. A pinhole camera with focal ``f`` (pixels) and principal
point ``(cx, cy)`` maps a camera-frame point ``(X, Y, Z)`` (+Z forward, +Y down in the image) to
``x = f X / Z + cx``, ``y = f Y / Z + cy``; the image centre is ``(W / 2, H / 2)``.

A pixel centre is covered by a triangle when all three barycentric coordinates are
``>= -1e-9`` (the test is inclusive, so pixels exactly on a shared edge are never dropped).
Triangles of either 2D winding are rasterised (no back-face culling); triangles with zero 2D area
or non-finite vertices cover nothing.

All scan conversion is vectorised: every triangle's clipped bounding box is expanded into
(triangle, pixel row) pairs, each row's span (where the row's centre line crosses the triangle)
into (triangle, pixel) pairs, using cumulative-sum index expansion in chunks of at most
``max_pairs`` pairs; the exact barycentric test is then evaluated for all candidates at once.
The soft renderer (:mod:`fitting.render_soft`) does not use this per-triangle path: it gets its
hard coverage from the mesh's contour.
"""

from __future__ import annotations

import math
import weakref
from collections.abc import Iterator, Sequence

import numpy as np
import torch

__all__ = [
    "DEFAULT_MAX_PAIRS",
    "coverage_mask_triangles",
    "rasterize_hard",
    "shade_overlay",
]

#: Largest number of (item, pixel) candidate pairs evaluated in one vectorised chunk.
DEFAULT_MAX_PAIRS = 1 << 20
#: Barycentric tolerance of the inclusive inside test.
_BARY_TOL = 1e-9


def _image_size(image_size: Sequence[int]) -> tuple[int, int]:
    if len(image_size) != 2:
        raise ValueError(f"image_size must be (H, W), got {image_size!r}")
    h, w = int(image_size[0]), int(image_size[1])
    if h <= 0 or w <= 0:
        raise ValueError(f"image_size must be positive, got {image_size!r}")
    return h, w


def _check_inputs(verts_px: torch.Tensor, faces: torch.Tensor) -> None:
    if verts_px.ndim != 3 or verts_px.shape[-1] != 2:
        raise ValueError(f"verts_px must be (B, V, 2), got {tuple(verts_px.shape)}")
    if faces.ndim != 2 or faces.shape[-1] != 3:
        raise ValueError(f"faces must be (F, 3), got {tuple(faces.shape)}")
    if faces.dtype not in (torch.int32, torch.int64):
        raise TypeError(f"faces must be an integer tensor, got {faces.dtype}")
    if faces.numel():
        lo, hi = _face_index_range(faces)
        if lo < 0 or hi >= verts_px.shape[1]:
            raise ValueError("faces index vertices outside [0, V)")


class LastTensorCache:
    """A value computed from one tensor, kept for that same tensor object while it is not
    modified in place (its version counter unchanged): a fit renders the same faces tensor
    every iteration. One slot; a weak reference, so the cache never keeps the tensor alive."""

    def __init__(self) -> None:
        self._slot: tuple = (None, -1, None)

    def get(self, t: torch.Tensor):
        """The value stored for ``t``, or None."""
        ref, version, value = self._slot
        return value if ref is not None and ref() is t and t._version == version else None

    def put(self, t: torch.Tensor, value) -> None:
        """Store ``value`` for ``t`` (replacing the slot)."""
        self._slot = (weakref.ref(t), t._version, value)


_FACE_RANGE = LastTensorCache()


def _face_index_range(faces: torch.Tensor) -> tuple[int, int]:
    """The smallest and largest vertex index of ``faces`` (scanned once per faces tensor,
    :class:`LastTensorCache`)."""
    hit = _FACE_RANGE.get(faces)
    if hit is not None:
        return hit
    lo, hi = int(faces.min()), int(faces.max())
    _FACE_RANGE.put(faces, (lo, hi))
    return lo, hi


def _face_mask(
    face_mask: torch.Tensor | None, batch: int, n_faces: int, device: torch.device
) -> torch.Tensor:
    """Return a (B, F) bool mask (all True when ``face_mask`` is None)."""
    if face_mask is None:
        return torch.ones(batch, n_faces, dtype=torch.bool, device=device)
    m = torch.as_tensor(face_mask, dtype=torch.bool, device=device)
    if m.shape == (n_faces,):
        m = m.expand(batch, n_faces)
    if m.shape != (batch, n_faces):
        raise ValueError(f"face_mask must be (F,) or (B, F), got {tuple(m.shape)}")
    return m


def _pixel_ranges(
    lo: torch.Tensor, hi: torch.Tensor, size: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Integer index range [first, last] of pixel centres ``i + 0.5`` inside [lo, hi], clipped.

    ``lo``/``hi`` are float64 (any shape, finite); the result is int64 with ``last < first`` for an
    empty range.
    """
    first = torch.ceil(lo - 0.5).clamp(0, size)
    last = torch.floor(hi - 0.5).clamp(-1, size - 1)
    return first.long(), last.long()


def _repeat_index(counts: torch.Tensor) -> torch.Tensor:
    """``torch.repeat_interleave(counts)`` for positive int64 counts (N,).

    Written with a cumulative sum because the built-in synchronises threads on every call, which
    costs milliseconds on a busy CPU even for tiny inputs.
    """
    total = int(counts.sum())
    marks = torch.zeros(total, dtype=torch.int64, device=counts.device)
    if counts.numel() > 1:
        marks[torch.cumsum(counts[:-1], 0)] = 1
    return torch.cumsum(marks, 0)


def _box_pairs(
    x0: torch.Tensor | None,
    x1: torch.Tensor | None,
    y0: torch.Tensor | None,
    y1: torch.Tensor | None,
    max_pairs: int,
) -> Iterator[tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]]:
    """Enumerate all integer pixels of per-item inclusive boxes, in chunks.

    Args:
        x0, x1, y0, y1: (N,) int64 inclusive column / row ranges (empty when last < first).
            Either pair may be None for a one-dimensional enumeration (its output is None).
        max_pairs: soft cap on pairs per chunk (one oversized item still forms its own chunk).

    Yields:
        ``(item (P,), ix (P,), iy (P,))`` int64: item index into the N boxes and the pixel's
        column / row, items in increasing order and, within an item, pixels row-major.
    """
    nx = None if x0 is None else (x1 - x0 + 1).clamp_min(0)
    ny = None if y0 is None else (y1 - y0 + 1).clamp_min(0)
    if nx is None and ny is None:
        raise ValueError("need at least one range")
    counts = nx if ny is None else ny if nx is None else nx * ny
    items = torch.nonzero(counts > 0).squeeze(1)
    if items.numel() == 0:
        return
    counts = counts.index_select(0, items)
    csum = torch.cumsum(counts, 0)
    n_items = items.numel()
    start = 0
    while start < n_items:
        base = int(csum[start - 1]) if start > 0 else 0
        end = int((csum <= base + max_pairs).sum()) if int(csum[-1]) - base > max_pairs else n_items
        end = max(end, start + 1)
        it = items[start:end]
        cnt = counts[start:end]
        rep = _repeat_index(cnt)
        k = torch.arange(rep.numel(), dtype=torch.int64, device=rep.device)
        k -= (torch.cumsum(cnt, 0) - cnt).index_select(0, rep)
        item = it.index_select(0, rep)
        if ny is None:
            yield item, x0.index_select(0, item) + k, None
        elif nx is None:
            yield item, None, y0.index_select(0, item) + k
        else:
            nxi = nx.index_select(0, item)
            iy = torch.div(k, nxi, rounding_mode="floor")
            yield (item, x0.index_select(0, item) + (k - iy * nxi), y0.index_select(0, item) + iy)
        start = end


def _triangle_setup(
    verts_px: torch.Tensor, faces: torch.Tensor, h: int, w: int, face_ok: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, tuple[torch.Tensor, ...]]:
    """Per-triangle barycentric plane coefficients and clipped pixel boxes (float64, no grad).

    Returns:
        tri: (B*F, 3, 2) float64 vertex positions (zeros for unusable triangles).
        coef: (B*F, 3, 3) float64, ``lambda_k(x, y) = coef[k,0] x + coef[k,1] y + coef[k,2]``.
        ok: (B*F,) bool, triangle usable (finite, non-degenerate, enabled).
        boxes: four (B*F,) int64 tensors x0, x1, y0, y1 (empty for unusable triangles).
    """
    v = verts_px.detach().to(torch.float64)
    tri = v[:, faces.to(v.device)]  # (B, F, 3, 2)
    tri = tri.reshape(-1, 3, 2)
    ok = face_ok.reshape(-1) & torch.isfinite(tri).all(dim=(1, 2))
    tri = torch.where(ok[:, None, None], tri, 0.0)
    xa, ya = tri[:, 0, 0], tri[:, 0, 1]
    xb, yb = tri[:, 1, 0], tri[:, 1, 1]
    xc, yc = tri[:, 2, 0], tri[:, 2, 1]
    area = (xb - xa) * (yc - ya) - (yb - ya) * (xc - xa)
    ok = ok & (area != 0)
    inv = torch.where(ok, 1.0 / torch.where(ok, area, torch.ones_like(area)), 0.0)
    # lambda_a = edge(b, c, p) / area, etc.; edge(u, v, p) = (v-u) x (p-u).
    us = ((xb, yb), (xc, yc), (xa, ya))
    vs = ((xc, yc), (xa, ya), (xb, yb))
    rows = []
    for (ux, uy), (vx, vy) in zip(us, vs, strict=True):
        ca = -(vy - uy)
        cb = vx - ux
        cc = (vy - uy) * ux - (vx - ux) * uy
        rows.append(torch.stack([ca, cb, cc], dim=-1) * inv[:, None])
    coef = torch.stack(rows, dim=1)
    xs, ys = tri[..., 0], tri[..., 1]
    x0, x1 = _pixel_ranges(xs.amin(1), xs.amax(1), w)
    y0, y1 = _pixel_ranges(ys.amin(1), ys.amax(1), h)
    x1 = torch.where(ok, x1, x0 - 1)
    return tri, coef, ok, (x0, x1, y0, y1)


def _row_spans(
    tri: torch.Tensor, boxes: tuple[torch.Tensor, ...], w: int, max_pairs: int
) -> Iterator[tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]]:
    """Per (triangle, pixel row) the column range the row's centre line crosses.

    Yields ``(item, row, col_first, col_last)`` int64 tensors (the range is slightly widened;
    the exact inside test is done on the pixels afterwards).
    """
    x0, x1, y0, y1 = boxes
    y1 = torch.where(x1 >= x0, y1, y0 - 1)
    for item, _, iy in _box_pairs(None, None, y0, y1, max_pairs):
        yc = iy.to(torch.float64) + 0.5
        t = tri.index_select(0, item)  # (P, 3, 2)
        lo = torch.full_like(yc, math.inf)
        hi = torch.full_like(yc, -math.inf)
        for k in range(3):
            ux, uy = t[:, k, 0], t[:, k, 1]
            vx, vy = t[:, (k + 1) % 3, 0], t[:, (k + 1) % 3, 1]
            hit = (torch.minimum(uy, vy) <= yc) & (yc <= torch.maximum(uy, vy))
            dy = vy - uy
            flat = dy == 0
            xs = ux + (yc - uy) * (vx - ux) / torch.where(flat, torch.ones_like(dy), dy)
            xa = torch.where(flat, torch.minimum(ux, vx), xs)
            xb = torch.where(flat, torch.maximum(ux, vx), xs)
            lo = torch.where(hit, torch.minimum(lo, xa), lo)
            hi = torch.where(hit, torch.maximum(hi, xb), hi)
        ok = hi >= lo
        slack = 1e-6 * (1.0 + hi.abs())
        c0, c1 = _pixel_ranges(
            torch.where(ok, lo - slack, 0.0), torch.where(ok, hi + slack, -1.0), w
        )
        yield item, iy, c0, torch.where(ok, c1, c0 - 1)


def _inside_pairs(
    coef: torch.Tensor,
    tri: torch.Tensor,
    boxes: tuple[torch.Tensor, ...],
    n_faces: int,
    h: int,
    w: int,
    max_pairs: int,
) -> Iterator[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
    """Yield covered (flat triangle index, flat pixel index into B*H*W, barycentrics (P,3)).

    Triangles are scan-converted row by row (only the pixels of each row's span are visited),
    then every candidate pixel centre gets the exact inclusive barycentric test.
    """
    for item_r, row, c0, c1 in _row_spans(tri, boxes, w, max_pairs):
        for k_r, ix, _ in _box_pairs(c0, c1, None, None, max_pairs):
            item = item_r.index_select(0, k_r)
            iy = row.index_select(0, k_r)
            px = ix.to(torch.float64) + 0.5
            py = iy.to(torch.float64) + 0.5
            c = coef.index_select(0, item)  # (P, 3, 3)
            lam = c[:, :, 0] * px[:, None] + c[:, :, 1] * py[:, None] + c[:, :, 2]
            inside = (lam >= -_BARY_TOL).all(dim=1)
            item, ix, iy, lam = item[inside], ix[inside], iy[inside], lam[inside]
            b = torch.div(item, n_faces, rounding_mode="floor")
            yield item, (b * h + iy) * w + ix, lam


def coverage_mask_triangles(
    verts_px: torch.Tensor,
    faces: torch.Tensor,
    image_size: Sequence[int],
    face_mask: torch.Tensor | None = None,
    max_pairs: int = DEFAULT_MAX_PAIRS,
) -> torch.Tensor:
    """Binary silhouette by per-triangle scan conversion (no gradient).

    Same result as :func:`fitting.render_soft.coverage_mask` (which only looks at the contour and
    is faster) except for pixel centres lying exactly on an edge; kept as an independent check.

    Args:
        verts_px: (B, V, 2) float, projected vertices in pixels (module convention).
        faces: (F, 3) long vertex indices.
        image_size: (H, W) in pixels.
        face_mask: optional (F,) or (B, F) bool; False faces are ignored.
        max_pairs: chunk size of the vectorised scan conversion.

    Returns:
        (B, H, W) bool.
    """
    h, w = _image_size(image_size)
    _check_inputs(verts_px, faces)
    bsz, n_faces = verts_px.shape[0], faces.shape[0]
    out = torch.zeros(bsz * h * w, dtype=torch.bool, device=verts_px.device)
    if n_faces == 0 or bsz == 0:
        return out.reshape(bsz, h, w)
    face_ok = _face_mask(face_mask, bsz, n_faces, verts_px.device)
    tri, coef, _, boxes = _triangle_setup(verts_px, faces, h, w, face_ok)
    for _, pix, _ in _inside_pairs(coef, tri, boxes, n_faces, h, w, max_pairs):
        out[pix] = True
    return out.reshape(bsz, h, w)


def rasterize_hard(
    verts_px: torch.Tensor,
    depth: torch.Tensor,
    faces: torch.Tensor,
    image_size: Sequence[int],
    face_mask: torch.Tensor | None = None,
    near: float = 0.0,
    max_pairs: int = DEFAULT_MAX_PAIRS,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Z-buffer rasterisation (nearest triangle per pixel centre), no gradient.

    Depth is interpolated perspective-correctly: ``1/z`` is interpolated linearly in screen space
    with the barycentric coordinates of the pixel centre. Ties (equal depth, e.g. on a shared edge)
    go to the lowest face index. There is no near-plane clipping: a triangle with any vertex at
    depth ``<= near`` (or non-finite) is dropped.

    Args:
        verts_px: (B, V, 2) float, projected vertices in pixels (module convention).
        depth: (B, V) float, camera-frame Z of each vertex in metres (+Z forward).
        faces: (F, 3) long vertex indices.
        image_size: (H, W) in pixels.
        face_mask: optional (F,) or (B, F) bool; False faces are ignored.
        near: minimum vertex depth in metres for a triangle to be drawn.
        max_pairs: chunk size of the vectorised scan conversion.

    Returns:
        face_index: (B, H, W) int64, index into ``faces`` of the visible triangle, -1 on background.
        zbuf: (B, H, W) tensor of ``depth``'s dtype, camera-frame depth in metres of the visible
        surface at each pixel centre, 0 on background.
    """
    h, w = _image_size(image_size)
    _check_inputs(verts_px, faces)
    bsz, n_verts = verts_px.shape[:2]
    if depth.shape != (bsz, n_verts):
        raise ValueError(f"depth must be (B, V) = {(bsz, n_verts)}, got {tuple(depth.shape)}")
    n_faces = faces.shape[0]
    dev = verts_px.device
    face_index = torch.full((bsz * h * w,), -1, dtype=torch.int64, device=dev)
    zbuf = torch.full((bsz * h * w,), float("inf"), dtype=torch.float64, device=dev)
    if n_faces and bsz:
        z = depth.detach().to(torch.float64)
        zf = z[:, faces.to(z.device)].reshape(-1, 3)  # (B*F, 3)
        z_ok = (torch.isfinite(zf) & (zf > near)).all(dim=1).reshape(bsz, n_faces)
        face_ok = _face_mask(face_mask, bsz, n_faces, dev) & z_ok
        tri, coef, _, boxes = _triangle_setup(verts_px, faces, h, w, face_ok)
        inv_z = 1.0 / torch.where(zf > near, zf, torch.ones_like(zf))
        hits_pix, hits_item, hits_z = [], [], []
        for item, pix, lam in _inside_pairs(coef, tri, boxes, n_faces, h, w, max_pairs):
            zz = 1.0 / (lam * inv_z[item]).sum(dim=1)
            zbuf.scatter_reduce_(0, pix, zz, reduce="amin")
            hits_pix.append(pix)
            hits_item.append(item)
            hits_z.append(zz)
        if hits_pix:
            pix = torch.cat(hits_pix)
            item = torch.cat(hits_item)
            zz = torch.cat(hits_z)
            win = zz == zbuf[pix]
            fidx = torch.remainder(item[win], n_faces)
            best = torch.full_like(face_index, n_faces)
            best.scatter_reduce_(0, pix[win], fidx, reduce="amin")
            face_index = torch.where(best < n_faces, best, face_index)
    zbuf = torch.where(face_index >= 0, zbuf, 0.0)
    return face_index.reshape(bsz, h, w), zbuf.to(depth.dtype).reshape(bsz, h, w)


def shade_overlay(
    image: np.ndarray | torch.Tensor,
    verts_px: np.ndarray | torch.Tensor,
    depth: np.ndarray | torch.Tensor,
    faces: np.ndarray | torch.Tensor,
    verts_cam: np.ndarray | torch.Tensor,
    color: Sequence[float] = (0.95, 0.75, 0.3),
    alpha: float = 0.7,
    ambient: float = 0.35,
    near: float = 0.0,
) -> np.ndarray:
    """Draw a Lambert-shaded mesh over an image (one mesh, one image; no gradient).

    Each visible face is shaded with ``ambient + (1 - ambient) * |n . l|``, where ``n`` is the
    face's unit normal from ``verts_cam`` and ``l`` the unit direction from the face centroid to
    the camera centre (a headlight; ``|.|`` makes the result independent of the face winding).

    Args:
        image: (H, W, 3) uint8 RGB (or BGR: ``color`` is applied channel-wise as given).
        verts_px: (V, 2) float, projected vertices in pixels (module convention).
        depth: (V,) float, camera-frame Z in metres (+Z forward).
        faces: (F, 3) int vertex indices.
        verts_cam: (V, 3) float, camera-frame vertex positions in metres, used for the normals.
        color: base colour, three floats in [0, 1] (or 0-255 values, detected by max > 1).
        alpha: opacity of the mesh layer in [0, 1].
        ambient: ambient term in [0, 1].
        near: see :func:`rasterize_hard`.

    Returns:
        (H, W, 3) uint8 numpy array; background pixels are the input image unchanged.
    """
    img = torch.as_tensor(np.asarray(image))
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != torch.uint8:
        raise ValueError(f"image must be (H, W, 3) uint8, got {tuple(img.shape)} {img.dtype}")
    if not 0.0 <= alpha <= 1.0 or not 0.0 <= ambient <= 1.0:
        raise ValueError("alpha and ambient must lie in [0, 1]")
    h, w = img.shape[:2]
    vpx = torch.as_tensor(np.asarray(verts_px), dtype=torch.float64)
    z = torch.as_tensor(np.asarray(depth), dtype=torch.float64)
    f = torch.as_tensor(np.asarray(faces), dtype=torch.int64)
    vc = torch.as_tensor(np.asarray(verts_cam), dtype=torch.float64)
    if vc.shape != (vpx.shape[0], 3):
        raise ValueError(f"verts_cam must be (V, 3), got {tuple(vc.shape)}")
    face_index, _ = rasterize_hard(vpx[None], z[None], f, (h, w), near=near)
    face_index = face_index[0]
    out = img.numpy().copy()
    fg = face_index >= 0
    if not bool(fg.any()) or f.shape[0] == 0:
        return out
    tri = vc[f]  # (F, 3, 3)
    normal = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normal = normal / normal.norm(dim=1, keepdim=True).clamp_min(1e-30)
    to_cam = -tri.mean(dim=1)
    to_cam = to_cam / to_cam.norm(dim=1, keepdim=True).clamp_min(1e-30)
    shade = ambient + (1.0 - ambient) * (normal * to_cam).sum(dim=1).abs()
    col = torch.as_tensor(color, dtype=torch.float64)
    if col.shape != (3,):
        raise ValueError(f"color must have three components, got {color!r}")
    if float(col.max()) > 1.0:
        col = col / 255.0
    rgb = (shade[face_index[fg]][:, None] * col[None, :] * 255.0).clamp(0, 255)
    base = torch.as_tensor(out)[fg].to(torch.float64)
    blended = (1.0 - alpha) * base + alpha * rgb
    out[fg.numpy()] = blended.round().clamp(0, 255).to(torch.uint8).numpy()
    return out
