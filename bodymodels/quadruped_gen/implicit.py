"""Implicit surface of a body: smooth union of tapered elliptic capsules and ellipsoids.

Each primitive gives an approximate signed distance (metres, negative inside). Primitives of a
group (a leg, an ear, the tail, the core = torso + neck + head) are joined with a polynomial
smooth minimum of radius ``k``; every group then joins the core with its own blend radius, and
the groups are combined with a hard minimum (so the two front legs never web together).
"""

from __future__ import annotations

import numpy as np

from bodymodels.quadruped_gen.skeleton import BodyGeometry, Primitive

__all__ = [
    "primitive_distance",
    "primitive_local",
    "smooth_min",
    "body_field",
    "grid_field",
    "part_fields",
    "field_gradient",
]


def primitive_local(prim: Primitive, points: np.ndarray) -> np.ndarray:
    """(N,3) points -> (N,3) local coordinates ``(along u, along s, along n)`` from ``p0``."""
    return (points - prim.p0) @ prim.frame


def primitive_distance(prim: Primitive, points: np.ndarray) -> np.ndarray:
    """Approximate signed distance of (N,3) points to a primitive, metres (negative inside).

    The cross-section half-axes are interpolated at the clamped axial parameter; beyond the
    ends the axial excess is measured against the cap radius. The ellipsoidal distance uses
    the first-order estimate ``k0 (k0 - 1) / k1`` (exact on the axes, smooth everywhere).
    """
    q = primitive_local(prim, points)
    if prim.length > 0:
        t = np.clip(q[:, 0] / prim.length, 0.0, 1.0)
    else:
        t = np.zeros(len(q))
    a = prim.a0 + (prim.a1 - prim.a0) * t
    b = prim.b0 + (prim.b1 - prim.b0) * t
    excess = q[:, 0] - t * prim.length
    c = np.where(excess < 0, prim.c0, prim.c1)
    r = np.stack([c, a, b], axis=1)
    qq = np.stack([excess, q[:, 1], q[:, 2]], axis=1)
    k0 = np.linalg.norm(qq / r, axis=1)
    k1 = np.linalg.norm(qq / (r * r), axis=1)
    small = k1 < 1e-12
    k1 = np.where(small, 1.0, k1)
    d = k0 * (k0 - 1.0) / k1
    return np.where(small, -np.min(r, axis=1), d)


