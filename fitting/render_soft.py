"""Differentiable soft silhouette of a triangle mesh, computed only near the outline.

Pixel convention: see :mod:`fitting.render_hard` (x right, y down, pixel centres at
``(j + 0.5, i + 0.5)``).

Method
------
The silhouette of a mesh is the union of its projected triangles. :func:`soft_silhouette`

1. computes, without gradient, the hard coverage ``C`` of every pixel centre from the mesh's
   contour alone: the number of triangles covering a point is a winding number of the contour,
   evaluated by scanlines (cost ~ contour length x rows + H W, independent of the interior;
   it equals per-triangle scan conversion, :func:`fitting.render_hard.coverage_mask_triangles`,
   except for pixel centres lying exactly on an edge);
2. finds the *contour edges* in 2D: an edge is a contour candidate unless it has exactly two
   adjacent faces whose third vertices lie strictly on opposite sides of it (a fold, a boundary
   edge, an edge next to a degenerate or masked face, and a non-manifold edge are candidates).
   The side of the third vertex is read off each face's signed area and the direction in
   which that face runs along the edge, so the test holds whether or not the faces' winding is
   consistent across the mesh;
3. keeps the parts of contour edges that lie on the *outline* of the union: each edge is cut into
   pieces of about ``1`` pixel and a piece is kept when a pixel centre looked up just outside it
   (along the normal pointing away from its faces, at 0.5, 1 and 1.5 px) is uncovered or off the
   image. Occluded folds inside the silhouette are thus dropped; adjacent kept pieces are merged;
4. for every pixel centre within ``R = band_sigmas * sigma`` of a kept outline segment, takes the
   signed distance ``sd`` to the nearest such segment (positive where ``C`` is 1) and sets

       soft = (sigmoid(sd / sigma) - s_lo) / (1 - 2 s_lo),   s_lo = sigmoid(-band_sigmas),

   which is 0.5 on the outline and equals ``C`` at the band's edge; every other pixel keeps its
   hard value ``C``. The value is continuous in the vertices except when a piece's visibility
   (step 3) flips.

Only step 4 is recorded by autograd, and only for the band pixels, so the cost of the backward
pass scales with the outline length, not with the image or the mesh. Gradients reach the two
vertices of the edge that holds each band pixel's nearest outline segment.

Limitations: the outline test is made on the pixel grid, so pieces of occluded folds within
about 1.5 px of the outline (e.g. where a leg's contour meets the body's) count as outline and
slightly darken nearby interior pixels, and gaps narrower than a pixel are not resolved. There
is no gradient for pixels farther than ``band_sigmas * sigma`` from the outline, so a target
that does not overlap the band gives no signal: start from an overlapping pose or use a larger
``sigma`` first.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property

import torch

from .render_hard import (
    DEFAULT_MAX_PAIRS,
    LastTensorCache,
    _box_pairs,
    _check_inputs,
    _face_mask,
    _image_size,
    _pixel_ranges,
    _repeat_index,
)

__all__ = [
    "EdgeTopology",
    "build_edge_topology",
    "coverage_mask",
    "silhouette_iou_loss",
    "soft_silhouette",
]

#: Outward offsets (pixels) at which coverage is probed to decide that a contour piece is outline.
_PROBE_OFFSETS = (0.5, 1.0, 1.5)
#: Target length (pixels) of the pieces a contour edge is cut into for the outline test.
_PIECE_LEN = 1.0
#: Margin (pixels) inside the clipping rectangle within which :func:`_clip_params` takes a
#: segment as unclipped without dividing (far above float64 rounding of pixel coordinates).
_CLIP_MARGIN = 1e-6


@dataclass(frozen=True)
class EdgeTopology:
    """Undirected edges of a triangle mesh with their adjacent faces.

    Attributes:
        edge_verts: (E, 2) int64 vertex indices of each edge.
        opposite: (E, 2) int64 third vertex of the first / second adjacent face, -1 when absent.
        edge_faces: (E, 2) int64 first / second adjacent face, -1 when absent. Edges with one
            adjacent face (boundary) or more than two (non-manifold) are listed once per adjacent
            face with the second slot empty.
        edge_dir: (E, 2) int64, +1 when the adjacent face runs ``edge_verts[0] -> edge_verts[1]``,
            -1 when it runs the other way, 0 when absent.
    """

    edge_verts: torch.Tensor
    opposite: torch.Tensor
    edge_faces: torch.Tensor
    edge_dir: torch.Tensor

    @cached_property
    def faces_or_zero(self) -> torch.Tensor:
        """(E, 2) ``edge_faces`` with absent faces (-1) read as face 0 (their ``edge_dir`` 0
        cancels what is read there)."""
        return self.edge_faces.clamp_min(0)

    def edge_dir_as(self, dtype: torch.dtype) -> torch.Tensor:
        """(E, 2) ``edge_dir`` in a floating dtype (computed once per dtype)."""
        cache = self.__dict__.setdefault("_edge_dir_as", {})
        if dtype not in cache:
            cache[dtype] = self.edge_dir.to(dtype)
        return cache[dtype]


def build_edge_topology(faces: torch.Tensor) -> EdgeTopology:
    """Build the :class:`EdgeTopology` of ``faces`` ((F, 3) integer vertex indices)."""
    faces = torch.as_tensor(faces).to(torch.int64)
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"faces must be (F, 3), got {tuple(faces.shape)}")
    n_faces = faces.shape[0]
    if n_faces == 0:
        empty = torch.zeros(0, 2, dtype=torch.int64)
        return EdgeTopology(empty, empty.clone(), empty.clone(), empty.clone())
    a = faces.reshape(-1)
    b = faces[:, [1, 2, 0]].reshape(-1)
    c = faces[:, [2, 0, 1]].reshape(-1)
    fid = torch.arange(n_faces, dtype=torch.int64).repeat_interleave(3)
    lo, hi = torch.minimum(a, b), torch.maximum(a, b)
    direction = torch.where(a < b, 1, -1).to(torch.int64)
    n_verts = int(faces.max()) + 1
    key = lo * n_verts + hi
    key_sorted, order = torch.sort(key, stable=True)
    lo, hi, c, fid, direction = lo[order], hi[order], c[order], fid[order], direction[order]
    _, inverse, counts = torch.unique_consecutive(
        key_sorted, return_inverse=True, return_counts=True
    )
    count_of = counts[inverse]
    first = torch.ones_like(key_sorted, dtype=torch.bool)
    first[1:] = key_sorted[1:] != key_sorted[:-1]
    pair_first = first & (count_of == 2)
    idx2 = torch.nonzero(pair_first).squeeze(1)
    single = torch.nonzero(count_of != 2).squeeze(1)
    ev = torch.cat([torch.stack([lo[idx2], hi[idx2]], 1), torch.stack([lo[single], hi[single]], 1)])
    none = torch.full((single.numel(),), -1, dtype=torch.int64)
    opp = torch.cat([torch.stack([c[idx2], c[idx2 + 1]], 1), torch.stack([c[single], none], 1)])
    ef = torch.cat(
        [torch.stack([fid[idx2], fid[idx2 + 1]], 1), torch.stack([fid[single], none], 1)]
    )
    zero = torch.zeros_like(none)
    edir = torch.cat(
        [
            torch.stack([direction[idx2], direction[idx2 + 1]], 1),
            torch.stack([direction[single], zero], 1),
        ]
    )
    return EdgeTopology(ev.contiguous(), opp.contiguous(), ef.contiguous(), edir.contiguous())


_TOPOLOGY_CACHE: OrderedDict[tuple, tuple[bytes, EdgeTopology]] = OrderedDict()
_TOPOLOGY_CACHE_SIZE = 8


def _topology_to(topo: EdgeTopology, device: torch.device) -> EdgeTopology:
    if topo.edge_verts.device == device:
        return topo
    return EdgeTopology(
        *(t.to(device) for t in (topo.edge_verts, topo.opposite, topo.edge_faces, topo.edge_dir))
    )


def _cached_topology(faces: torch.Tensor) -> EdgeTopology:
    """:func:`build_edge_topology`, memoised on the content of ``faces`` (small LRU cache);
    the same tensor object, unmodified since, skips even the content hash."""
    topo = _LAST_TOPOLOGY.get(faces)
    if topo is None:
        topo = _content_topology(faces)
        _LAST_TOPOLOGY.put(faces, topo)
    return topo


#: the topology of the last faces tensor seen
_LAST_TOPOLOGY = LastTensorCache()


def _content_topology(faces: torch.Tensor) -> EdgeTopology:
    """:func:`build_edge_topology` memoised on the content of ``faces``."""
    f = faces.detach().to(device="cpu", dtype=torch.int64).contiguous()
    raw = f.numpy().tobytes()
    key = (tuple(f.shape), hash(raw))
    hit = _TOPOLOGY_CACHE.get(key)
    if hit is not None and hit[0] == raw:
        _TOPOLOGY_CACHE.move_to_end(key)
        return hit[1]
    topo = build_edge_topology(f)
    _TOPOLOGY_CACHE[key] = (raw, topo)
    _TOPOLOGY_CACHE.move_to_end(key)
    if len(_TOPOLOGY_CACHE) > _TOPOLOGY_CACHE_SIZE:
        _TOPOLOGY_CACHE.popitem(last=False)
    return topo


def _cross(ux: torch.Tensor, uy: torch.Tensor, vx: torch.Tensor, vy: torch.Tensor) -> torch.Tensor:
    return ux * vy - uy * vx


def _clip_params(
    ax: torch.Tensor,
    ay: torch.Tensor,
    dx: torch.Tensor,
    dy: torch.Tensor,
    xmin: float,
    xmax: float,
    ymin: float,
    ymax: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Liang-Barsky: parameter range [t0, t1] of ``a + t d``, t in [0, 1], inside the rectangle.

    When every segment lies inside the rectangle shrunk by :data:`_CLIP_MARGIN` (the usual
    case: a body within its crop), the answer is [0, 1] for all of them, and the four clipping
    passes are skipped (each pass would give exactly that: ``r <= 0`` where ``p < 0`` and
    ``r >= 1`` where ``p > 0``)."""
    t0 = torch.zeros_like(ax)
    t1 = torch.ones_like(ax)
    lo_x, hi_x = torch.minimum(ax, ax + dx), torch.maximum(ax, ax + dx)
    lo_y, hi_y = torch.minimum(ay, ay + dy), torch.maximum(ay, ay + dy)
    m = _CLIP_MARGIN
    inside = (lo_x.min() >= xmin + m) & (hi_x.max() <= xmax - m)
    if bool(inside & (lo_y.min() >= ymin + m) & (hi_y.max() <= ymax - m)):
        return t0, t1
    for p, q in ((-dx, ax - xmin), (dx, xmax - ax), (-dy, ay - ymin), (dy, ymax - ay)):
        par = p == 0
        r = q / torch.where(par, torch.ones_like(p), p)
        t0 = torch.where(~par & (p < 0), torch.maximum(t0, r), t0)
        t1 = torch.where(~par & (p > 0), torch.minimum(t1, r), t1)
        t1 = torch.where(par & (q < 0), torch.full_like(t1, -1.0), t1)
    return t0, t1


