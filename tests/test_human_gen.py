"""The built-in human's build steps that do not need Anny (``bodymodels.human_gen``): the
mirror-symmetric decimation, mesh components and the T-pose rotations. The whole build is
checked against Anny by the slow tests of ``test_builtin_human.py``."""

from __future__ import annotations

import numpy as np
import pytest

from bodymodels.human_gen.decimate import decimate_symmetric, mesh_components, mirror_map
from bodymodels.human_gen.rig import fk, tpose_rotations
from bodymodels.skeletons import SMPL_JOINT_NAMES

trimesh = pytest.importorskip("trimesh")


def _sphere():
    mesh = trimesh.creation.icosphere(subdivisions=3)  # x -> -x symmetric, 642 vertices
    return np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int64)


def test_decimation_keeps_a_closed_symmetric_subset():
    verts, faces = _sphere()
    mirror = mirror_map(verts)
    size = np.ones(len(verts))
    kept, new_faces = decimate_symmetric(verts, faces, mirror, 300, size)
    assert 290 <= len(kept) <= 301  # collapses go in mirror pairs
    assert np.all(np.diff(kept) > 0)
    out = trimesh.Trimesh(verts[kept], new_faces, process=False)
    assert out.is_watertight and out.is_winding_consistent and out.volume > 0
    # the kept set is closed under the mirror, and the result is symmetric again
    assert set(mirror[kept].tolist()) == set(kept.tolist())
    m2 = mirror_map(verts[kept])
    assert np.array_equal(m2[m2], np.arange(len(kept)))
    # the surface stays close to the sphere: kept vertices are original ones
    assert np.allclose(np.linalg.norm(verts[kept], axis=1), 1.0)


def test_mirror_map_refuses_an_asymmetric_mesh():
    verts, _ = _sphere()
    verts = verts.copy()
    verts[0] += [0.01, 0.0, 0.0]
    with pytest.raises(RuntimeError, match="symmetric"):
        mirror_map(verts)


def test_mesh_components_separate_disjoint_parts():
    verts, faces = _sphere()
    two_v = np.concatenate([verts, verts + [3.0, 0.0, 0.0]])
    two_f = np.concatenate([faces, faces + len(verts)])
    labels = mesh_components(two_f, len(two_v))
    assert len(np.unique(labels)) == 2
    assert len(np.unique(labels[: len(verts)])) == 1
    assert labels[0] != labels[len(verts)]


def test_tpose_rotations_bring_the_arms_along_x():
    ix = {n: i for i, n in enumerate(SMPL_JOINT_NAMES)}
    rng = np.random.default_rng(0)
    joints = rng.normal(scale=0.05, size=(24, 3))
    # an A-pose left arm (Anny frame: x left, z up), bent at the elbow; the right arm mirrored
    arm = {"shoulder": (0.2, 0.0, 1.4), "elbow": (0.4, 0.05, 1.2), "wrist": (0.55, 0.15, 1.05),
           "hand": (0.62, 0.18, 0.98)}  # fmt: skip
    for part, p in arm.items():
        joints[ix[f"left_{part}"]] = p
        joints[ix[f"right_{part}"]] = (-p[0], p[1], p[2])
    local = tpose_rotations(joints)
    _, posed = fk(local, joints[None])
    for side, sign in (("left", 1.0), ("right", -1.0)):
        for a, b in (("shoulder", "elbow"), ("elbow", "wrist"), ("wrist", "hand")):
            d = posed[0, ix[f"{side}_{b}"]] - posed[0, ix[f"{side}_{a}"]]
            assert np.allclose(d / np.linalg.norm(d), [sign, 0.0, 0.0], atol=1e-9), (side, a)
            rest = joints[ix[f"{side}_{b}"]] - joints[ix[f"{side}_{a}"]]
            assert np.isclose(np.linalg.norm(d), np.linalg.norm(rest))  # lengths kept
    others = [i for n, i in ix.items() if not any(s in n for s in ("shoulder", "elbow", "wrist"))]
    assert np.allclose(local[others], np.eye(3))
