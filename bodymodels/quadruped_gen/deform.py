"""Map the template mesh of one body onto any other body, keeping the topology.

Every body has the same primitives in the same order (:func:`~.skeleton.build_geometry`). A
primitive defines a local frame; a point expressed in the source primitive's frame is mapped to
the target primitive's frame with the local scalings: along the axis by the length ratio (caps
by the cap-radius ratio), across it by the cross-section ratios at the same axial parameter.
The per-primitive maps are blended with smooth per-vertex weights (a soft-min of the distances
to the primitives, diffused over the mesh). Finally the vertices are projected onto the target's
own implicit surface (a few bounded Newton steps along the field gradient).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from bodymodels.quadruped_gen.implicit import part_fields, primitive_distance
from bodymodels.quadruped_gen.skeleton import BodyGeometry

__all__ = ["PrimitiveArrays", "primitive_arrays", "deformation_weights", "Deformer",
           "vertex_adjacency"]  # fmt: skip


@dataclass
class PrimitiveArrays:
    """Primitive parameters stacked over the ``P`` primitives of a body.

    Attributes:
        p0: (P,3) origins; frame: (P,3,3) columns u, s, n; length: (P,);
        a0, b0, a1, b1, c0, c1: (P,) radii (see :class:`~.skeleton.Primitive`).
    """

    p0: np.ndarray
    frame: np.ndarray
    length: np.ndarray
    a0: np.ndarray
    b0: np.ndarray
    a1: np.ndarray
    b1: np.ndarray
    c0: np.ndarray
    c1: np.ndarray


def primitive_arrays(geom: BodyGeometry) -> PrimitiveArrays:
    """Stack the primitives of ``geom``."""
    pr = geom.primitives

    def col(name: str) -> np.ndarray:
        return np.array([getattr(p, name) for p in pr], dtype=np.float64)

    return PrimitiveArrays(
        p0=np.stack([p.p0 for p in pr]), frame=np.stack([p.frame for p in pr]),
        length=col("length"), a0=col("a0"), b0=col("b0"), a1=col("a1"), b1=col("b1"),
        c0=col("c0"), c1=col("c1"),
    )  # fmt: skip


def vertex_adjacency(faces: np.ndarray, n: int) -> sp.csr_matrix:
    """(n,n) symmetric 0/1 vertex adjacency of a triangle mesh."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    a = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n)).tocsr()
    a = ((a + a.T) > 0).astype(np.float64)
    return a.tocsr()


def deformation_weights(
    geom: BodyGeometry,
    verts: np.ndarray,
    faces: np.ndarray,
    tau: float | None = None,
    smooth_iters: int = 6,
    max_influences: int = 6,
) -> np.ndarray:
    """(V,P) blend weights of the per-primitive maps, rows sum to 1.

    Args:
        geom: the body the mesh was made from.
        verts: (V,3) its mesh vertices.
        faces: (F,3) triangles.
        tau: soft-min temperature, metres (default 1.5 % of the body length).
        smooth_iters: rounds of neighbour averaging over the mesh.
        max_influences: primitives kept per vertex.

    A vertex whose nearest primitive belongs to a limb, an ear or the tail gets weights only
    on that part and on the core (so a tail touching a thigh never drags it along).
    """
    tau = tau or 0.005 * geom.anatomy.body_length
    d = np.stack([primitive_distance(p, verts) for p in geom.primitives], axis=1)
    # a vertex of a limb, ear or the tail only follows its own part and the core
    groups = np.array([p.group for p in geom.primitives])
    own = groups[np.argmin(d, axis=1)]
    allowed = (groups[None, :] == own[:, None]) | (groups[None, :] == "core")
    allowed |= own[:, None] == "core"
    d = np.where(allowed, d, np.inf)
    w = np.exp(-(d - d.min(1, keepdims=True)) / tau)
    w /= w.sum(1, keepdims=True)
    adj = vertex_adjacency(faces, len(verts))
    deg = np.asarray(adj.sum(1)).ravel()
    for _ in range(smooth_iters):
        w = 0.5 * w + 0.5 * (adj @ w) / deg[:, None]
    if max_influences < w.shape[1]:
        cut = -np.sort(-w, axis=1)[:, max_influences - 1 : max_influences]
        w = np.where(w >= cut, w, 0.0)
    return w / w.sum(1, keepdims=True)


