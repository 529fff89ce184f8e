"""The model mesh: Anny's body surface and eyes, decimated to SMPL's resolution by
mirror-symmetric half-edge collapses that keep a subset of Anny's vertices."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "Resampling",
    "build_resampling",
    "decimate_symmetric",
    "feature_size",
    "mesh_components",
    "mirror_map",
]


def mesh_components(faces: np.ndarray, num_vertices: int) -> np.ndarray:
    """(V,) connected-component label of each vertex (union-find over the faces)."""
    parent = np.arange(num_vertices)

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for a, b in np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]]]):
        ra, rb = find(a), find(b)
        if ra != rb:
            parent[max(ra, rb)] = min(ra, rb)
    roots = np.array([find(i) for i in range(num_vertices)])
    _, labels = np.unique(roots, return_inverse=True)
    return labels


def mirror_map(verts: np.ndarray, tol: float = 5e-4) -> np.ndarray:
    """(V,) index of each vertex's mirror image (x -> -x); raises if the mesh is not symmetric."""
    from scipy.spatial import cKDTree

    dist, idx = cKDTree(verts).query(verts * np.array([-1.0, 1.0, 1.0]))
    if dist.max() > tol or not np.array_equal(idx[idx], np.arange(len(verts))):
        raise RuntimeError(f"Anny's mesh is not left/right symmetric (max {dist.max():.2e} m)")
    return idx


def feature_size(verts: np.ndarray, faces: np.ndarray, mirror: np.ndarray) -> np.ndarray:
    """(V,) local feature size (m): radius of curvature from the normal variation along edges,
    clamped to [5 mm, 10 cm] and made mirror-symmetric."""
    import trimesh

    mesh = trimesh.Trimesh(verts, faces, process=False)
    n = mesh.vertex_normals
    e = mesh.edges_unique
    k = np.linalg.norm(n[e[:, 0]] - n[e[:, 1]], axis=1) / np.linalg.norm(
        verts[e[:, 0]] - verts[e[:, 1]], axis=1
    )
    kappa = np.zeros(len(verts))
    np.maximum.at(kappa, e[:, 0], k)
    np.maximum.at(kappa, e[:, 1], k)
    kappa = 0.5 * (kappa + kappa[mirror])
    return np.clip(1.0 / np.maximum(kappa, 1e-6), 0.005, 0.1)


