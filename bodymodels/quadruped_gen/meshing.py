"""Meshing the implicit body once: exactly left/right symmetric, watertight, manifold.

Only the left half (``x >= 0``) is meshed: marching cubes on a grid whose first slice lies on
the symmetry plane leaves an open surface whose boundary lies exactly on ``x = 0``. It is
remeshed isotropically (Botsch-Kobbelt, keeping the boundary), its boundary is coarsened to the
same edge length, remeshed again, and finally mirrored; the mirrored half shares the boundary
vertices, which closes the surface. The vertex mirror map is a by-product.

Build-time dependencies (imported lazily): ``scikit-image`` (marching cubes) and
``gpytoolbox`` (isotropic remeshing), both permissively licensed wheels.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from bodymodels.quadruped_gen.implicit import grid_field
from bodymodels.quadruped_gen.skeleton import BodyGeometry

__all__ = ["SymmetricMesh", "mesh_body", "mesh_stats", "boundary_loops"]

log = logging.getLogger(__name__)


@dataclass
class SymmetricMesh:
    """A closed triangle mesh with an exact mirror map.

    Attributes:
        vertices: (V,3) float64, body frame.
        faces: (F,3) int64, counter-clockwise seen from outside.
        mirror: (V,) int64, index of each vertex's mirror image (itself on ``x = 0``).
    """

    vertices: np.ndarray
    faces: np.ndarray
    mirror: np.ndarray


def _bounds(geom: BodyGeometry, margin: float) -> tuple[np.ndarray, np.ndarray]:
    pts = []
    for p in geom.primitives:
        r = max(p.a0, p.b0, p.a1, p.b1, p.c0, p.c1)
        for c in (p.p0, p.p1):
            pts.append(c - r)
            pts.append(c + r)
    pts = np.array(pts)
    return pts.min(0) - margin, pts.max(0) + margin


def _half_surface(geom: BodyGeometry, voxel: float) -> tuple[np.ndarray, np.ndarray]:
    from skimage.measure import marching_cubes

    lo, hi = _bounds(geom, 3 * voxel)
    xs = np.arange(0.0, hi[0] + voxel, voxel)
    ys = np.arange(lo[1], hi[1] + voxel, voxel)
    zs = np.arange(lo[2], hi[2] + voxel, voxel)
    vol = grid_field(geom, xs, ys, zs)
    verts, faces, _, _ = marching_cubes(vol, level=0.0, spacing=(voxel, voxel, voxel))
    verts = verts + np.array([0.0, ys[0], zs[0]])
    verts[np.abs(verts[:, 0]) < 1e-9, 0] = 0.0
    log.info("marching cubes: %d vertices, %d faces (voxel %.4f)", len(verts), len(faces), voxel)
    return verts.astype(np.float64), faces.astype(np.int64)


def boundary_loops(faces: np.ndarray) -> list[np.ndarray]:
    """Boundary loops of an open manifold mesh, each an ordered vertex array."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    key = {(int(a), int(b)) for a, b in e}
    nxt = {}
    for a, b in e:
        if (int(b), int(a)) not in key:
            nxt[int(a)] = int(b)
    loops, seen = [], set()
    for start in nxt:
        if start in seen:
            continue
        loop = [start]
        seen.add(start)
        v = nxt[start]
        while v != start:
            loop.append(v)
            seen.add(v)
            v = nxt[v]
        loops.append(np.array(loop, dtype=np.int64))
    return loops


def _coarsen_boundary(
    verts: np.ndarray, faces: np.ndarray, h: float
) -> tuple[np.ndarray, np.ndarray]:
    """Remove boundary vertices until boundary edges are about ``h`` long.

    Walking along each loop, a vertex is merged into its successor when the edge that would
    replace it (predecessor to successor) is shorter than ``h`` and the collapse keeps the
    mesh manifold (link condition). Boundary vertices never move, so the boundary stays on
    the symmetry plane.
    """
    faces = [list(f) for f in faces]
    vf: dict[int, set[int]] = {}
    for fi, f in enumerate(faces):
        for v in f:
            vf.setdefault(v, set()).add(fi)
    alive = np.ones(len(faces), dtype=bool)

    def neighbours(v: int) -> set[int]:
        out = set()
        for fi in vf[v]:
            out.update(faces[fi])
        out.discard(v)
        return out

    for loop in boundary_loops(np.array(faces)):
        loop = list(loop)
        i = 1
        while i < len(loop) and len(loop) > 8:
            p, a, b = loop[i - 1], loop[i], loop[(i + 1) % len(loop)]
            if np.linalg.norm(verts[p] - verts[b]) < h:
                shared = [fi for fi in vf[a] if b in faces[fi]]
                common = neighbours(a) & neighbours(b)
                if len(shared) == 1 and len(common) == 1:
                    fi0 = shared[0]
                    alive[fi0] = False
                    for v in faces[fi0]:
                        vf[v].discard(fi0)
                    for fi in list(vf[a]):
                        faces[fi] = [b if v == a else v for v in faces[fi]]
                        vf[b].add(fi)
                    vf[a] = set()
                    loop.pop(i)
                    continue
            i += 1
    faces_arr = np.array([f for f, ok in zip(faces, alive, strict=True) if ok], dtype=np.int64)
    used = np.unique(faces_arr)
    remap = -np.ones(len(verts), dtype=np.int64)
    remap[used] = np.arange(len(used))
    return verts[used], remap[faces_arr]