def smooth_min(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    """Polynomial smooth minimum of two distance fields with blend radius ``k`` (metres)."""
    if k <= 0:
        return np.minimum(a, b)
    h = np.clip(k - np.abs(a - b), 0.0, None) / k
    return np.minimum(a, b) - h * h * k * 0.25


_FAR = 1e3  # stands for "far outside" where a primitive is culled


def _primitive_box(prim: Primitive, margin: float) -> tuple[np.ndarray, np.ndarray]:
    r = max(prim.a0, prim.b0, prim.a1, prim.b1, prim.c0, prim.c1) + margin
    lo = np.minimum(prim.p0, prim.p1) - r
    hi = np.maximum(prim.p0, prim.p1) + r
    return lo, hi


def _group_field(prims: list[Primitive], points: np.ndarray, margin: float) -> np.ndarray:
    f = np.full(len(points), _FAR)
    for p in prims:
        lo, hi = _primitive_box(p, margin)
        inside = np.all((points >= lo) & (points <= hi), axis=1)
        if not inside.any():
            continue
        d = np.full(len(points), _FAR)
        d[inside] = primitive_distance(p, points[inside])
        f = smooth_min(f, d, p.k)
    return f


def body_field(geom: BodyGeometry, points: np.ndarray, chunk: int = 200_000) -> np.ndarray:
    """Signed field of the whole body at (N,3) points (metres; negative inside).

    Primitives are evaluated only inside their bounding box grown by the largest blend
    radius; farther away they cannot change the union near the surface.

    Args:
        geom: the body.
        points: (N,3) query points, body frame.
        chunk: points evaluated per batch (memory bound).

    Returns:
        (N,) field values (large positive far from the body).
    """
    points = np.asarray(points, dtype=np.float64)
    groups: dict[str, list[Primitive]] = {}
    for p in geom.primitives:
        groups.setdefault(p.group, []).append(p)
    margin = 1.05 * max([p.k for p in geom.primitives] + list(geom.group_k.values()))
    out = np.empty(len(points))
    for i in range(0, len(points), chunk):
        pts = points[i : i + chunk]
        core = _group_field(groups["core"], pts, margin)
        total = core.copy()
        for g, prims in groups.items():
            if g == "core":
                continue
            gf = _group_field(prims, pts, margin)
            total = np.minimum(total, smooth_min(core, gf, geom.group_k[g]))
        out[i : i + chunk] = total
    return out


def part_fields(geom: BodyGeometry, points: np.ndarray) -> dict[str, np.ndarray]:
    """Field of each part joined to the core, at (N,3) points.

    Returns:
        group name -> (N,) values; ``"core"`` is the core alone, every other group ``g`` is
        ``smooth_min(core, g, group_k[g])``. Their minimum is :func:`body_field`.
    """
    points = np.asarray(points, dtype=np.float64)
    groups: dict[str, list[Primitive]] = {}
    for p in geom.primitives:
        groups.setdefault(p.group, []).append(p)
    margin = 1.05 * max([p.k for p in geom.primitives] + list(geom.group_k.values()))
    core = _group_field(groups["core"], points, margin)
    out = {"core": core}
    for g, prims in groups.items():
        if g != "core":
            out[g] = smooth_min(core, _group_field(prims, points, margin), geom.group_k[g])
    return out


def grid_field(
    geom: BodyGeometry, xs: np.ndarray, ys: np.ndarray, zs: np.ndarray, coarse: int = 4
) -> np.ndarray:
    """:func:`body_field` on the grid ``xs x ys x zs``, exact only near the surface.

    The field is first sampled every ``coarse`` grid steps and interpolated; grid points whose
    interpolated value lies within a band of 2.5 coarse steps of the surface are evaluated
    exactly. Farther points keep the interpolated value, whose sign is right, which is all
    marching cubes needs there.

    Returns:
        (len(xs), len(ys), len(zs)) field values.
    """
    from scipy.ndimage import map_coordinates

    step = float(xs[1] - xs[0])
    cx, cy, cz = xs[::coarse], ys[::coarse], zs[::coarse]
    cx = np.append(cx, cx[-1] + coarse * step)
    cy = np.append(cy, cy[-1] + coarse * step)
    cz = np.append(cz, cz[-1] + coarse * step)
    cgrid = np.stack(np.meshgrid(cx, cy, cz, indexing="ij"), axis=-1).reshape(-1, 3)
    cval = body_field(geom, cgrid).reshape(len(cx), len(cy), len(cz))
    idx = (
        np.stack(
            np.meshgrid(np.arange(len(xs)), np.arange(len(ys)), np.arange(len(zs)), indexing="ij"),
            axis=0,
        ).reshape(3, -1)
        / coarse
    )
    val = map_coordinates(cval, idx, order=1, mode="nearest")
    band = np.abs(val) < 2.5 * coarse * step
    fine = np.stack(np.meshgrid(xs, ys, zs, indexing="ij"), axis=-1).reshape(-1, 3)
    val[band] = body_field(geom, fine[band])
    return val.reshape(len(xs), len(ys), len(zs))


def field_gradient(geom: BodyGeometry, points: np.ndarray, eps: float = 1e-4) -> np.ndarray:
    """(N,3) central-difference gradient of :func:`body_field`."""
    grads = []
    for ax in range(3):
        d = np.zeros(3)
        d[ax] = eps
        grads.append((body_field(geom, points + d) - body_field(geom, points - d)) / (2 * eps))
    return np.stack(grads, axis=1)