class Deformer:
    """Maps the template mesh of a source body onto target bodies.

    Args:
        source: the body the template was meshed from.
        verts: (V,3) template vertices.
        faces: (F,3) template faces.
        weights: (V,P) blend weights (default :func:`deformation_weights`).
        mirror: optional (V,) vertex mirror map; when given, every output is made exactly
            left/right symmetric (mid-line vertices stay on ``x = 0``).
    """

    def __init__(
        self,
        source: BodyGeometry,
        verts: np.ndarray,
        faces: np.ndarray,
        weights: np.ndarray | None = None,
        mirror: np.ndarray | None = None,
    ) -> None:
        self.source = source
        self.mirror = None if mirror is None else np.asarray(mirror, dtype=np.int64)
        self.verts = np.asarray(verts, dtype=np.float64)
        self.faces = np.asarray(faces, dtype=np.int64)
        self.weights = deformation_weights(source, verts, faces) if weights is None else weights
        src = primitive_arrays(source)
        self._src = src
        # local coordinates of every vertex in every source primitive: (P,V,3)
        self._q = np.einsum("pvk,pkc->pvc", self.verts[None] - src.p0[:, None], src.frame)
        length = np.maximum(src.length, 1e-12)[:, None]
        traw = self._q[:, :, 0] / length
        self._tclip = np.where(src.length[:, None] > 0, np.clip(traw, 0.0, 1.0), 0.0)
        self._before = self._q[:, :, 0] < 0
        self._after = (self._q[:, :, 0] > src.length[:, None]) & (src.length[:, None] > 0)
        self._after |= (src.length[:, None] == 0) & (self._q[:, :, 0] > 0)
        self._mask = self.weights.T > 0  # (P,V)
        f = self.faces
        edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
        elen = np.linalg.norm(self.verts[edges[:, 0]] - self.verts[edges[:, 1]], axis=1)
        self._edge_len = float(np.median(elen))
        groups = np.array([p.group for p in source.primitives])
        dist = np.stack([primitive_distance(p, self.verts) for p in source.primitives], axis=1)
        own = groups[np.argmin(dist, axis=1)]
        self._group_vertices = {g: np.where(own == g)[0] for g in set(own) if g != "core"}

    def blend(self, target: BodyGeometry) -> np.ndarray:
        """(V,3) template vertices mapped by the blended per-primitive maps (no projection)."""
        s, t = self._src, primitive_arrays(target)
        tc = self._tclip
        a_s = s.a0[:, None] + (s.a1 - s.a0)[:, None] * tc
        b_s = s.b0[:, None] + (s.b1 - s.b0)[:, None] * tc
        a_t = t.a0[:, None] + (t.a1 - t.a0)[:, None] * tc
        b_t = t.b0[:, None] + (t.b1 - t.b0)[:, None] * tc
        q = self._q
        qu = np.where(
            self._before, q[:, :, 0] * (t.c0 / s.c0)[:, None],
            np.where(self._after, t.length[:, None] + (q[:, :, 0] - s.length[:, None])
                     * (t.c1 / s.c1)[:, None], tc * t.length[:, None]),
        )  # fmt: skip
        # ellipsoids (length 0) scale the axial coordinate by the cap ratio on both sides
        ell = s.length == 0
        if ell.any():
            qu[ell] = q[ell, :, 0] * (t.c0 / s.c0)[ell, None]
        qs = q[:, :, 1] * a_t / a_s
        qn = q[:, :, 2] * b_t / b_s
        qt = np.stack([qu, qs, qn], axis=-1)
        mapped = t.p0[:, None] + np.einsum("pkc,pvc->pvk", t.frame, qt)  # (P,V,3)
        return np.einsum("vp,pvk->vk", self.weights, mapped)

    def __call__(self, target: BodyGeometry, project_steps: int = 2) -> np.ndarray:
        """(V,3) template mapped onto ``target``, projected onto its implicit surface.

        Args:
            target: the body to produce.
            project_steps: Newton steps toward the target's zero level set; each moves a
                vertex at most a third of the template's median edge length scaled by the
                target/source body-length ratio.
        """
        x = self._symmetric(self.blend(target))
        if project_steps <= 0:
            return x
        cap = self._edge_len / 3.0 * target.anatomy.body_length / self.source.anatomy.body_length
        eps = 1e-4 * target.anatomy.body_length
        nv = len(x)
        for _ in range(project_steps):
            pts = np.concatenate([x] + [x + eps * np.eye(3)[i] for i in range(3)])
            parts = part_fields(target, pts)
            # a vertex of a limb, an ear or the tail is projected onto its own part (joined to
            # the core), never onto a neighbouring part it happens to touch
            full = np.min(np.stack(list(parts.values())), axis=0)
            f = full.copy()
            for g, idx in self._group_vertices.items():
                sel = np.concatenate([idx + k * nv for k in range(4)])
                f[sel] = parts[g][sel]
            f = f.reshape(4, -1)
            g = (f[1:] - f[0]).T / eps
            step = -(f[0] / np.maximum((g * g).sum(1), 1e-12))[:, None] * g
            norm = np.linalg.norm(step, axis=1, keepdims=True)
            step *= np.minimum(1.0, cap / np.maximum(norm, 1e-12))
            x = self._symmetric(x + step)
        return x

    def _symmetric(self, x: np.ndarray) -> np.ndarray:
        if self.mirror is None:
            return x
        return 0.5 * (x + x[self.mirror] * np.array([-1.0, 1.0, 1.0]))
