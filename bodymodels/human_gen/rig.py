"""The SMPL-24 rig merged from Anny's bones, the A-pose -> T-pose change and the T-posed
bodies in the DeMR body frame (affine in Anny's coefficients). numpy, float64, metres."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bodymodels.human_gen.anny_source import ANNY_TO_BODY, AnnyData, bone_groups
from bodymodels.skeletons import SMPL_JOINT_NAMES, SMPL_PARENTS

__all__ = ["Rig", "fk", "make_rig", "tpose_rotations", "tposed_bodies"]


def _align(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Smallest rotation taking direction ``a`` to direction ``b`` (3,), as (3,3)."""
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    v = np.cross(a, b)
    s, c = np.linalg.norm(v), float(a @ b)
    if s < 1e-12:
        return np.eye(3)
    k = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]]) / s
    ang = np.arctan2(s, c)
    return np.eye(3) + np.sin(ang) * k + (1 - np.cos(ang)) * (k @ k)


def fk(local: np.ndarray, joints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """SMPL forward kinematics with rest orientations = identity (world-aligned local axes).

    Args:
        local: (J,3,3) rotation of each joint relative to its parent.
        joints: (B,J,3) rest joints.

    Returns:
        world: (J,3,3) world rotation of each joint's part (shape independent).
        posed: (B,J,3) posed joints.
    """
    world = np.zeros_like(local)
    posed = np.zeros_like(joints)
    for j, p in enumerate(SMPL_PARENTS):
        if p < 0:
            world[j] = local[j]
            posed[:, j] = joints[:, j]
        else:
            world[j] = world[p] @ local[j]
            posed[:, j] = posed[:, p] + (joints[:, j] - joints[:, p]) @ world[p].T
    return world, posed


def tpose_rotations(joints: np.ndarray) -> np.ndarray:
    """(24,3,3) local rotations taking the mean A-pose ``joints`` (24,3, Anny frame) to a T-pose.

    The shoulder, elbow and wrist of the left arm are turned in turn so that the upper arm,
    forearm and hand (wrist -> knuckles) point along +X; the right arm is the mirror image.
    """
    ix = {n: i for i, n in enumerate(SMPL_JOINT_NAMES)}
    local = np.tile(np.eye(3), (24, 1, 1))
    mirror = np.diag([-1.0, 1.0, 1.0])
    world = np.eye(3)
    chain = ["left_shoulder", "left_elbow", "left_wrist", "left_hand"]
    for a, b in zip(chain[:-1], chain[1:], strict=True):
        d = world @ (joints[ix[b]] - joints[ix[a]])
        r_world = _align(d, np.array([1.0, 0.0, 0.0]))
        loc = world.T @ r_world @ world  # G_b = G_parent · L_b
        local[ix[a]] = loc
        local[ix[a.replace("left", "right")]] = mirror @ loc @ mirror
        world = world @ loc
    return local


@dataclass
class Rig:
    """The SMPL-24 rig merged from Anny's bones, and the T-pose/frame change."""

    group: np.ndarray  # (Nb,) SMPL joint of each Anny bone
    anchors: np.ndarray  # (24,Nb) joints = anchors @ bone heads
    weights: np.ndarray  # (V,24) merged LBS weights
    tpose: np.ndarray  # (24,3,3) local rotations, A-pose -> T-pose (Anny frame)
    offset: np.ndarray  # (3,) body-frame translation applied after ANNY_TO_BODY


def make_rig(data: AnnyData, mean_coef: np.ndarray) -> Rig:
    group, anchors = bone_groups(data.bone_labels)
    w = np.zeros((data.weights.shape[0], 24))
    np.add.at(w.T, group, data.weights.T)
    heads = data.heads + np.einsum("cjd,c->jd", data.head_blendshapes, mean_coef)
    joints = anchors @ heads
    tpose = tpose_rotations(joints)
    rig = Rig(group, anchors, w, tpose, np.zeros(3))
    _, j_body = tposed_bodies(data, rig, mean_coef[None])
    rig.offset = -j_body[0, 0]
    return rig


def tposed_bodies(data: AnnyData, rig: Rig, coef: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """T-posed bodies in the DeMR body frame (affine in ``coef``).

    Args:
        coef: (B,C) Anny coefficients.

    Returns:
        vertices: (B,V,3) metres, Anny's full-resolution vertex order.
        joints: (B,24,3) SMPL joints (posed group heads).
    """
    rest = data.template[None] + np.einsum("cvd,bc->bvd", data.blendshapes, coef)
    heads = data.heads[None] + np.einsum("cjd,bc->bjd", data.head_blendshapes, coef)
    joints = np.einsum("jn,bnd->bjd", rig.anchors, heads)
    world, posed = fk(rig.tpose, joints)
    # x' = sum_j w_j (G_j (x - J_j) + P_j)
    blend_r = np.einsum("vj,jab->vab", rig.weights, world)
    trans = posed - np.einsum("jab,njb->nja", world, joints)
    verts = np.einsum("vab,nvb->nva", blend_r, rest) + np.einsum("vj,nja->nva", rig.weights, trans)
    q = ANNY_TO_BODY
    return verts @ q.T + rig.offset, posed @ q.T + rig.offset
