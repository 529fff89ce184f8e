"""Numpy posing and mesh-quality measures used by the build report (and mirrored by the tests).

``pose_mesh`` is plain linear blend skinning (the same maths as :mod:`bodymodels.lbs`, kept
here in numpy so the generator has no torch dependency). ``bend_quality`` poses one joint and
measures what bending does to the mesh: edge-length ratios, signed volume ratio and flipped
faces (a face whose normal turns against the rotation of its dominant bone).
"""

from __future__ import annotations

import numpy as np

from bodymodels.quadruped_gen.skeleton import PARENTS

__all__ = ["axis_angle", "forward_kinematics", "pose_mesh", "bend_quality", "signed_volume"]


def axis_angle(v: np.ndarray) -> np.ndarray:
    """(3,) axis-angle (radians) -> (3,3) rotation matrix."""
    v = np.asarray(v, dtype=np.float64)
    th = float(np.linalg.norm(v))
    if th < 1e-12:
        return np.eye(3)
    a = v / th
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(th) * k + (1 - np.cos(th)) * k @ k


def forward_kinematics(
    rotmats: np.ndarray, joints: np.ndarray, parents: tuple[int, ...] = PARENTS
) -> tuple[np.ndarray, np.ndarray]:
    """(J,3,3) local rotations + (J,3) rest joints -> world rotations (J,3,3), translations (J,3)
    of the skinning transforms ``x -> R x + t``."""
    nj = len(parents)
    wr = np.zeros((nj, 3, 3))
    wt = np.zeros((nj, 3))
    for j in range(nj):
        p = parents[j]
        if p < 0:
            wr[j] = rotmats[j]
            wt[j] = joints[j] - rotmats[j] @ joints[j]
        else:
            wr[j] = wr[p] @ rotmats[j]
            # the joint moves with its parent; the transform rotates about the posed joint
            posed_joint = wr[p] @ joints[j] + wt[p]
            wt[j] = posed_joint - wr[j] @ joints[j]
    return wr, wt


def pose_mesh(
    verts: np.ndarray, joints: np.ndarray, weights: np.ndarray, rotmats: np.ndarray
) -> np.ndarray:
    """(V,3) rest vertices posed by linear blend skinning with (J,3,3) local rotations."""
    wr, wt = forward_kinematics(rotmats, joints)
    m = np.einsum("vj,jab->vab", weights, wr)
    t = weights @ wt
    return np.einsum("vab,vb->va", m, verts) + t


def signed_volume(verts: np.ndarray, faces: np.ndarray) -> float:
    """Enclosed volume (positive for outward-oriented closed meshes), cubic metres."""
    tri = verts[faces]
    return float(np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6.0)


def bend_quality(
    verts: np.ndarray,
    faces: np.ndarray,
    joints: np.ndarray,
    weights: np.ndarray,
    joint: int,
    axis: np.ndarray,
    angle_deg: float,
) -> dict[str, float]:
    """Bend one joint and measure the mesh damage.

    Args:
        verts, faces, joints, weights: rest mesh, rest joints (J,3), skinning weights (V,J).
        joint: joint index rotated; axis: (3,) rotation axis (body frame); angle_deg: angle.

    Returns:
        ``edge_ratio_min``/``edge_ratio_max`` (posed/rest edge lengths), ``volume_ratio``,
        ``flipped_faces`` (count), ``area_ratio_min`` (smallest posed/rest face area).
    """
    rot = np.tile(np.eye(3), (len(PARENTS), 1, 1))
    rot[joint] = axis_angle(
        np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis) * np.radians(angle_deg)
    )
    posed = pose_mesh(verts, joints, weights, rot)
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    r0 = np.linalg.norm(verts[e[:, 0]] - verts[e[:, 1]], axis=1)
    r1 = np.linalg.norm(posed[e[:, 0]] - posed[e[:, 1]], axis=1)
    ratio = r1 / np.maximum(r0, 1e-12)
    wr, _ = forward_kinematics(rot, joints)
    dom = np.argmax(weights[faces].sum(1), axis=1)
    n0 = np.cross(verts[faces[:, 1]] - verts[faces[:, 0]], verts[faces[:, 2]] - verts[faces[:, 0]])
    n1 = np.cross(posed[faces[:, 1]] - posed[faces[:, 0]], posed[faces[:, 2]] - posed[faces[:, 0]])
    expected = np.einsum("fab,fb->fa", wr[dom], n0)
    flipped = np.einsum("fa,fa->f", expected, n1) <= 0
    area0 = 0.5 * np.linalg.norm(n0, axis=1)
    area1 = 0.5 * np.linalg.norm(n1, axis=1)
    return {
        "edge_ratio_min": float(ratio.min()),
        "edge_ratio_max": float(ratio.max()),
        "volume_ratio": signed_volume(posed, faces) / signed_volume(verts, faces),
        "flipped_faces": float(flipped.sum()),
        "area_ratio_min": float((area1 / np.maximum(area0, 1e-18)).min()),
    }
