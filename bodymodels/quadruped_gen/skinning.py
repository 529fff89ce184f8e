"""Skinning weights by bone heat (Baran & Popovic 2007) on the template mesh.

For every joint ``j`` the weight field solves ``(L + M H) w_j = M H p_j`` with ``L`` the
cotangent Laplacian, ``M`` the lumped vertex areas, ``H = diag(1 / d_v^2)`` the "heat" of each
vertex from its nearest *visible* bone (the segment to that bone stays inside the body) at
distance ``d_v``, and ``p_j`` the indicator of vertices whose nearest visible bone is ``j``'s.
One sparse factorisation serves all 35 right-hand sides. Weights are then clipped at zero,
limited to the largest four per vertex and renormalised, and averaged with their mirror images
so the rig is exactly left/right symmetric.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import factorized

from bodymodels.quadruped_gen.implicit import body_field
from bodymodels.quadruped_gen.skeleton import BodyGeometry

__all__ = ["cotangent_laplacian", "lumped_mass", "bone_heat_weights", "JOINT_GROUP",
           "MIRROR_JOINT"]  # fmt: skip

#: body part of each joint's bone (used to prefer bones of the vertex's own part)
JOINT_GROUP = (["core"] * 7 + ["leg_fl"] * 4 + ["leg_fr"] * 4 + ["core"] * 2 + ["leg_rl"] * 4
               + ["leg_rr"] * 4 + ["tail"] * 7 + ["core", "ear_l", "ear_r"])  # fmt: skip
#: left/right partner of every joint (itself on the mid-line)
MIRROR_JOINT = np.array(
    list(range(7))
    + [11, 12, 13, 14, 7, 8, 9, 10, 15, 16, 21, 22, 23, 24, 17, 18, 19, 20]
    + list(range(25, 33))
    + [34, 33]
)


def cotangent_laplacian(verts: np.ndarray, faces: np.ndarray) -> sp.csr_matrix:
    """(V,V) positive semi-definite cotangent Laplacian ``L`` (``x^T L x`` = Dirichlet energy)."""
    n = len(verts)
    rows, cols, vals = [], [], []
    for i, j, k in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
        a, b, c = faces[:, i], faces[:, j], faces[:, k]
        u = verts[a] - verts[c]
        v = verts[b] - verts[c]
        sin = np.maximum(np.linalg.norm(np.cross(u, v), axis=1), 1e-12)
        cot = np.einsum("ij,ij->i", u, v) / sin
        rows += [a, b]
        cols += [b, a]
        vals += [-0.5 * cot, -0.5 * cot]
    off = sp.coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                        shape=(n, n)).tocsr()  # fmt: skip
    diag = -np.asarray(off.sum(1)).ravel()
    return (off + sp.diags(diag)).tocsr()


def lumped_mass(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V,) one third of the area of the faces around each vertex."""
    tri = verts[faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    m = np.zeros(len(verts))
    for i in range(3):
        np.add.at(m, faces[:, i], area / 3.0)
    return m


def _segment_distance(points: np.ndarray, a: np.ndarray, b: np.ndarray):
    ab = b - a
    t = np.clip(((points - a) @ ab) / max(float(ab @ ab), 1e-12), 0.0, 1.0)
    closest = a + t[:, None] * ab
    return np.linalg.norm(points - closest, axis=1), closest


def bone_heat_weights(
    geom: BodyGeometry,
    verts: np.ndarray,
    faces: np.ndarray,
    vertex_group: list[str] | np.ndarray,
    mirror: np.ndarray,
    max_influences: int = 4,
    other_part_penalty: float = 1.6,
    candidates: int = 5,
) -> np.ndarray:
    """(V,35) skinning weights, rows sum to 1, at most ``max_influences`` non-zeros per row.

    Args:
        geom: the body the mesh was made from (skeleton and implicit field for visibility).
        verts: (V,3) mesh vertices; faces: (F,3).
        vertex_group: (V,) body part of each vertex (``core``, ``leg_fl``, ``tail``, ...);
            bones of other parts count as ``other_part_penalty`` times farther.
        mirror: (V,) vertex mirror map (exact symmetry of the result).
        max_influences: non-zero weights kept per vertex.
        candidates: nearest bones tested for visibility per vertex.
    """
    nv = len(verts)
    dist = np.zeros((nv, 35))
    closest = np.zeros((nv, 35, 3))
    for j in range(35):
        best = np.full(nv, np.inf)
        for end in geom.bone_ends[j]:
            d, c = _segment_distance(verts, geom.joints[j], np.asarray(end))
            better = d < best
            best = np.where(better, d, best)
            closest[better, j] = c[better]
        dist[:, j] = best
    vg = np.asarray(vertex_group)
    penalty = np.where(vg[:, None] == np.array(JOINT_GROUP)[None, :], 1.0, other_part_penalty)
    eff = dist * penalty
    order = np.argsort(eff, axis=1)[:, :candidates]
    # visibility: the segment from (slightly inside) the vertex to the bone stays inside
    inward = 0.004 * geom.anatomy.body_length
    ts = np.linspace(0.0, 1.0, 9)[1:-1]
    visible = np.zeros((nv, candidates), dtype=bool)
    nrm = _vertex_normals(verts, faces)
    start = verts - inward * nrm
    for c in range(candidates):
        j = order[:, c]
        end = closest[np.arange(nv), j]
        pts = start[None] + ts[:, None, None] * (end - start)[None]
        f = body_field(geom, pts.reshape(-1, 3)).reshape(len(ts), nv)
        visible[:, c] = np.all(f < 0.0, axis=0)
    first = np.where(visible.any(1), np.argmax(visible, axis=1), 0)
    nearest = order[np.arange(nv), first]
    d_near = np.maximum(dist[np.arange(nv), nearest], 0.01 * geom.anatomy.body_length)
    heat = 1.0 / d_near**2
    lap = cotangent_laplacian(verts, faces)
    mass = lumped_mass(verts, faces)
    mh = sp.diags(mass * heat)
    solve = factorized((lap + mh).tocsc())
    w = np.zeros((nv, 35))
    for j in range(35):
        p = (nearest == j).astype(np.float64)
        if p.any():
            w[:, j] = solve(mass * heat * p)
    w = np.clip(w, 0.0, None)
    # exact left/right symmetry: the weight of joint j at v equals that of mirror(j) at mirror(v)
    w = 0.5 * (w + w[mirror][:, MIRROR_JOINT])
    return limit_influences(w, max_influences, mirror)


def limit_influences(w: np.ndarray, k: int, mirror: np.ndarray | None = None) -> np.ndarray:
    """Keep the ``k`` largest entries of each row, renormalise to sum 1.

    With a vertex ``mirror`` map (and left/right symmetric ``w``), a mid-line vertex never
    keeps only one of two equal left/right weights: such a tied pair at the cut is dropped.
    """
    w = np.asarray(w, dtype=np.float64).copy()
    if k < w.shape[1]:
        order = np.argsort(-w, axis=1, kind="stable")
        keep = np.zeros_like(w, dtype=bool)
        np.put_along_axis(keep, order[:, :k], True, axis=1)
        if mirror is not None:
            seam = np.where(mirror == np.arange(len(w)))[0]
            for v in seam:
                for j in np.where(keep[v])[0]:
                    pj = MIRROR_JOINT[j]
                    if pj != j and not keep[v, pj] and w[v, pj] > 0:
                        keep[v, j] = False
        w = np.where(keep, w, 0.0)
    s = w.sum(1, keepdims=True)
    if np.any(s <= 0):
        raise RuntimeError("a vertex has no skinning weight")
    return w / s


def _vertex_normals(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    tri = verts[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    vn = np.zeros_like(verts)
    for i in range(3):
        np.add.at(vn, faces[:, i], fn)
    return vn / np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-12)
