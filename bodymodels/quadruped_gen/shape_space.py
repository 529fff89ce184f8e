"""Shape space (PCA of generated bodies) and the joint regressor.

``pca_shape_space`` centres the pooled bodies, keeps the first ``S`` principal directions and
scales each by its standard deviation, so that betas are ~N(0, I) over the pooled population
(SMAL's convention). ``fit_joint_regressor`` learns, for every joint, non-negative vertex
weights summing to one (so the regressor commutes with translations) from a set of candidate
vertices around the joint, by NNLS over many generated bodies whose true joints are known.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.optimize import nnls

from bodymodels.quadruped_gen.skeleton import PARENTS

__all__ = ["ShapeSpace", "pca_shape_space", "project_betas", "joint_candidates",
           "fit_joint_regressor"]  # fmt: skip


@dataclass
class ShapeSpace:
    """Mean and scaled principal directions.

    Attributes:
        mean: (V,3) mean body (the model's ``v_template``).
        shapedirs: (V,3,S) metres per unit beta.
        std: (S,) standard deviation of each component over the population, metres.
        explained: (S,) fraction of the total variance explained by each component.
    """

    mean: np.ndarray
    shapedirs: np.ndarray
    std: np.ndarray
    explained: np.ndarray


def pca_shape_space(bodies: np.ndarray, num_components: int = 20) -> ShapeSpace:
    """PCA of (N,V,3) bodies sharing one topology."""
    n, nv, _ = bodies.shape
    x = bodies.reshape(n, -1)
    mean = x.mean(0)
    xc = x - mean
    # the Gram matrix route: N x N is far smaller than 3V x 3V
    gram = xc @ xc.T
    evals, evecs = np.linalg.eigh(gram)
    order = np.argsort(evals)[::-1]
    evals = np.clip(evals[order], 0.0, None)
    evecs = evecs[:, order]
    k = num_components
    comps = (xc.T @ evecs[:, :k]) / np.sqrt(np.maximum(evals[:k], 1e-30))  # (3V,k) orthonormal
    var = evals / (n - 1)
    std = np.sqrt(var[:k])
    shapedirs = (comps * std).reshape(nv, 3, k)
    return ShapeSpace(mean.reshape(nv, 3), shapedirs, std, var[:k] / var.sum())


def project_betas(space: ShapeSpace, bodies: np.ndarray) -> np.ndarray:
    """(N,V,3) bodies -> (N,S) betas (least squares in the scaled basis)."""
    a = space.shapedirs.reshape(-1, space.shapedirs.shape[-1])
    x = bodies.reshape(len(bodies), -1) - space.mean.reshape(-1)
    # the columns are orthogonal with squared norms std^2
    return (x @ a) / (space.std**2)


def joint_candidates(
    verts: np.ndarray,
    joints: np.ndarray,
    weights: np.ndarray,
    max_candidates: int = 120,
    min_weight: float = 0.05,
) -> list[np.ndarray]:
    """Candidate vertices of each joint's regressor row.

    The vertices skinned (weight >= ``min_weight``) to the joint, its parent or its children,
    nearest first, at most ``max_candidates``; they surround the joint on every side.
    """
    nj = len(joints)
    children: dict[int, list[int]] = {j: [] for j in range(nj)}
    for j in range(1, nj):
        children[PARENTS[j]].append(j)
    out = []
    for j in range(nj):
        related = [j] + children[j] + ([PARENTS[j]] if j > 0 else [])
        mask = (weights[:, related] >= min_weight).any(1)
        idx = np.where(mask)[0]
        d = np.linalg.norm(verts[idx] - joints[j], axis=1)
        out.append(idx[np.argsort(d)[:max_candidates]])
    return out


def fit_joint_regressor(
    bodies: np.ndarray,
    joints: np.ndarray,
    candidates: list[np.ndarray],
    ridge: float = 1e-4,
    sum_weight: float = 1e3,
) -> sp.csr_matrix:
    """Non-negative, sum-to-one joint regressor.

    Args:
        bodies: (N,V,3) training bodies.
        joints: (N,J,3) their true joints.
        candidates: per joint, the vertex indices allowed in its row.
        ridge: small penalty on the weights for a unique, spread solution (each body's
            equations are divided by its RMS radius, so the data are of order one).
        sum_weight: weight of the sum-to-one equation.

    Returns:
        (J,V) CSR matrix.
    """
    n, nv, _ = bodies.shape
    nj = joints.shape[1]
    rows, cols, vals = [], [], []
    # every body counts alike whatever its size: divide its equations by its RMS radius
    scale = np.sqrt(np.mean(np.sum((bodies - bodies.mean(1, keepdims=True)) ** 2, -1), axis=1))
    scale3 = np.repeat(scale, 3)
    for j in range(nj):
        c = candidates[j]
        a = bodies[:, c, :].transpose(0, 2, 1).reshape(n * 3, len(c)) / scale3[:, None]
        b = joints[:, j, :].reshape(n * 3) / scale3
        a = np.concatenate([a, sum_weight * np.ones((1, len(c))),
                            np.sqrt(ridge * n) * np.eye(len(c))])  # fmt: skip
        b = np.concatenate([b, [sum_weight], np.zeros(len(c))])
        w, _ = nnls(a, b, maxiter=50 * len(c))
        w = np.where(w > 1e-6, w, 0.0)
        w /= w.sum()
        keep = w > 0
        rows += [j] * int(keep.sum())
        cols += list(c[keep])
        vals += list(w[keep])
    return sp.csr_matrix((vals, (rows, cols)), shape=(nj, nv))
