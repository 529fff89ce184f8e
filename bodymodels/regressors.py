"""Sparse keypoint regressors: the same keypoints from a handful of vertices.

A dense vertex regressor (e.g. one learned over thousands of vertices) makes keypoint-only
fitting pay for skinning all those vertices. :func:`sparsify_keypoint_regressors` keeps, per
keypoint, the ``max_vertices`` vertices with the largest weights and refits their weights by
least squares so that the keypoint matches the dense one over random shaped and posed bodies of
the model itself (the weights' sum is kept, so the regressor stays translation-equivariant).
"""

from __future__ import annotations

import numpy as np
import torch

from bodymodels.data import BodyModelData

__all__ = ["sparsify_keypoint_regressors"]


def sparsify_keypoint_regressors(
    data: BodyModelData,
    max_vertices: int = 12,
    samples: int = 512,
    pose_scale: float = 0.3,
    seed: int = 0,
    mirror: np.ndarray | None = None,
) -> dict[str, dict[str, float]]:
    """Replace each dense vertex regressor of ``data`` (in place) by a sparse refit.

    Args:
        data: the model; its ``keypoint_regressors`` are updated.
        max_vertices: vertices kept per keypoint.
        samples: random bodies (betas ~ N(0, I), local rotations ~ N(0, pose_scale²)) used to
            fit and to measure the error.
        pose_scale: std of the random local rotations, radians.
        seed: random seed.
        mirror: optional (V,) index of each vertex's left/right mirror image; the result is
            then exactly symmetric: a right keypoint uses the mirrored weights of its left
            partner and a midline keypoint ties each vertex to its mirror.

    Returns:
        Per layout: ``{"mean_mm", "max_mm"}`` keypoint error of the sparse regressor against the
        dense one over the sample bodies.
    """
    from bodymodels.model import BodyModel

    model = BodyModel(data, dtype=torch.float64)
    g = torch.Generator().manual_seed(seed)
    betas = torch.randn(samples, model.num_betas, generator=g, dtype=torch.float64)
    pose = torch.randn(samples, model.num_joints, 3, generator=g, dtype=torch.float64) * pose_scale
    pose[:, 0] = 0
    with torch.no_grad():
        out = model(betas, pose)
    verts = out.vertices.numpy()  # (N,V,3)
    report = {}
    for layout, (jw, vw) in list(data.keypoint_regressors.items()):
        jw, vw = np.asarray(jw, np.float64), np.asarray(vw, np.float64)
        target = np.einsum("kv,nvc->nkc", vw, verts)  # vertex part of the dense keypoints
        new = np.zeros_like(vw)
        partner = _flip_partners(layout)
        for k in range(vw.shape[0]):
            nz = np.flatnonzero(vw[k])
            if len(nz) <= max_vertices:
                new[k] = vw[k]
                continue
            if mirror is not None and partner.get(k, k) < k:
                continue  # a right keypoint: mirrored from its left partner below
            idx = nz[np.argsort(-np.abs(vw[k, nz]))[:max_vertices]]
            if mirror is not None and k not in partner:  # midline: tie v and mirror(v)
                orbits = sorted({(min(v, mirror[v]), max(v, mirror[v])) for v in idx})
                cols = [verts[:, list(set(o)), :].sum(1) for o in orbits]
            else:
                orbits = [(v,) for v in idx]
                cols = [verts[:, v, :] for v in idx]
            a = np.stack(cols, -1).reshape(-1, len(cols))  # (N*3, m)
            sizes = np.array([len(set(o)) for o in orbits], dtype=np.float64)
            b = target[:, k, :].reshape(-1)
            # least squares with sum(w) = total (translation-equivariant), via KKT
            m = len(cols)
            kkt = np.zeros((m + 1, m + 1))
            kkt[:-1, :-1] = a.T @ a + 1e-9 * np.eye(m)
            kkt[:-1, -1] = kkt[-1, :-1] = sizes
            w = np.linalg.solve(kkt, np.concatenate([a.T @ b, [vw[k].sum()]]))[:-1]
            for o, wi in zip(orbits, w, strict=True):
                new[k, list(set(o))] = wi
        if mirror is not None:
            for k, kk in partner.items():
                if kk < k and np.count_nonzero(vw[k]) > max_vertices:
                    new[k] = 0.0
                    new[k, mirror] = new[kk]
        err = np.linalg.norm(np.einsum("kv,nvc->nkc", new - vw, verts), axis=-1) * 1000
        defined = (np.abs(jw).sum(1) + np.abs(vw).sum(1)) > 0
        report[layout] = {
            "mean_mm": float(err[:, defined].mean()),
            "max_mm": float(err[:, defined].max()),
        }
        data.keypoint_regressors[layout] = (jw, new)
    return report


def _flip_partners(layout: str) -> dict[int, int]:
    from bodymodels.layouts import get_layout

    out = {}
    for a, b in get_layout(layout).flip_pairs:
        out[a], out[b] = b, a
    return out
