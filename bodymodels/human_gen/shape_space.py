"""The population of T-posed model bodies as exact affine maps of Anny's coefficients, and
its PCA shape space (betas ~ N(0, I))."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bodymodels.human_gen.anny_source import AnnyData
from bodymodels.human_gen.decimate import Resampling
from bodymodels.human_gen.rig import Rig, tposed_bodies

__all__ = ["Population", "ShapeSpace", "linearise", "pca"]


@dataclass
class Population:
    """T-posed bodies (model mesh, body frame) as affine maps of Anny coefficients ``c``.

    A body is ``verts_mean + verts_basis · (c - coef_mean)`` (likewise joints, keypoints);
    ``chol`` factors the coefficient covariance of the training bodies, ``Σ = chol chol^T``.
    """

    coef_mean: np.ndarray  # (C,)
    chol: np.ndarray  # (C,R)
    verts_mean: np.ndarray  # (V,3)
    verts_basis: np.ndarray  # (V,3,C)
    joints_mean: np.ndarray  # (24,3)
    joints_basis: np.ndarray  # (24,3,C)
    kp_mean: np.ndarray  # (23,3) Anny COCO(+feet) points
    kp_basis: np.ndarray  # (23,3,C)

    def keypoints(self, coef: np.ndarray) -> np.ndarray:
        """(B,C) -> Anny's COCO(+feet) points (B,23,3)."""
        return self.kp_mean + np.einsum("kac,bc->bka", self.kp_basis, coef - self.coef_mean)

    def bodies(self, coef: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(B,C) -> vertices (B,V,3), joints (B,24,3)."""
        d = coef - self.coef_mean
        return (self.verts_mean + np.einsum("vac,bc->bva", self.verts_basis, d),
                self.joints_mean + np.einsum("jac,bc->bja", self.joints_basis, d))  # fmt: skip


def linearise(data: AnnyData, rig: Rig, res: Resampling, coef_train: np.ndarray) -> Population:
    """Exact affine maps of the T-posed model bodies (from C+1 evaluations of Anny)."""
    cm = coef_train.mean(0)
    n_c = len(cm)
    probe = np.concatenate([cm[None], cm[None] + np.eye(n_c)])
    verts, joints = tposed_bodies(data, rig, probe)
    kp = np.einsum("kv,bva->bka", data.coco, verts)
    cov = np.cov(coef_train, rowvar=False)
    ev, evec = np.linalg.eigh(cov)
    good = ev > ev.max() * 1e-12
    chol = evec[:, good] * np.sqrt(ev[good])

    def split(x):
        return x[0], np.moveaxis(x[1:] - x[:1], 0, -1)

    vm, vb = split(res.take(verts, axis=1))
    jm, jb = split(joints)
    km, kb = split(kp)
    return Population(cm, chol, vm, vb, jm, jb, km, kb)


@dataclass
class ShapeSpace:
    """PCA of the population: ``v = v_template + shapedirs · beta``, beta ~ N(0, I)."""

    v_template: np.ndarray  # (V,3)
    shapedirs: np.ndarray  # (V,3,S)
    basis: np.ndarray  # (3V,S) orthonormal directions
    std: np.ndarray  # (S,) metres (norm over all coordinates) per unit beta
    explained: np.ndarray  # (S,) fraction of the population variance per component

    def project(self, verts: np.ndarray) -> np.ndarray:
        """(B,V,3) bodies -> (B,S) least-squares betas."""
        d = (verts - self.v_template).reshape(len(verts), -1)
        return (d @ self.basis) / self.std


def pca(pop: Population, num_components: int) -> ShapeSpace:
    nv = len(pop.verts_mean)
    a = pop.verts_basis.reshape(nv * 3, -1) @ pop.chol  # (3V,R): covariance square root
    u, s, _ = np.linalg.svd(a, full_matrices=False)
    u, s_k = u[:, :num_components], s[:num_components]
    y = pop.verts_mean[:, 1] - pop.verts_mean[:, 1].mean()
    for k in range(num_components):  # sign: +beta makes the body taller (y second moment)
        dy = u[:, k].reshape(nv, 3)[:, 1]
        sgn = np.sign(y @ dy) or np.sign(u[np.argmax(np.abs(u[:, k])), k])
        u[:, k] *= sgn
    shapedirs = (u * s_k).reshape(nv, 3, num_components)
    return ShapeSpace(pop.verts_mean.copy(), shapedirs, u, s_k, s_k**2 / (s**2).sum())