def decimate_symmetric(
    verts: np.ndarray, faces: np.ndarray, mirror: np.ndarray, target: int, size: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Mirror-symmetric half-edge-collapse decimation that keeps a subset of the vertices.

    Edges are collapsed shortest first, length measured in units of ``size`` (so regions with
    small features keep more vertices); each collapse is applied together with its mirror
    image, keeps the surface a closed, consistently oriented 2-manifold (link condition), and
    is refused when it would flip a triangle or create a sliver.

    Args:
        verts: (V,3). faces: (F,3) closed manifold triangles.
        mirror: (V,) involution, the mirror image of each vertex.
        target: number of vertices to keep.
        size: (V,) local length scale.

    Returns:
        kept: (V',) sorted indices of the kept vertices.
        faces: (F',3) triangles in the kept numbering (orientation preserved).
    """
    import heapq

    nv = len(verts)
    faces = faces.copy()
    face_alive = np.ones(len(faces), bool)
    vert_faces: list[set[int]] = [set() for _ in range(nv)]
    for fi, tri in enumerate(faces):
        for v in tri:
            vert_faces[v].add(fi)
    alive = np.ones(nv, bool)
    weight = np.ones(nv)  # how many original vertices each kept vertex stands for
    on_mid = mirror == np.arange(nv)

    def ring(v: int) -> set[int]:
        out: set[int] = set()
        for fi in vert_faces[v]:
            out.update(int(x) for x in faces[fi])
        out.discard(v)
        return out

    def can_collapse(r: int, k: int) -> bool:
        """Whether vertex ``r`` can be merged into its neighbour ``k``."""
        nr, nk = ring(r), ring(k)
        if k not in nr:
            return False
        shared = [fi for fi in vert_faces[r] if k in faces[fi]]
        if len(shared) != 2:
            return False
        opposite = {int(v) for fi in shared for v in faces[fi] if v not in (r, k)}
        if (nr & nk) != opposite or len(nr | nk) <= 4:
            return False
        for fi in vert_faces[r]:
            if fi in shared:
                continue
            tri = faces[fi]
            p0 = verts[tri]
            p1 = verts[np.where(tri == r, k, tri)]
            n0 = np.cross(p0[1] - p0[0], p0[2] - p0[0])
            n1 = np.cross(p1[1] - p1[0], p1[2] - p1[0])
            a0, a1 = np.linalg.norm(n0), np.linalg.norm(n1)
            if a1 < 1e-14 or n0 @ n1 < 0.3 * a0 * a1:
                return False
            edges = np.linalg.norm(p1 - p1[[1, 2, 0]], axis=1)
            if a1 / (edges**2).max() < 0.05:  # sliver (smallest angle below ~6 degrees)
                return False
        return True

    def collapse(r: int, k: int) -> tuple:
        touched = list(vert_faces[r])
        verts_touched = {int(v) for fi in touched for v in faces[fi]}
        undo = (r, k, [(fi, faces[fi].copy(), face_alive[fi]) for fi in touched],
                {v: set(vert_faces[v]) for v in verts_touched}, weight[k])  # fmt: skip
        for fi in touched:
            if k in faces[fi]:
                face_alive[fi] = False
                for v in faces[fi]:
                    vert_faces[v].discard(fi)
            else:
                faces[fi][faces[fi] == r] = k
                vert_faces[k].add(fi)
        vert_faces[r].clear()
        alive[r] = False
        weight[k] += weight[r]
        return undo

    def restore(undo: tuple) -> None:
        r, k, touched, rings, wk = undo
        for fi, tri, fa in touched:
            faces[fi] = tri
            face_alive[fi] = fa
        for v, fs in rings.items():
            vert_faces[v] = fs
        alive[r] = True
        weight[k] = wk

    heap: list[tuple[float, int, int]] = []

    def push(a: int, b: int) -> None:
        a, b = min(a, b), max(a, b)
        cost = np.linalg.norm(verts[a] - verts[b]) / (0.5 * (size[a] + size[b]))
        heapq.heappush(heap, (float(cost), a, b))

    for tri in faces:
        for i in range(3):
            if tri[i] < tri[(i + 1) % 3]:
                push(int(tri[i]), int(tri[(i + 1) % 3]))
    count = nv
    while count > target and heap:
        _, a, b = heapq.heappop(heap)
        if not (alive[a] and alive[b]) or b not in ring(a) or mirror[a] == b:
            continue
        if on_mid[a] != on_mid[b]:  # remove the off-plane vertex and its mirror image
            k, r = (a, b) if on_mid[a] else (b, a)
            options = [[(r, k), (int(mirror[r]), k)]]
        else:
            first = [(b, a), (a, b)] if weight[b] <= weight[a] else [(a, b), (b, a)]
            if on_mid[a]:
                options = [[op] for op in first]
            else:
                options = [[(r, k), (int(mirror[r]), int(mirror[k]))] for r, k in first]
        for ops in options:
            undos = []
            for r, k in ops:
                if not can_collapse(r, k):
                    break
                undos.append(collapse(r, k))
            if len(undos) < len(ops):
                for u in reversed(undos):
                    restore(u)
                continue
            for _, k in ops:
                for x in ring(k):
                    push(k, x)
            count -= len(ops)
            break
    kept = np.flatnonzero(alive)
    remap = -np.ones(nv, np.int64)
    remap[kept] = np.arange(len(kept))
    return kept, remap[faces[face_alive]]


@dataclass
class Resampling:
    """The model mesh: a subset of Anny's full-resolution vertices with new triangles."""

    index: np.ndarray  # (V',) Anny vertex of each model vertex
    faces: np.ndarray  # (F',3) model triangles
    mirror: np.ndarray  # (V',) model vertex mirroring each model vertex

    def take(self, x: np.ndarray, axis: int = 0) -> np.ndarray:
        return np.take(x, self.index, axis=axis)


def build_resampling(verts: np.ndarray, faces: np.ndarray, target: int | None):
    """Drop the mouth-interior component and decimate the rest to ``target`` vertices.

    Args:
        verts: (V,3) mean T-posed Anny body, body frame. faces: (F,3) Anny triangles.
        target: vertices to keep (``None``: full resolution).

    Returns:
        (Resampling, info dict).
    """
    import trimesh

    labels = mesh_components(faces, len(verts))
    sizes = np.bincount(labels)
    body = int(sizes.argmax())
    top = verts[labels == body, 1].max()
    keep_labels, info = [body], {"anny_components": sorted(int(s) for s in sizes)}
    for lab in range(len(sizes)):
        if lab == body:
            continue
        centre = verts[labels == lab].mean(0)
        if abs(centre[0]) > 0.015 and centre[1] > top - 0.2:  # an eyeball, off the mid-plane
            keep_labels.append(lab)
        else:  # the mouth cavity (teeth/tongue), on the mid-plane inside the head
            info["dropped_component_vertices"] = int(sizes[lab])
    if len(keep_labels) != 3 or len(sizes) != 4:
        raise RuntimeError(f"unexpected Anny mesh components {sizes.tolist()}")
    vid = np.flatnonzero(np.isin(labels, keep_labels))
    remap = -np.ones(len(verts), np.int64)
    remap[vid] = np.arange(len(vid))
    sub_faces = remap[faces[np.isin(labels[faces[:, 0]], keep_labels)]]
    sub_verts = verts[vid]
    mirror = mirror_map(sub_verts)
    if target is None or target >= len(vid):
        kept, new_faces = np.arange(len(vid)), sub_faces
    else:
        size = np.sqrt(feature_size(sub_verts, sub_faces, mirror))
        kept, new_faces = decimate_symmetric(sub_verts, sub_faces, mirror, target, size)
    pos = -np.ones(len(vid), np.int64)
    pos[kept] = np.arange(len(kept))
    res = Resampling(vid[kept], new_faces.astype(np.int64), pos[mirror[kept]])
    mesh = trimesh.Trimesh(verts[res.index], res.faces, process=False)
    if not (mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0):
        raise RuntimeError("the model mesh is not a closed, outward-oriented manifold")
    if (res.mirror < 0).any():
        raise RuntimeError("decimation broke the mirror symmetry")
    info.update(vertices=int(len(res.index)), faces=int(len(res.faces)),
                mean_edge_m=float(mesh.edges_unique_length.mean()),
                max_edge_m=float(mesh.edges_unique_length.max()))  # fmt: skip
    return res, info