def _gather_verts(vflat: torch.Tensor, batch: torch.Tensor, vid: torch.Tensor, n_verts: int):
    """Rows ``vflat[batch * V + vid]`` of a (B*V, 2) tensor, as (N, 2)."""
    return vflat.index_select(0, batch * n_verts + vid)


def _face_areas(v: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """(B,F) twice the signed 2D area of each face of (B,V,2) positions, in its vertex order
    (``cross(v1 - v0, v2 - v0)``)."""
    bsz, n_faces = v.shape[0], faces.shape[0]
    tri = v.index_select(1, faces.reshape(-1)).reshape(bsz, n_faces, 3, 2)
    e1 = tri[:, :, 1] - tri[:, :, 0]
    e2 = tri[:, :, 2] - tri[:, :, 0]
    return _cross(e1[..., 0], e1[..., 1], e2[..., 0], e2[..., 1])


def _winding_coverage(
    v: torch.Tensor,
    faces: torch.Tensor,
    topo: EdgeTopology,
    face_ok: torch.Tensor,
    h: int,
    w: int,
    area: torch.Tensor | None = None,
) -> torch.Tensor:
    """Hard coverage of pixel centres from the mesh's contour only (no gradient).

    The number of triangles with positive (negative) 2D area covering a point equals the winding
    number around it of the sum of those triangles' boundaries; interior edges cancel, so only
    edges where the area sign changes (contours) or a face is missing (boundary, masked or
    degenerate faces) remain. Winding numbers are accumulated by horizontal scanlines: each
    remaining edge adds +-weight to the pixel centres left of where it crosses each row's centre
    line, followed by a cumulative sum along the rows. A pixel is covered when either count is
    non-zero. This agrees with the per-triangle test except for centres lying exactly on an edge.

    Args:
        v: (B, V, 2) float64 finite pixel positions; faces: (F, 3); topo: its topology;
        face_ok: (B, F) bool faces taking part; area: optional (B, F) :func:`_face_areas`.

    Returns:
        (B, H, W) bool.
    """
    bsz, n_verts = v.shape[:2]
    n_faces = faces.shape[0]
    if n_faces == 0 or topo.edge_verts.shape[0] == 0:
        return torch.zeros(bsz, h, w, dtype=torch.bool, device=v.device)
    if area is None:
        area = _face_areas(v, faces)
    # Per face: +1 if it counts in the positive-area layer, +2 ** 26 in the negative one. Both
    # winding numbers are then accumulated in one float64 buffer, exactly (|count| <= 3F < 2 ** 25).
    if 3 * n_faces >= 1 << 25:
        raise ValueError("too many faces for the packed winding-number buffer")
    layer = torch.where(area > 0, 1.0, torch.where(area < 0, float(1 << 26), 0.0))
    layer = torch.where(face_ok, layer, 0.0)
    fac = topo.faces_or_zero
    edir = topo.edge_dir_as(torch.float64)  # 0 where absent
    weight = edir[:, 0] * layer.index_select(1, fac[:, 0]) + edir[:, 1] * layer.index_select(
        1, fac[:, 1]
    )
    bi, ei = torch.nonzero(weight != 0, as_tuple=True)
    wt = weight[bi, ei]
    vflat = v.reshape(-1, 2)
    pa = _gather_verts(vflat, bi, topo.edge_verts[ei, 0], n_verts)
    pb = _gather_verts(vflat, bi, topo.edge_verts[ei, 1], n_verts)
    ax, ay, bx, by = pa[:, 0], pa[:, 1], pb[:, 0], pb[:, 1]
    # Rows whose centre line y = i + 0.5 satisfies min(ay, by) <= y < max(ay, by).
    r0 = torch.ceil(torch.minimum(ay, by) - 0.5).clamp(0, h).long()
    r1 = (torch.ceil(torch.maximum(ay, by) - 0.5) - 1).clamp(-1, h - 1).long()
    slope = (bx - ax) / torch.where(by != ay, by - ay, torch.ones_like(by))
    wt = torch.where(by > ay, wt, -wt)
    row_w = w + 1
    acc = torch.zeros(bsz * h * row_w, dtype=torch.float64, device=v.device)
    for k, _, iy in _box_pairs(None, None, r0, r1, DEFAULT_MAX_PAIRS):
        yc = iy.to(torch.float64) + 0.5
        xc = ax.index_select(0, k) + (yc - ay.index_select(0, k)) * slope.index_select(0, k)
        col = torch.ceil(xc - 0.5).clamp(0, w).long()  # centres left of the crossing: [0, col)
        row_base = (bi.index_select(0, k) * h + iy) * row_w
        s = wt.index_select(0, k)
        acc.index_put_(
            (torch.cat([row_base, row_base + col]),), torch.cat([s, -s]), accumulate=True
        )
    wind = torch.cumsum(acc.reshape(bsz, h, row_w), dim=-1)[..., :w]
    return wind != 0


def _outline_segments(
    v: torch.Tensor,
    cover: torch.Tensor,
    topo: EdgeTopology,
    face_ok: torch.Tensor,
    radius: float,
    area: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Pieces of contour edges lying on the silhouette outline (no gradient).

    Args:
        v: (B, V, 2) float64 finite pixel positions.
        cover: (B, H, W) bool hard coverage.
        topo: edge topology.
        face_ok: (B, F) bool, faces that take part (finite and enabled).
        radius: band radius in pixels (segments are clipped to the image grown by it).
        area: (B, F) signed face areas (:func:`_face_areas`). The side of an edge
            ``a -> b`` (``edge_verts``) on which an adjacent face's third vertex lies is the
            sign of that face's area times ``edge_dir`` (the face runs ``a -> b`` or
            ``b -> a``), so the contour test needs no per-edge geometry.

    Returns:
        batch (S,), edge (S,) int64 and ta, tb (S,) float64: segment ``S`` is the part
        ``t in [ta, tb]`` of edge ``edge`` (parameterised from ``edge_verts[:, 0]``) in sample
        ``batch``.
    """
    bsz, h, w = cover.shape
    n_verts = v.shape[1]
    n_edges = topo.edge_verts.shape[0]
    empty_l = torch.zeros(0, dtype=torch.int64, device=v.device)
    empty_f = torch.zeros(0, dtype=torch.float64, device=v.device)
    if n_edges == 0:
        return empty_l, empty_l, empty_f, empty_f
    fac = topo.faces_or_zero
    edir = topo.edge_dir_as(area.dtype)  # 0 where a face is absent
    sgn = torch.where(face_ok, torch.sign(area), 0.0)  # (B, F), 0 for faces not taking part
    s1, s2 = (sgn.index_select(1, fac[:, k]) * edir[:, k] for k in range(2))
    # (an edge of zero length has only faces of zero area next to it: s1 = s2 = 0)
    contour = (s1 * s2 >= 0) & ((s1 != 0) | (s2 != 0))
    bi, ei = torch.nonzero(contour, as_tuple=True)
    if bi.numel() == 0:
        return empty_l, empty_l, empty_f, empty_f
    side = torch.where(s1 != 0, s1, s2)[bi, ei]  # faces lie on this side of the left normal
    vflat = v.reshape(-1, 2)
    a = _gather_verts(vflat, bi, topo.edge_verts[ei, 0], n_verts)
    dd = _gather_verts(vflat, bi, topo.edge_verts[ei, 1], n_verts) - a
    ax, ay, ddx, ddy = a[:, 0], a[:, 1], dd[:, 0], dd[:, 1]
    t0, t1 = _clip_params(ax, ay, ddx, ddy, -radius, w + radius, -radius, h + radius)
    keep = torch.nonzero(t1 > t0).squeeze(1)
    bi, ei, ax, ay, ddx, ddy, t0, t1, side = (
        x.index_select(0, keep) for x in (bi, ei, ax, ay, ddx, ddy, t0, t1, side)
    )
    length = torch.sqrt(ddx * ddx + ddy * ddy)
    n_piece = torch.ceil(length * (t1 - t0) / _PIECE_LEN).clamp(1, 1 << 16).long()
    rep = _repeat_index(n_piece)
    k = torch.arange(rep.numel(), dtype=torch.int64, device=v.device)
    k = k - (torch.cumsum(n_piece, 0) - n_piece).index_select(0, rep)
    npc = n_piece.index_select(0, rep).to(torch.float64)
    t0r = t0.index_select(0, rep)
    span = (t1 - t0).index_select(0, rep)
    ta = t0r + span * k / npc
    tb = t0r + span * (k + 1) / npc
    tm = 0.5 * (ta + tb)
    ddxr, ddyr = ddx.index_select(0, rep), ddy.index_select(0, rep)
    mx = ax.index_select(0, rep) + tm * ddxr
    my = ay.index_select(0, rep) + tm * ddyr
    # Outward unit normal: opposite to the side holding the faces (left normal = (-dy, dx)).
    nrm = -(side / length).index_select(0, rep)
    nx, ny = -ddyr * nrm, ddxr * nrm
    base = bi.index_select(0, rep) * (h * w)
    cover_flat = cover.reshape(-1)
    visible = torch.zeros_like(mx, dtype=torch.bool)
    for off in _PROBE_OFFSETS:
        qx = torch.floor(mx + off * nx)
        qy = torch.floor(my + off * ny)
        inside_img = (qx >= 0) & (qx < w) & (qy >= 0) & (qy < h)
        flat = base + qy.clamp(0, h - 1).long() * w + qx.clamp(0, w - 1).long()
        visible |= ~inside_img | ~cover_flat.index_select(0, flat)
    # Merge runs of visible pieces belonging to the same (sample, edge) entry.
    prev_same = torch.zeros_like(visible)
    prev_same[1:] = (rep[1:] == rep[:-1]) & visible[:-1]
    start = visible & ~prev_same
    n_runs = int(start.sum())
    if n_runs == 0:
        return empty_l, empty_l, empty_f, empty_f
    vis_idx = torch.nonzero(visible).squeeze(1)
    run_v = (torch.cumsum(start.long(), 0) - 1).index_select(0, vis_idx)
    ra = torch.full((n_runs,), 2.0, dtype=torch.float64, device=v.device).scatter_reduce(
        0, run_v, ta.index_select(0, vis_idx), reduce="amin"
    )
    rb = torch.full((n_runs,), -1.0, dtype=torch.float64, device=v.device).scatter_reduce(
        0, run_v, tb.index_select(0, vis_idx), reduce="amax"
    )
    entry = rep.index_select(0, torch.nonzero(start).squeeze(1))
    return bi.index_select(0, entry), ei.index_select(0, entry), ra, rb


def _segment_distance(
    px: torch.Tensor,
    py: torch.Tensor,
    ax: torch.Tensor,
    ay: torch.Tensor,
    bx: torch.Tensor,
    by: torch.Tensor,
) -> torch.Tensor:
    """Euclidean distance from points p to segments [a, b]; safe gradients (no sqrt(0))."""
    dx, dy = bx - ax, by - ay
    len2 = dx * dx + dy * dy
    ok = len2 > 0
    len2s = torch.where(ok, len2, torch.ones_like(len2))
    u = ((px - ax) * dx + (py - ay) * dy) / len2s
    interior = ok & (u > 0) & (u < 1)
    cr = _cross(dx, dy, px - ax, py - ay)
    sgn = torch.where(cr >= 0, 1.0, -1.0).to(cr.dtype).detach()
    d_line = cr * sgn / torch.sqrt(len2s)
    use_b = ok & (u >= 1)
    ex = torch.where(use_b, bx, ax)
    ey = torch.where(use_b, by, ay)
    d2 = (px - ex) ** 2 + (py - ey) ** 2
    d_pt = torch.sqrt(d2.clamp_min(1e-24))
    return torch.where(interior, d_line, d_pt)


def _segment_dist2_nograd(px: torch.Tensor, py: torch.Tensor, seg: torch.Tensor) -> torch.Tensor:
    """Squared distance from points to segments ``seg (P, 4) = (ax, ay, dx, dy)`` (no grad)."""
    qx = px - seg[:, 0]
    qy = py - seg[:, 1]
    dx, dy = seg[:, 2], seg[:, 3]
    len2 = dx * dx + dy * dy
    u = ((qx * dx + qy * dy) / len2.clamp_min(1e-30)).clamp_(0.0, 1.0)
    qx = qx - u * dx
    qy = qy - u * dy
    return qx * qx + qy * qy


def _prepare(
    verts_px: torch.Tensor,
    faces: torch.Tensor,
    face_mask: torch.Tensor | None,
    topology: EdgeTopology | None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, EdgeTopology]:
    """Detached float64 vertices with non-finite ones zeroed, (B, F) usable faces, topology."""
    bsz, n_faces = verts_px.shape[0], faces.shape[0]
    dev = verts_px.device
    faces = faces.to(device=dev, dtype=torch.int64)
    topo = topology if topology is not None else _cached_topology(faces)
    topo = _topology_to(topo, dev)
    v = verts_px.detach().to(torch.float64)
    face_ok = _face_mask(face_mask, bsz, n_faces, dev)
    vfin = torch.isfinite(v).all(-1)
    if bool(vfin.all()):  # the usual case: nothing to disable
        return v, faces, face_ok, topo
    if n_faces:
        face_ok = face_ok & vfin.index_select(1, faces.reshape(-1)).reshape(bsz, n_faces, 3).all(-1)
    v = torch.where(vfin[..., None], v, 0.0)
    return v, faces, face_ok, topo


def coverage_mask(
    verts_px: torch.Tensor,
    faces: torch.Tensor,
    image_size: Sequence[int],
    face_mask: torch.Tensor | None = None,
    topology: EdgeTopology | None = None,
) -> torch.Tensor:
    """Binary silhouette: pixel centres covered by at least one triangle (no gradient).

    Computed from the contour by winding numbers (see :func:`soft_silhouette`, step 1), so its
    cost does not depend on the interior; ``soft_silhouette(...) >= 0.5`` equals this mask.

    Args:
        verts_px: (B, V, 2) float, projected vertices in pixels (x right, y down, pixel centres
            at ``index + 0.5``); non-finite vertices disable their faces.
        faces: (F, 3) int64 vertex indices.
        image_size: (H, W) in pixels.
        face_mask: optional (F,) or (B, F) bool; False faces are ignored.
        topology: optional precomputed :func:`build_edge_topology` of ``faces``.

    Returns:
        (B, H, W) bool.
    """
    h, w = _image_size(image_size)
    _check_inputs(verts_px, faces)
    with torch.no_grad():
        v, faces, face_ok, topo = _prepare(verts_px, faces, face_mask, topology)
        return _winding_coverage(v, faces, topo, face_ok, h, w)


def soft_silhouette(
    verts_px: torch.Tensor,
    faces: torch.Tensor,
    image_size: Sequence[int],
    sigma: float = 1.0,
    band_sigmas: float = 4.0,
    face_mask: torch.Tensor | None = None,
    topology: EdgeTopology | None = None,
    max_pairs: int = DEFAULT_MAX_PAIRS,
) -> torch.Tensor:
    """Soft silhouette in [0, 1], differentiable w.r.t. ``verts_px`` (see module docstring).

    Args:
        verts_px: (B, V, 2) float32/float64, projected vertices in pixels (x right, y down,
            pixel centres at ``index + 0.5``). Each sample has its own vertices; samples never
            interact. Non-finite vertices disable their faces. Vertices behind the camera must
            be handled by the caller (e.g. with ``face_mask``).
        faces: (F, 3) int64 vertex indices shared by the batch.
        image_size: (H, W) in pixels.
        sigma: blur scale in pixels (> 0); the outline transition is about ``4 sigma`` wide.
        band_sigmas: half-width of the soft band in units of ``sigma`` (> 0).
        face_mask: optional (F,) or (B, F) bool; False faces are ignored.
        topology: optional precomputed :func:`build_edge_topology` of ``faces`` (cached
            internally by content otherwise).
        max_pairs: chunk size of the vectorised band search.

    Returns:
        (B, H, W) tensor of ``verts_px``'s dtype. Pixels farther than ``band_sigmas * sigma``
        from the outline hold the hard coverage (0 or 1) and carry no gradient.
    """
    h, w = _image_size(image_size)
    _check_inputs(verts_px, faces)
    if not (sigma > 0 and math.isfinite(sigma)) or not (band_sigmas > 0):
        raise ValueError(f"sigma and band_sigmas must be positive, got {sigma}, {band_sigmas}")
    if not verts_px.is_floating_point():
        raise TypeError("verts_px must be a floating-point tensor")
    bsz, n_verts = verts_px.shape[:2]
    faces = faces.to(torch.int64)
    radius = band_sigmas * sigma
    dtype = verts_px.dtype
    dev = verts_px.device
    with torch.no_grad():
        v, faces, face_ok, topo = _prepare(verts_px, faces, face_mask, topology)
        area = _face_areas(v, faces)
        cover = _winding_coverage(v, faces, topo, face_ok, h, w, area)
        cover_flat = cover.reshape(-1)
        seg_b, seg_e, seg_ta, seg_tb = _outline_segments(v, cover, topo, face_ok, radius, area)
        n_seg = seg_b.numel()
        ev = topo.edge_verts
        vflat = v.reshape(-1, 2)
        ea = _gather_verts(vflat, seg_b, ev[seg_e, 0], n_verts)
        ed = _gather_verts(vflat, seg_b, ev[seg_e, 1], n_verts) - ea
        sa = ea + seg_ta[:, None] * ed
        sb = ea + seg_tb[:, None] * ed
        lo_xy = torch.minimum(sa, sb) - radius
        hi_xy = torch.maximum(sa, sb) + radius
        x0, x1 = _pixel_ranges(lo_xy[:, 0], hi_xy[:, 0], w)
        y0, y1 = _pixel_ranges(lo_xy[:, 1], hi_xy[:, 1], h)
        seg_geo = torch.cat([sa, sb - sa], dim=1).to(torch.float32)  # (S, 4)
        pix_base = seg_b * (h * w)
        n_pix = bsz * h * w
        r2 = float(radius) ** 2
        dmin = torch.full((n_pix,), math.inf, dtype=torch.float32, device=dev)
        cand_pix, cand_seg, cand_d = [], [], []
        for seg, ix, iy in _box_pairs(x0, x1, y0, y1, max_pairs):
            d2 = _segment_dist2_nograd(
                ix.to(torch.float32) + 0.5, iy.to(torch.float32) + 0.5, seg_geo.index_select(0, seg)
            )
            near = torch.nonzero(d2 < r2).squeeze(1)
            seg = seg.index_select(0, near)
            d2 = d2.index_select(0, near)
            pix = (
                pix_base.index_select(0, seg)
                + iy.index_select(0, near) * w
                + ix.index_select(0, near)
            )
            dmin.scatter_reduce_(0, pix, d2, reduce="amin")
            cand_pix.append(pix)
            cand_seg.append(seg)
            cand_d.append(d2)
        if cand_pix:
            pix = torch.cat(cand_pix)
            seg = torch.cat(cand_seg)
            d2 = torch.cat(cand_d)
            win = torch.nonzero(d2 == dmin.index_select(0, pix)).squeeze(1)
            best = torch.full((n_pix,), n_seg, dtype=torch.int64, device=dev)
            best.scatter_reduce_(
                0, pix.index_select(0, win), seg.index_select(0, win), reduce="amin"
            )
            band_pix = torch.nonzero(best < n_seg).squeeze(1)
            band_seg = best.index_select(0, band_pix)
        else:
            band_pix = torch.zeros(0, dtype=torch.int64, device=dev)
            band_seg = torch.zeros(0, dtype=torch.int64, device=dev)
        sign = torch.where(cover_flat.index_select(0, band_pix), 1.0, -1.0).to(dtype)
        rem = band_pix % (h * w)
        ppx = (rem % w).to(dtype) + 0.5
        ppy = torch.div(rem, w, rounding_mode="floor").to(dtype) + 0.5
        band_edge = seg_e.index_select(0, band_seg)
        ia = ev[band_edge, 0]
        ib = ev[band_edge, 1]
        ta = seg_ta.index_select(0, band_seg).to(dtype)[:, None]
        tb = seg_tb.index_select(0, band_seg).to(dtype)[:, None]
        band_batch = torch.div(band_pix, h * w, rounding_mode="floor")
        per_sample = [
            int(n)
            for n in torch.zeros(bsz, dtype=torch.int64, device=dev).index_add_(
                0, band_batch, torch.ones_like(band_batch)
            )
        ]
    # Differentiable part: band pixels only. Each sample is evaluated on its own slice so that
    # its values and gradients are bit-identical whatever the other samples hold (vectorised
    # transcendental kernels may round differently depending on an element's position).
    lo = 1.0 / (1.0 + math.exp(band_sigmas))
    vals = []
    start = 0
    for k, n_k in enumerate(per_sample):
        if n_k == 0:
            continue
        sl = slice(start, start + n_k)
        start += n_k
        vk = verts_px[k]
        pa = vk.index_select(0, ia[sl])  # (M_k, 2)
        e = vk.index_select(0, ib[sl]) - pa
        qa = pa + ta[sl] * e
        qb = pa + tb[sl] * e
        dist = _segment_distance(ppx[sl], ppy[sl], qa[:, 0], qa[:, 1], qb[:, 0], qb[:, 1])
        vals.append((torch.sigmoid(sign[sl] * dist / sigma) - lo) / (1.0 - 2.0 * lo))
    val = torch.cat(vals) if vals else verts_px.reshape(-1)[:0]
    out = torch.index_put(cover_flat.to(dtype), (band_pix,), val)
    return out.reshape(bsz, h, w)


def silhouette_iou_loss(
    soft: torch.Tensor,
    target: torch.Tensor,
    mask_valid: torch.Tensor | None = None,
) -> torch.Tensor:
    """Negative-IoU silhouette loss per sample: ``1 - |S_hat S|_1 / |S_hat + S - S_hat S|_1``.

    Args:
        soft: (B, H, W) rendered soft silhouette ``S_hat`` in [0, 1].
        target: (B, H, W) target mask ``S`` in [0, 1] (bool or float).
        mask_valid: optional (B, H, W) or (H, W) weights in [0, 1] (bool or float); pixels with
            weight 0 (e.g. unlabelled or ignored regions) do not count.

    Returns:
        (B,) loss in [0, 1]; 0 for a sample whose rendered and target silhouettes are both empty
        (within the valid region).
    """
    if soft.ndim != 3:
        raise ValueError(f"soft must be (B, H, W), got {tuple(soft.shape)}")
    if target.shape != soft.shape:
        raise ValueError(f"target {tuple(target.shape)} must match soft {tuple(soft.shape)}")
    t = target.to(soft.dtype)
    s = soft
    if mask_valid is not None:
        m = mask_valid.to(soft.dtype)
        if m.shape == soft.shape[1:]:
            m = m.expand_as(soft)
        if m.shape != soft.shape:
            raise ValueError(f"mask_valid must be (B, H, W) or (H, W), got {tuple(m.shape)}")
        s = s * m
        t = t * m
    inter = (s * t).sum(dim=(1, 2))
    union = (s + t - s * t).sum(dim=(1, 2))
    pos = union > 0
    return torch.where(
        pos, 1.0 - inter / torch.where(pos, union, torch.ones_like(union)), torch.zeros_like(union)
    )