def _remesh(
    verts: np.ndarray, faces: np.ndarray, h: float, iters: int
) -> tuple[np.ndarray, np.ndarray]:
    from gpytoolbox import remesh_botsch

    u, g = remesh_botsch(
        np.ascontiguousarray(verts, dtype=np.float64),
        np.ascontiguousarray(faces, dtype=np.int32),
        iters,
        float(h),
        True,
    )
    return np.asarray(u, dtype=np.float64), np.asarray(g, dtype=np.int64)


def _mirror_close(verts: np.ndarray, faces: np.ndarray) -> SymmetricMesh:
    loops = boundary_loops(faces)
    if len(loops) != 1:
        raise RuntimeError(f"half mesh has {len(loops)} boundary loops, expected 1")
    bnd = np.zeros(len(verts), dtype=bool)
    bnd[loops[0]] = True
    verts = verts.copy()
    verts[bnd, 0] = 0.0
    if np.any(verts[~bnd, 0] <= 0):
        raise RuntimeError("half mesh has interior vertices on or across the symmetry plane")
    interior = np.where(~bnd)[0]
    n = len(verts)
    mirror_of = np.arange(n)
    mirror_of[interior] = n + np.arange(len(interior))
    mverts = verts[interior] * np.array([-1.0, 1.0, 1.0])
    all_verts = np.concatenate([verts, mverts])
    mfaces = mirror_of[faces][:, ::-1]
    all_faces = np.concatenate([faces, mfaces])
    mirror = np.arange(len(all_verts))
    mirror[interior] = n + np.arange(len(interior))
    mirror[n + np.arange(len(interior))] = interior
    return SymmetricMesh(all_verts, all_faces, mirror)


def mesh_stats(verts: np.ndarray, faces: np.ndarray) -> dict[str, float]:
    """Edge-manifoldness, closedness, Euler characteristic, volume and edge lengths."""
    e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    _, counts = np.unique(e, axis=0, return_counts=True)
    directed = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    _, dcounts = np.unique(directed, axis=0, return_counts=True)
    tri = verts[faces]
    vol = float(np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6.0)
    lengths = np.linalg.norm(verts[e[:, 0]] - verts[e[:, 1]], axis=1)
    return {
        "vertices": float(len(verts)),
        "faces": float(len(faces)),
        "edges_not_shared_by_two": float(np.sum(counts != 2)),
        "directed_edges_repeated": float(np.sum(dcounts != 1)),
        "euler": float(len(verts) - len(counts) + len(faces)),
        "volume": vol,
        "edge_min": float(lengths.min()),
        "edge_mean": float(lengths.mean()),
        "edge_max": float(lengths.max()),
    }


def mesh_body(
    geom: BodyGeometry, target_vertices: int = 3600, voxel: float | None = None, iters: int = 10
) -> SymmetricMesh:
    """Mesh the body's implicit surface to about ``target_vertices`` vertices.

    Args:
        geom: the (meshing) body.
        target_vertices: wanted vertex count of the closed mesh.
        voxel: marching-cubes grid spacing (default: body length / 220).
        iters: remeshing iterations per pass.

    Returns:
        A :class:`SymmetricMesh` (genus 0, closed, outward-oriented).
    """
    voxel = voxel or geom.anatomy.body_length / 220.0
    hv, hf = _half_surface(geom, voxel)
    tri = hv[hf]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area_half = 0.5 * np.linalg.norm(cross, axis=1).sum()
    # Botsch-Kobbelt's mean edge ends near 0.7 h: aim the target length accordingly
    h = 1.45 * float(np.sqrt(2 * (2 * area_half) / (np.sqrt(3) * target_vertices)))
    mesh = None
    for _attempt in range(4):
        v, f = _remesh(hv, hf, h, iters)
        v, f = _coarsen_boundary(v, f, h)
        v, f = _remesh(v, f, h, iters)
        mesh = _mirror_close(v, f)
        nv = len(mesh.vertices)
        log.info("remesh h=%.4f -> %d vertices", h, nv)
        if abs(nv - target_vertices) < 0.04 * target_vertices:
            break
        h *= float(np.sqrt(nv / target_vertices))
    assert mesh is not None
    st = mesh_stats(mesh.vertices, mesh.faces)
    if st["volume"] < 0:
        mesh.faces = mesh.faces[:, ::-1].copy()
    return mesh
