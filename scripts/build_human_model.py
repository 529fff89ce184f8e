"""Build DeMR's built-in human body model (``bodymodels/data/demr_human.npz``) from Anny.

The official SMPL files cannot be redistributed, so DeMR ships its own SMPL-format human,
derived reproducibly from the Anny body model (PyPI ``anny``, code Apache-2.0 © 2025 NAVER
Corp., MakeHuman/MPFB2 assets CC0-1.0). Only Anny's own ``anny`` topology and rig are used;
its ``smpl``/``smplx`` topologies are non-commercial downloads and are never touched.

Run (needs ``anny`` without its optional 400 MB ``warp-lang`` dependency:
``pip install --no-deps anny==0.6.2 && pip install roma pyyaml pillow requests safetensors``,
plus DeMR's own numpy/scipy/trimesh/opencv; no network, CPU only; ~20 s once Anny's cache,
~0.8 GB written to ``$ANNY_CACHE_DIR`` (default here ``/tmp/anny_cache``) on the first
construction in about a minute, exists)::

    ANNY_CACHE_DIR=/tmp/anny_cache python scripts/build_human_model.py
    python scripts/build_human_model.py --full-resolution --out /tmp/demr_human_full.npz
    python scripts/build_human_model.py --evaluate bodymodels/data/demr_human.npz --json
    python scripts/build_human_model.py --render-docs docs   # docs/human_*.png

What the build does, step by step (every step is deterministic for a given ``--seed``):

1. **Anny.** ``anny.Anny(skinning_method="lbs")``: default ``anny`` topology (13,718
   vertices, 27,420 triangles), 104-bone ``anny`` rig, 6 phenotypes (gender, age, muscle,
   weight, height, proportions). Its rest vertices and bone heads are affine in its
   (compact) blend-shape coefficients ``c``; phenotypes map to ``c`` non-linearly.
2. **Population.** ``c`` of ``--train-samples`` bodies drawn from Anny's population prior
   (``anny.shape_distribution.SimpleShapeDistribution``: morphological age uniform over
   0-90 years, so adults and children, WHO-calibrated height/weight given age, uniform
   gender), seeded with ``torch.manual_seed(seed)``.
3. **SMPL-24 rig.** Anny's 104 bones are merged onto SMPL's 24-joint tree (``BONE_GROUPS``);
   each SMPL joint's skinning weight is the sum of its bones' Anny weights, so posing the
   24 joints reproduces Anny's own skinning exactly whenever the bones of a group move
   together (fingers and toes stay at rest). A joint sits at the head of its group's first
   bone (``left_foot``: mean of the five toe-base heads; ``left_hand``: mean of the four
   finger knuckles).
4. **T-pose.** Anny's rest pose is an A-pose (arms ~48° down, elbows bent forward). Fixed
   local rotations at the shoulders, elbows and wrists, found on the mean body, bring the
   upper arms, forearms and hands along ±X; they are applied with the merged weights (Anny's
   skinning) to every body, so T-posed vertices and joints stay affine in ``c``.
5. **Frame.** Anny is Z-up facing −Y; DeMR/SMPL is Y-up facing +Z with the subject's left at
   +X: ``x' = Q x`` with ``Q`` the rotation taking (x, y, z) to (x, z, -y),
   then a translation putting the mean body's pelvis joint at the origin (the feet of every
   body stay near y = -0.85 m, as in Anny, where the ground is nearly shape-independent).
6. **Mesh.** The mouth-interior component (teeth/tongue cavity, invisible with the mouth
   closed) is dropped; the body surface and the two eyeballs are kept (each a closed
   manifold). Anny's mesh is exactly left/right symmetric, and it is decimated to SMPL's
   resolution (``--target-vertices``, 6,890) by mirror-symmetric half-edge collapses
   (shortest edge first, lengths in units of the square root of the local radius of
   curvature, so hands and face keep more vertices; link condition, no flipped triangles, no
   slivers). The model's vertices are thus a subset of Anny's (``extra_anny_vertex_index``),
   every attribute transfers exactly, and the mesh has an exact mirror map
   (``extra_mirror_vertices``).
7. **Shape space.** Exact PCA of the T-posed, decimated vertices over the training bodies
   (computed from the coefficient covariance, since vertices are affine in ``c``). The
   template is the mean body; the first ``--components`` directions, scaled by their standard
   deviations, form ``shapedirs``, so betas ~ N(0, I) (zero mean, unit variance, uncorrelated)
   over the prior. Signs: +beta makes the body taller (second moment of y).
8. **Joint regressor.** Anny's joints come from helper geometry, not from the surface, so
   one is fitted: for each SMPL joint, a ridge regression from the template vertices near it
   to Anny's joint, fitted on the population moments (equivalent to least squares over all
   training bodies and every direction of Anny's shape variation, not only the 16 kept),
   with the weights summing to 1 and reproducing the mean body's joint exactly. The support
   is the vertices within a radius of the joint (``JOINT_RADIUS`` times the smallest of
   ``RADIUS_SCALES`` that meets ``MAX_JOINT_ERROR`` on separate validation bodies) whose
   dominant skinning joint is within ``JOINT_HOPS`` edges of it in the tree; left joints are
   fitted and mirrored. Local support and the ridge keep it well conditioned (row norm
   ≤ ~2.6). Joints slide along near-cylindrical limbs with little trace on the nearby surface
   in Anny's shape space, which is why knees and hips need supports of ~0.3-0.4 m.
9. **Keypoints** for every human layout of ``bodymodels.layouts`` (see ``KEYPOINT_NOTES``):
   COCO-17 and the six foot points come from Anny's ``data/keypoints/coco.pth`` vertex
   regressor (re-fitted onto the decimated mesh by the same local regression, supports of
   5-15 cm); the other layouts combine those points, SMPL joints and the top-of-head vertex.

``--evaluate`` checks a built file independently of the build's affine shortcuts: Anny's own
forward pass T-poses held-out bodies, which are mapped through the file's ``extra_anny_*``
arrays and fitted with its shape space (``tests/test_builtin_human.py`` runs it as a slow test).

The file is written with numpy only (``numpy.lib.format`` members in a zip with fixed
timestamps, i.e. a byte-reproducible ``.npz``) to a temp file, then ``os.replace``-d.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import re
import sys
import tempfile
import time
import warnings
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # run as `python scripts/build_human_model.py`
    sys.path.insert(0, str(REPO))

from bodymodels.data import BodyModelData  # noqa: E402
from bodymodels.layouts import get_layout, layout_names  # noqa: E402
from bodymodels.regressors import sparsify_keypoint_regressors  # noqa: E402
from bodymodels.skeletons import SMPL_JOINT_NAMES, SMPL_PARENTS  # noqa: E402

MODEL_NAME = "demr_human_v1"
DEFAULT_OUT = REPO / "bodymodels" / "data" / "demr_human.npz"
ANNY_VERSION_TESTED = "0.6.2"
LICENCE = (
    "Apache-2.0. Derived from Anny (c) 2025 NAVER Corp. (Apache-2.0) and its MakeHuman/MPFB2 "
    "assets (CC0-1.0); see bodymodels/data/LICENSE-anny.txt and NOTICE-human.md."
)

# Anny (Z up, facing -Y, left +X) -> DeMR body frame (Y up, facing +Z, left +X).
ANNY_TO_BODY = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])

# SMPL joint -> Anny bones (regular expressions on the 104 bone labels of the "anny" rig),
# for the left side; the right side swaps ".L" for ".R".
BONE_GROUPS: dict[str, list[str]] = {
    "pelvis": [r"root", r"pelvis\.[LR]", r"spine05"],
    "left_hip": [r"upperleg0[12]\.L"],
    "spine1": [r"spine04", r"spine03"],
    "left_knee": [r"lowerleg0[12]\.L"],
    "spine2": [r"spine02"],
    "left_ankle": [r"foot\.L"],
    "spine3": [r"spine01"],
    "left_foot": [r"toe\d-\d\.L"],
    "neck": [r"neck0[123]"],
    "left_collar": [r"clavicle\.L", r"shoulder01\.L"],
    "head": [r"head", r"eye\.[LR]"],
    "left_shoulder": [r"upperarm0[12]\.L"],
    "left_elbow": [r"lowerarm0[12]\.L"],
    # the palm and the thumb move with the wrist; the four fingers with the hand joint
    "left_wrist": [r"wrist\.L", r"metacarpal\d\.L", r"finger1-\d\.L"],
    "left_hand": [r"finger[2-5]-\d\.L"],
}
# Where each SMPL joint sits: the mean of these Anny bone heads.
JOINT_ANCHORS: dict[str, list[str]] = {
    "pelvis": ["root"], "left_hip": ["upperleg01.L"], "spine1": ["spine04"],
    "left_knee": ["lowerleg01.L"], "spine2": ["spine02"], "left_ankle": ["foot.L"],
    "spine3": ["spine01"], "left_foot": [f"toe{i}-1.L" for i in range(1, 6)],
    "neck": ["neck01"], "left_collar": ["clavicle.L"], "head": ["head"],
    "left_shoulder": ["upperarm01.L"], "left_elbow": ["lowerarm01.L"], "left_wrist": ["wrist.L"],
    "left_hand": [f"finger{i}-1.L" for i in range(2, 6)],
}  # fmt: skip

# Base radius (m, on the mean template) of the vertices a joint regressor may use: about the
# limb's or torso's half-thickness. The build widens it by RADIUS_SCALES until the fit meets
# MAX_JOINT_ERROR on validation bodies (the knee and hips need the most).
JOINT_RADIUS: dict[str, float] = {
    "pelvis": 0.16, "hip": 0.13, "spine1": 0.16, "knee": 0.10, "spine2": 0.16, "ankle": 0.08,
    "spine3": 0.16, "foot": 0.08, "neck": 0.10, "collar": 0.10, "head": 0.12, "shoulder": 0.10,
    "elbow": 0.08, "wrist": 0.06, "hand": 0.06,
}  # fmt: skip
# A joint's support is further restricted to the body parts (vertices by their dominant SMPL
# skinning joint) within JOINT_HOPS edges of it in the kinematic tree.
JOINT_HOPS = 2
KEYPOINT_RADIUS = 0.05  # m, base support of the re-fitted Anny COCO points
RADIUS_SCALES = (1.0, 1.5, 2.0, 2.5, 3.0)
MAX_JOINT_ERROR = 0.007  # m, accepted per-joint worst case over the validation bodies
MAX_KEYPOINT_ERROR = 0.003  # m, likewise for the COCO keypoints
SPARSE_KP_VERTICES = 32  # vertices kept per keypoint (bodymodels.regressors)
RIDGE = 1e-4  # ridge strength relative to the mean diagonal of the normal equations

KEYPOINT_NOTES = """Keypoint definitions of demr_human_v1 (K = Anny COCO point, J = SMPL joint):
- coco17: Anny's COCO-17 vertex regressor (anny/data/keypoints/coco.pth), re-fitted onto the
  decimated mesh by local ridge regression.
- body25: nose/eyes/ears/shoulders/elbows/wrists/hips/knees/ankles = K; neck = midpoint of the
  K shoulders (OpenPose's neck); mid_hip = midpoint of the K hips; big/small toes and heels =
  Anny's six COCO-foot points.
- mpii16: ankles/knees/hips/wrists/elbows/shoulders = K; pelvis = midpoint of the K hips;
  thorax = midpoint of the K shoulders; upper_neck = midpoint of J neck (base of the neck)
  and J head (skull base), i.e. the top of the neck under the chin; head_top = the top-of-head
  vertex of the mean template.
- lsp14: limbs = K; neck = the same top-of-neck point as mpii16 upper_neck; head_top = as mpii16.
- h36m17 (a motion-capture skeleton, so joint centres): pelvis, hips, knees, ankles,
  shoulders, elbows, wrists = J; thorax = J neck; spine = midpoint of J pelvis and J neck;
  neck_base (H36M's "neck/nose" point) = J head; head = the top-of-head vertex.
"""


def _expand_side(groups: dict[str, list[str]]) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for name, pats in groups.items():
        out[name] = pats
        if name.startswith("left_"):
            out["right_" + name[5:]] = [p.replace(r"\.L", r"\.R").replace(".L", ".R") for p in pats]
    return out


def bone_groups(bone_labels: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """Assignment of Anny bones to SMPL joints.

    Returns:
        group: (Nb,) SMPL joint index of each Anny bone.
        anchors: (24, Nb) row-stochastic matrix; ``anchors @ heads`` gives the SMPL joints.
    """
    groups = _expand_side(BONE_GROUPS)
    anchors_by_name = _expand_side({k: [re.escape(b) for b in v] for k, v in JOINT_ANCHORS.items()})
    group = -np.ones(len(bone_labels), dtype=np.int64)
    for j, name in enumerate(SMPL_JOINT_NAMES):
        for b, label in enumerate(bone_labels):
            if any(re.fullmatch(p, label) for p in groups[name]):
                if group[b] >= 0:
                    raise RuntimeError(f"Anny bone {label} matches two SMPL joints")
                group[b] = j
    if (group < 0).any():
        missing = [bone_labels[b] for b in np.flatnonzero(group < 0)]
        raise RuntimeError(f"Anny bones not assigned to an SMPL joint: {missing}")
    anchors = np.zeros((len(SMPL_JOINT_NAMES), len(bone_labels)))
    for j, name in enumerate(SMPL_JOINT_NAMES):
        idx = [b for b, lab in enumerate(bone_labels)
               if any(re.fullmatch(p, lab) for p in anchors_by_name[name])]  # fmt: skip
        if not idx:
            raise RuntimeError(f"no Anny anchor bone for SMPL joint {name}")
        anchors[j, idx] = 1.0 / len(idx)
    return group, anchors


# ------------------------------------------------------------------------------------ Anny
@dataclass
class AnnyData:
    """Anny's default model as affine maps of its blend-shape coefficients (float64 numpy).

    Attributes:
        model: the ``anny.Anny`` module (for sampling and the independent forward pass).
        template: (V,3) rest vertices at c = 0, Anny frame, metres.
        blendshapes: (C,V,3) vertex offsets per coefficient.
        heads: (Nb,3) rest bone heads at c = 0.
        head_blendshapes: (C,Nb,3).
        weights: (V,Nb) Anny's dense LBS weights.
        faces: (F,3) triangles.
        bone_labels, bone_parents: Anny's rig.
        coco: (23,V) Anny's COCO(+feet) vertex regressor; coco_labels its names.
    """

    model: object
    template: np.ndarray
    blendshapes: np.ndarray
    heads: np.ndarray
    head_blendshapes: np.ndarray
    weights: np.ndarray
    faces: np.ndarray
    bone_labels: list[str]
    bone_parents: list[int]
    coco: np.ndarray
    coco_labels: list[str]
    version: str

    def coefficients(self, phenotypes: np.ndarray) -> np.ndarray:
        """(B,6) phenotypes in ``model.phenotype_labels`` order -> (B,C) coefficients."""
        import torch

        p = torch.as_tensor(phenotypes, dtype=torch.float64)
        empty = p.new_zeros(len(p), 0)
        with torch.no_grad():
            c = self.model._get_phenotype_blendshape_coefficients(p, empty, empty)
        return c.numpy().astype(np.float64)


def load_anny() -> AnnyData:
    """Construct Anny (first run ~1 min, writes ~0.8 GB to ``$ANNY_CACHE_DIR``)."""
    os.environ.setdefault("ANNY_CACHE_DIR", "/tmp/anny_cache")
    import torch

    torch.set_num_threads(min(2, os.cpu_count() or 1))
    try:
        import anny
        from anny.paths import get_anny_root_dir
    except ImportError as exc:
        raise SystemExit(
            "anny is not installed: pip install --no-deps anny==0.6.2 && "
            "pip install roma pyyaml pillow requests safetensors"
        ) from exc
    version = getattr(anny, "__version__", "unknown")
    if version != ANNY_VERSION_TESTED:
        warnings.warn(
            f"anny {version} installed; demr_human.npz was built with {ANNY_VERSION_TESTED}, "
            "so a rebuild may differ",
            stacklevel=2,
        )
    model = anny.Anny(skinning_method="lbs").to(torch.float64)
    if list(model.phenotype_labels) != ["gender", "age", "muscle", "weight", "height",
                                        "proportions"]:  # fmt: skip
        raise RuntimeError(f"unexpected Anny phenotypes {model.phenotype_labels}")
    base = model.base_mesh_vertex_indices
    kp = torch.load(get_anny_root_dir() / "data" / "keypoints" / "coco.pth", weights_only=True)
    labels = list(kp)
    coco = np.stack([kp[k][base].double().numpy() for k in labels])
    data = AnnyData(
        model=model,
        template=model.template_vertices.double().numpy(),
        blendshapes=model.blendshapes.double().numpy(),
        heads=model.template_bone_heads.double().numpy(),
        head_blendshapes=model.bone_heads_blendshapes.double().numpy(),
        weights=model.dense_vertex_bone_weights.double().numpy(),
        faces=model.faces.numpy().astype(np.int64),
        bone_labels=list(model.bone_labels),
        bone_parents=[int(p) for p in model.bone_parents],
        coco=coco,
        coco_labels=labels,
        version=version,
    )
    _check_affine(data)
    return data


def _check_affine(data: AnnyData) -> None:
    """Guard against Anny API drift: the affine maps must reproduce Anny's forward pass."""
    import torch

    rng = np.random.default_rng(0)
    ph = rng.random((3, 6))
    c = data.coefficients(ph)
    with torch.no_grad():
        out = data.model(phenotype_kwargs=torch.as_tensor(ph))
    rest = data.template[None] + np.einsum("cvd,bc->bvd", data.blendshapes, c)
    heads = data.heads[None] + np.einsum("cjd,bc->bjd", data.head_blendshapes, c)
    err_v = np.abs(rest - out["rest_vertices"].numpy()).max()
    err_h = np.abs(heads - out["rest_bone_heads"].numpy()).max()
    if err_v > 1e-9 or err_h > 1e-9:
        raise RuntimeError(f"Anny is not affine in its coefficients as expected ({err_v}, {err_h})")


def sample_phenotypes(data: AnnyData, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(n,6) phenotypes and (n,) morphological ages (years) of bodies from Anny's prior."""
    import torch
    from anny.shape_distribution import SimpleShapeDistribution

    torch.manual_seed(seed)
    dist = SimpleShapeDistribution(data.model)
    age, ph = dist.sample(n)
    p = torch.stack([ph[k] for k in data.model.phenotype_labels], dim=1).numpy()
    return p.astype(np.float64), age.numpy().astype(np.float64)


def sample_population(data: AnnyData, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(n,C) coefficients and (n,) morphological ages of bodies from Anny's prior."""
    ph, age = sample_phenotypes(data, n, seed)
    return data.coefficients(ph), age


# ------------------------------------------------------------------------------ kinematics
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


# ------------------------------------------------------------------------------------ mesh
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


# ------------------------------------------------------------------------------ shape space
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


# --------------------------------------------------------------------------- regressors
def fit_local_regressor(
    pop: Population, mean: np.ndarray, basis: np.ndarray, centre: np.ndarray, radius: float,
    ridge: float = RIDGE, allowed: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Vertex weights ``w`` with ``w · vertices ≈`` a point that is affine in ``c``.

    Minimises the population mean squared error ``E_c |w·V(c) - (mean + basis·(c - c̄))|²``
    plus ``ridge · tr(DᵀD)/n · |w|²`` over the template vertices within ``radius`` of
    ``centre``, subject to ``Σw = 1`` (translation equivariance) and an exact fit on the mean
    body.

    Args:
        mean: (3,) target on the mean body. basis: (3,C) its change per coefficient.
        centre: (3,) where the support is centred (template frame). radius: metres.
        allowed: optional (V,) bool mask of the vertices the support may use.

    Returns:
        idx: (n,) model vertex indices. w: (n,) weights.
    """
    dist = np.linalg.norm(pop.verts_mean - centre, axis=1)
    if allowed is not None:
        dist = np.where(allowed, dist, np.inf)
    idx = np.flatnonzero(dist <= radius)
    if len(idx) < 8:
        idx = np.argsort(dist)[:8]
    xbar = pop.verts_mean[idx] - mean  # (n,3)
    a = np.einsum("nac,cr->anr", pop.verts_basis[idx], pop.chol)  # (3,n,R)
    g = basis @ pop.chol  # (3,R)
    d = np.concatenate([a[i].T for i in range(3)])  # (3R,n)
    t = np.concatenate([g[i] for i in range(3)])
    n = len(idx)
    ata = d.T @ d
    lam = ridge * np.trace(ata) / n
    e = np.vstack([np.ones(n), xbar.T])  # (4,n)
    f = np.array([1.0, 0.0, 0.0, 0.0])
    kkt = np.block([[ata + lam * np.eye(n), e.T], [e, np.zeros((4, 4))]])
    sol = np.linalg.solve(kkt, np.concatenate([d.T @ t, f]))
    return idx, sol[:n]


def _base_name(name: str) -> str:
    return name.replace("left_", "").replace("right_", "")


def tree_neighbourhood(joint: int, hops: int) -> set[int]:
    """SMPL joints within ``hops`` edges of ``joint`` in the kinematic tree."""
    near = {joint}
    for _ in range(hops):
        near |= {j for j, p in enumerate(SMPL_PARENTS) if p in near}
        near |= {SMPL_PARENTS[j] for j in near if SMPL_PARENTS[j] >= 0}
    return near


def fit_point_regressors(
    pop: Population, means: np.ndarray, bases: np.ndarray, names: list[str], base_radius,
    mirror: np.ndarray, val_verts: np.ndarray, val_points: np.ndarray, max_error: float,
    allowed=None,
) -> tuple[np.ndarray, dict]:
    """Local regressors of points (joints or keypoints), radius chosen on validation bodies.

    For each point the support radius is the smallest ``base_radius(name) × RADIUS_SCALES``
    whose worst validation error is within ``max_error`` (else the most accurate); the
    support is also limited to ``allowed(point index)`` (a (V,) mask) when given.
    Left-side points are fitted and mirrored onto the right (the mesh is mirror-symmetric),
    mid-plane points are symmetrised, so the regressor is exactly symmetric.

    Args:
        means: (P,3), bases: (P,3,C) the points as affine maps of ``c``.
        val_verts: (B,V,3), val_points: (B,P,3) validation bodies.

    Returns:
        (P,V) weights, and {name: chosen radius}.
    """
    nv = len(pop.verts_mean)
    reg = np.zeros((len(names), nv))
    radii = {}
    for p, name in enumerate(names):
        if name.startswith("right_"):
            continue
        best = None
        for scale in RADIUS_SCALES:
            radius = base_radius(name) * scale
            idx, w = fit_local_regressor(pop, means[p], bases[p], means[p], radius,
                                         allowed=None if allowed is None else allowed(p))
            pred = np.einsum("n,bna->ba", w, val_verts[:, idx])
            err = np.linalg.norm(pred - val_points[:, p], axis=-1).max()
            if best is None or err < best[0]:
                best = (err, radius, idx, w)
            if err <= max_error:
                best = (err, radius, idx, w)
                break
        _, radius, idx, w = best
        radii[name] = radius
        reg[p, idx] = w
        if name.startswith("left_"):
            q = names.index("right_" + name[5:])
            reg[q, mirror[idx]] = w
            radii[names[q]] = radius
        else:
            reg[p] = 0.5 * (reg[p] + reg[p, mirror])
    return reg, radii


def keypoint_layouts(
    coco_reg: np.ndarray, coco_labels: list[str], template: np.ndarray
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """(K,24) joint and (K,V) vertex weights of every human layout (see KEYPOINT_NOTES)."""
    nv = len(template)
    mid = np.flatnonzero(np.abs(template[:, 0]) < 1e-6)
    head_top = int(mid[np.argmax(template[mid, 1])])
    jx = {n: i for i, n in enumerate(SMPL_JOINT_NAMES)}

    def k(name):  # Anny COCO point
        return np.zeros(24), coco_reg[coco_labels.index(name)]

    def jnt(name):
        w = np.zeros(24)
        w[jx[name]] = 1.0
        return w, np.zeros(nv)

    def mean(*terms):
        return tuple(sum(t[i] for t in terms) / len(terms) for i in range(2))

    def top():
        v = np.zeros(nv)
        v[head_top] = 1.0
        return np.zeros(24), v

    limbs = {n: k(n) for n in coco_labels}
    upper_neck = mean(jnt("neck"), jnt("head"))
    defs: dict[str, dict] = {
        "coco17": {n: limbs[n] for n in get_layout("coco17").names},
        "body25": {
            **limbs, "neck": mean(limbs["left_shoulder"], limbs["right_shoulder"]),
            "mid_hip": mean(limbs["left_hip"], limbs["right_hip"]),
        },
        "mpii16": {
            **limbs, "pelvis": mean(limbs["left_hip"], limbs["right_hip"]),
            "thorax": mean(limbs["left_shoulder"], limbs["right_shoulder"]),
            "upper_neck": upper_neck, "head_top": top(),
        },
        "lsp14": {**limbs, "neck": upper_neck, "head_top": top()},
        "h36m17": {
            **{n: jnt(n) for n in SMPL_JOINT_NAMES}, "thorax": jnt("neck"),
            "spine": mean(jnt("pelvis"), jnt("neck")), "neck_base": jnt("head"), "head": top(),
        },
    }  # fmt: skip
    out = {}
    for lay in layout_names("human"):
        names = get_layout(lay).names
        if lay not in defs:
            raise RuntimeError(f"no keypoint definitions for human layout {lay!r}")
        jw = np.stack([defs[lay][n][0] for n in names])
        vw = np.stack([defs[lay][n][1] for n in names])
        out[lay] = (jw, vw)
    return out


# ------------------------------------------------------------------------------ metrics
def _err_stats(pred: np.ndarray, true: np.ndarray) -> dict[str, float]:
    e = np.linalg.norm(pred - true, axis=-1)
    return {"mean_mm": round(float(1e3 * e.mean()), 3), "max_mm": round(float(1e3 * e.max()), 2)}


def height(verts: np.ndarray) -> np.ndarray:
    """(…,V,3) -> (…,) standing height (y extent), metres."""
    return verts[..., 1].max(-1) - verts[..., 1].min(-1)


def linear_metrics(pop: Population, shape: ShapeSpace, jreg: np.ndarray, kreg: np.ndarray,
                   coef: np.ndarray, age: np.ndarray) -> dict:
    """Held-out accuracy of the shape space and the regressors (exact affine bodies)."""
    verts, joints = pop.bodies(coef)
    kps = pop.keypoints(coef)
    betas = shape.project(verts)
    recon = shape.v_template + np.einsum("vas,bs->bva", shape.shapedirs, betas)
    ev = np.linalg.norm(recon - verts, axis=-1)
    adult = age >= 18
    return {
        "heldout_bodies": int(len(coef)),
        "pca_vertex_error": {"mean_mm": round(float(1e3 * ev.mean()), 3),
                             "p99_mm": round(float(1e3 * np.percentile(ev, 99)), 2),
                             "max_mm": round(float(1e3 * ev.max()), 2)},
        "joint_regressor_error": _err_stats(np.einsum("jv,bva->bja", jreg, verts), joints),
        "model_joint_error": _err_stats(np.einsum("jv,bva->bja", jreg, recon), joints),
        "coco_regressor_error": _err_stats(np.einsum("kv,bva->bka", kreg, verts), kps),
        "betas_std_first4": [round(float(x), 3) for x in betas.std(0)[:4]],
        "height_m": {"mean_body": round(float(height(shape.v_template)), 3),
                     "adults_min": round(float(height(verts[adult]).min()), 3),
                     "adults_max": round(float(height(verts[adult]).max()), 3),
                     "all_min": round(float(height(verts).min()), 3)},
    }  # fmt: skip


def regressor_conditioning(reg: np.ndarray, template: np.ndarray, points: np.ndarray) -> dict:
    dist = np.linalg.norm(template[None] - points[:, None], axis=-1)
    return {"max_l1": round(float(np.abs(reg).sum(1).max()), 2),
            "max_l2": round(float(np.linalg.norm(reg, axis=1).max()), 3),
            "max_support_radius_m": round(float(dist[reg != 0].max()), 3)}  # fmt: skip


# ------------------------------------------------------------------------------ writing
def write_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """A byte-reproducible ``.npz`` (numpy ``.npy`` members, fixed zip timestamps), written to a
    temp file beside ``path`` and moved into place with ``os.replace``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh, zipfile.ZipFile(fh, "w", zipfile.ZIP_DEFLATED) as zf:
            for key in sorted(arrays):
                buf = io.BytesIO()
                np.lib.format.write_array(buf, np.asarray(arrays[key]), allow_pickle=False)
                info = zipfile.ZipInfo(f"{key}.npy", date_time=(1980, 1, 1, 0, 0, 0))
                info.compress_type = zipfile.ZIP_DEFLATED
                info.external_attr = 0o644 << 16
                zf.writestr(info, buf.getvalue(), compresslevel=9)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _strs(items) -> np.ndarray:
    return np.array([str(x) for x in items], dtype=str)


# ------------------------------------------------------------------------------ build
@dataclass
class BuildConfig:
    """Options of one build (all part of the provenance)."""

    seed: int = 0
    train_samples: int = 4000
    validation_samples: int = 500
    test_samples: int = 1000
    components: int = 16
    target_vertices: int | None = 6890  # None: Anny's full resolution


def build(cfg: BuildConfig) -> tuple[dict[str, np.ndarray], dict]:
    """Run the whole pipeline; returns the file's arrays and a report."""
    t0 = time.time()
    data = load_anny()
    t_anny = time.time() - t0
    coef_train, _ = sample_population(data, cfg.train_samples, cfg.seed)
    coef_val, _ = sample_population(data, cfg.validation_samples, cfg.seed + 1)
    coef_test, age_test = sample_population(data, cfg.test_samples, cfg.seed + 2)
    rig = make_rig(data, coef_train.mean(0))
    mean_full, _ = tposed_bodies(data, rig, coef_train.mean(0)[None])
    res, mesh_info = build_resampling(mean_full[0], data.faces, cfg.target_vertices)
    pop = linearise(data, rig, res, coef_train)
    shape = pca(pop, cfg.components)
    val_v, val_j = pop.bodies(coef_val)
    weights = res.take(rig.weights)
    part = weights.argmax(1)  # dominant skinning joint of each vertex
    jreg, jradii = fit_point_regressors(
        pop, pop.joints_mean, pop.joints_basis, list(SMPL_JOINT_NAMES),
        lambda n: JOINT_RADIUS[_base_name(n)], res.mirror, val_v, val_j, MAX_JOINT_ERROR,
        allowed=lambda j: np.isin(part, sorted(tree_neighbourhood(j, JOINT_HOPS))),
    )  # fmt: skip
    kreg, _ = fit_point_regressors(
        pop, pop.kp_mean, pop.kp_basis, data.coco_labels, lambda n: KEYPOINT_RADIUS,
        res.mirror, val_v, pop.keypoints(coef_val), MAX_KEYPOINT_ERROR,
    )  # fmt: skip
    layouts = keypoint_layouts(kreg, data.coco_labels, shape.v_template)
    metrics = linear_metrics(pop, shape, jreg, kreg, coef_test, age_test)
    # joints of Anny as an affine function of betas (least squares over the population)
    nv = len(shape.v_template)
    cov_root = pop.verts_basis.reshape(nv * 3, -1) @ pop.chol
    z_to_beta = (shape.basis.T @ cov_root) / shape.std[:, None]
    joint_dirs = np.einsum("jac,cr,kr->jak", pop.joints_basis, pop.chol, z_to_beta)
    metrics["pca_explained_variance"] = round(float(shape.explained.sum()), 6)
    metrics["joint_regressor"] = regressor_conditioning(jreg, shape.v_template, pop.joints_mean)
    metrics["joint_support_radius_m"] = {k: round(v, 3) for k, v in jradii.items()}
    metrics["mesh"] = mesh_info
    provenance = {
        "script": "scripts/build_human_model.py", "model": MODEL_NAME, "anny_version": data.version,
        "anny_model": "anny.Anny(rig='anny', topology='anny', phenotypes='default', "
                      "skinning_method='lbs')",
        "population": "anny.shape_distribution.SimpleShapeDistribution (morphological age "
                      "U(0,90), adults and children)",
        **{k: getattr(cfg, k) for k in ("seed", "train_samples", "validation_samples",
                                        "test_samples", "components", "target_vertices")},
        "ridge": RIDGE, "joint_hops": JOINT_HOPS, "max_joint_error_m": MAX_JOINT_ERROR,
        "max_keypoint_error_m": MAX_KEYPOINT_ERROR,
        "heldout_metrics": {k: metrics[k] for k in ("pca_vertex_error", "joint_regressor_error",
                                                    "model_joint_error", "coco_regressor_error")},
        "keypoints": KEYPOINT_NOTES,
    }  # fmt: skip
    f32 = np.float32
    arrays: dict[str, np.ndarray] = {
        "format_version": np.array(1, dtype=np.int64),
        "name": np.array(MODEL_NAME if cfg.target_vertices else MODEL_NAME + "_fullres"),
        "kind": np.array("smpl"),
        "body_class": np.array("human"),
        "v_template": shape.v_template.astype(f32),
        "shapedirs": shape.shapedirs.astype(f32),
        "J_regressor": jreg.astype(f32),
        "weights": weights.astype(f32),
        "parents": np.array(SMPL_PARENTS, dtype=np.int64),
        "faces": res.faces.astype(np.int64),
        "joint_names": _strs(SMPL_JOINT_NAMES),
        "kp_layouts": _strs(sorted(layouts)),
        "licence": np.array(LICENCE),
        "provenance": np.array(json.dumps(provenance, indent=1)),
        "extra_anny_vertex_index": res.index.astype(np.int64),
        "extra_mirror_vertices": res.mirror.astype(np.int64),
        "extra_anny_frame_rotation": ANNY_TO_BODY.astype(f32),
        "extra_anny_frame_translation": rig.offset.astype(f32),
        "extra_anny_tpose_rotations": rig.tpose.astype(f32),
        "extra_rest_joints": pop.joints_mean.astype(f32),
        "extra_joint_shapedirs": joint_dirs.astype(f32),
        "extra_pca_explained_variance": shape.explained.astype(f32),
    }
    for lay, (jw, vw) in layouts.items():
        arrays[f"kp_{lay}_joint_weights"] = jw.astype(f32)
        arrays[f"kp_{lay}_vertex_weights"] = vw.astype(f32)
    # keypoint-only fitting skins only the vertices the keypoints use: keep 32 per keypoint
    record = BodyModelData.from_arrays(arrays)
    metrics["sparse_keypoint_error"] = sparsify_keypoint_regressors(
        record, SPARSE_KP_VERTICES, mirror=res.mirror
    )
    for lay, (_, vw) in record.keypoint_regressors.items():
        arrays[f"kp_{lay}_vertex_weights"] = vw.astype(f32)
    provenance["sparse_keypoint_vertices"] = SPARSE_KP_VERTICES
    provenance["sparse_keypoint_error"] = metrics["sparse_keypoint_error"]
    arrays["provenance"] = np.array(json.dumps(provenance, indent=1))
    metrics["build_seconds"] = round(time.time() - t0, 1)
    metrics["anny_load_seconds"] = round(t_anny, 1)
    return arrays, metrics


# ------------------------------------------------------------------------------ evaluate
def evaluate_file(path: Path, num_bodies: int = 200, seed: int = 12345) -> dict:
    """Held-out round trip of a built file against Anny's own forward pass.

    Bodies are drawn from Anny's prior with a seed the build does not use, T-posed by Anny's
    forward kinematics and skinning (``pose_parameterization="world"``, each bone given the
    transform of its SMPL joint under the file's ``extra_anny_tpose_rotations``), mapped to the
    model's vertices and frame with the file's ``extra_anny_*`` arrays; betas are fitted by
    least squares. Reports the vertex error of the fit, the file's ``J_regressor`` on Anny's
    vertices and on the fitted model vs Anny's posed joints, and the fitted betas' spread.
    """
    import torch

    z = np.load(path, allow_pickle=False)
    data = load_anny()
    ph, age = sample_phenotypes(data, num_bodies, seed)
    group, anchors = bone_groups(data.bone_labels)
    tpose = z["extra_anny_tpose_rotations"].astype(np.float64)
    rot = z["extra_anny_frame_rotation"].astype(np.float64)
    trans = z["extra_anny_frame_translation"].astype(np.float64)
    index = z["extra_anny_vertex_index"]
    verts, joints = [], []
    for start in range(0, num_bodies, 50):
        p = torch.as_tensor(ph[start : start + 50])
        with torch.no_grad():
            rest = data.model(phenotype_kwargs=p)
        heads = rest["rest_bone_heads"].numpy()
        rest_poses = rest["rest_bone_poses"].numpy()
        j_rest = np.einsum("jn,bnd->bjd", anchors, heads)
        world, posed = fk(tpose, j_rest)
        t = np.tile(np.eye(4), (len(p), 24, 1, 1))
        t[:, :, :3, :3] = world
        t[:, :, :3, 3] = posed - np.einsum("jab,njb->nja", world, j_rest)
        bone_world = np.einsum("nbij,nbjk->nbik", t[:, group], rest_poses)
        with torch.no_grad():
            out = data.model(pose_parameters=torch.as_tensor(bone_world), phenotype_kwargs=p,
                             pose_parameterization="world")  # fmt: skip
        v = out["vertices"].numpy()[:, index]
        bone_heads = out["bone_poses"].numpy()[:, :, :3, 3]
        verts.append(v @ rot.T + trans)
        joints.append(np.einsum("jn,bnd->bjd", anchors, bone_heads) @ rot.T + trans)
    verts, joints = np.concatenate(verts), np.concatenate(joints)
    tmpl = z["v_template"].astype(np.float64)
    sd = z["shapedirs"].astype(np.float64)
    jreg = z["J_regressor"].astype(np.float64)
    a = sd.reshape(-1, sd.shape[-1])
    betas = np.linalg.lstsq(a, (verts - tmpl).reshape(len(verts), -1).T, rcond=None)[0].T
    fitted = tmpl + np.einsum("vas,bs->bva", sd, betas)
    ev = np.linalg.norm(fitted - verts, axis=-1)
    return {
        "file": str(path), "bodies": num_bodies, "seed": seed,
        "fit_vertex_error": {"mean_mm": round(float(1e3 * ev.mean()), 3),
                             "max_mm": round(float(1e3 * ev.max()), 2)},
        "joint_regressor_error": _err_stats(np.einsum("jv,bva->bja", jreg, verts), joints),
        "model_joint_error": _err_stats(np.einsum("jv,bva->bja", jreg, fitted), joints),
        "betas_std_first4": [round(float(x), 3) for x in betas.std(0)[:4]],
        "betas_abs_max": round(float(np.abs(betas).max()), 2),
        "youngest_age": round(float(age.min()), 1),
    }  # fmt: skip


# ------------------------------------------------------------------------------ pictures
VIEWS = {
    "front": np.eye(3),  # viewer on +Z looking at the face, subject's left on the image right
    "side": np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]]),  # from the right
}


def render(verts: np.ndarray, faces: np.ndarray, view: str, size: tuple[int, int],
           window: tuple[np.ndarray, np.ndarray], color=(214, 178, 152)) -> np.ndarray:
    """Orthographic render (painter's algorithm, depth-sorted faces, Lambert shading).

    Args:
        verts: (V,3) body frame. faces: (F,3) outward triangles.
        view: key of ``VIEWS``. size: (width, height) pixels.
        window: ((x0, y0), (x1, y1)) image-plane rectangle in metres, kept fixed across panels.

    Returns:
        (H,W,3) uint8 RGB image.
    """
    import cv2

    q = verts @ VIEWS[view].T
    w, h = size
    lo, hi = np.asarray(window[0]), np.asarray(window[1])
    scale = min(w / (hi[0] - lo[0]), h / (hi[1] - lo[1]))
    centre = (lo + hi) / 2
    px = np.stack([(q[:, 0] - centre[0]) * scale + w / 2, h / 2 - (q[:, 1] - centre[1]) * scale], 1)
    tri = q[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-12
    light = np.array([0.35, 0.45, 1.0]) / np.linalg.norm([0.35, 0.45, 1.0])
    shade = 0.25 + 0.75 * np.clip(n @ light, 0, 1)
    img = np.full((h, w, 3), 255, np.uint8)
    for fi in np.argsort(tri[:, :, 2].mean(1)):  # far to near
        if n[fi, 2] <= 0:
            continue
        col = tuple(int(c * shade[fi]) for c in color)
        cv2.fillConvexPoly(img, np.round(px[faces[fi]] * 4).astype(np.int32), col, cv2.LINE_AA, 2)
    return img


def _label(img: np.ndarray, text: str) -> np.ndarray:
    import cv2

    out = img.copy()
    cv2.putText(out, text, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (40, 40, 40), 1, cv2.LINE_AA)
    return out


def _axis_angle(aa: np.ndarray) -> np.ndarray:
    """(J,3) axis-angle -> (J,3,3) rotation matrices (Rodrigues)."""
    out = np.tile(np.eye(3), (len(aa), 1, 1))
    for i, r in enumerate(aa):
        ang = np.linalg.norm(r)
        if ang > 1e-12:
            x, y, zz = r / ang
            k = np.array([[0.0, -zz, y], [zz, 0.0, -x], [-y, x, 0.0]])
            out[i] = np.eye(3) + np.sin(ang) * k + (1 - np.cos(ang)) * (k @ k)
    return out


def pose_model(z, betas: np.ndarray, pose: dict[str, tuple[float, float, float]]) -> np.ndarray:
    """Vertices (V,3) of a model file posed by ``{joint name: axis-angle}`` (plain LBS)."""
    v = z["v_template"].astype(np.float64) + z["shapedirs"].astype(np.float64) @ betas
    j = z["J_regressor"].astype(np.float64) @ v
    aa = np.zeros((24, 3))
    for name, r in pose.items():
        aa[SMPL_JOINT_NAMES.index(name)] = r
    world, posed = fk(_axis_angle(aa), j[None])
    t = posed[0] - np.einsum("jab,jb->ja", world, j)
    w = z["weights"].astype(np.float64)
    return np.einsum("vab,vb->va", np.einsum("vj,jab->vab", w, world), v) + w @ t


DOC_POSES: dict[str, dict[str, tuple[float, float, float]]] = {
    "A-pose": {"left_shoulder": (0, 0, -1.1), "right_shoulder": (0, 0, 1.1)},
    "walk": {"left_hip": (-0.45, 0, 0), "right_hip": (0.3, 0, 0), "right_knee": (0.6, 0, 0),
             "left_shoulder": (0.3, 0, -1.2), "right_shoulder": (-0.3, 0, 1.2),
             "left_elbow": (0, -0.5, 0), "right_elbow": (0, 0.9, 0)},
    "reach": {"spine2": (0.2, 0, 0.1), "left_shoulder": (0, 0, 0.9), "left_elbow": (0, -0.3, 0),
              "right_shoulder": (0, 0.3, 1.3), "right_elbow": (0, 1.5, 0), "neck": (0, 0.4, 0),
              "left_knee": (0.3, 0, 0), "right_hip": (0, 0, 0.25)},
}  # fmt: skip


def render_docs(model_path: Path, out_dir: Path) -> list[Path]:
    """``human_shapes.png`` (mean and ±2σ of the first three components, front and side),
    ``human_joints.png`` (SMPL joints in red, COCO-17 keypoints in blue on the mean body) and
    ``human_poses.png`` (the mean body and ±2σ of the first component, posed by LBS)."""
    import cv2

    z = np.load(model_path, allow_pickle=False)
    tmpl, sd, faces = z["v_template"], z["shapedirs"], z["faces"]
    jreg = z["J_regressor"]
    out_dir.mkdir(parents=True, exist_ok=True)
    bodies = {(k, s): tmpl + s * sd[:, :, k] for k in range(3) for s in (-2.0, 0.0, 2.0)}
    allv = np.concatenate(list(bodies.values()))
    lo, hi = allv.min(0) - 0.03, allv.max(0) + 0.03
    front = ((lo[0], lo[1]), (hi[0], hi[1]))
    side = ((lo[2] - 0.1, lo[1]), (hi[2] + 0.1, hi[1]))
    fw = int(round(400 * (hi[0] - lo[0]) / (hi[1] - lo[1])))
    sw = int(round(400 * (hi[2] - lo[2] + 0.2) / (hi[1] - lo[1])))
    rows = []
    for k in range(3):
        row = []
        for s in (-2.0, 0.0, 2.0):
            v = bodies[(k, s)]
            tag = "mean" if s == 0 else f"beta{k + 1} {s:+.0f}"
            tag += f"  {height(v):.2f} m"
            row.append(_label(render(v, faces, "front", (fw, 400), front), tag))
            row.append(render(v, faces, "side", (sw, 400), side))
            row.append(np.full((400, 8, 3), 255, np.uint8))
        rows.append(np.concatenate(row, 1))
    shapes = np.concatenate(rows, 0)
    paths = [out_dir / "human_shapes.png"]
    cv2.imwrite(str(paths[0]), shapes[..., ::-1])
    # joints and keypoints
    panels = []
    joints = jreg @ tmpl
    jw, vw = z["kp_coco17_joint_weights"], z["kp_coco17_vertex_weights"]
    kps = jw @ joints + vw @ tmpl
    front = ((-0.9, -0.92), (0.9, 0.82))
    side = ((-0.4, -0.92), (0.4, 0.82))
    for view, win, size in (("front", front, (580, 560)), ("side", side, (260, 560))):
        img = render(tmpl, faces, view, size, win, color=(225, 215, 205))
        lo, hi = np.asarray(win[0]), np.asarray(win[1])
        scale = min(size[0] / (hi[0] - lo[0]), size[1] / (hi[1] - lo[1]))
        c = (lo + hi) / 2

        def to_px(p, v=view, sc=scale, cc=c, sz=size):
            q = p @ VIEWS[v].T
            return (int((q[0] - cc[0]) * sc + sz[0] / 2), int(sz[1] / 2 - (q[1] - cc[1]) * sc))

        for j, p in enumerate(SMPL_PARENTS):
            if p >= 0:
                cv2.line(img, to_px(joints[j]), to_px(joints[p]), (200, 60, 60), 1, cv2.LINE_AA)
        for p in joints:
            cv2.circle(img, to_px(p), 3, (220, 30, 30), -1, cv2.LINE_AA)
        for p in kps:
            cv2.circle(img, to_px(p), 3, (30, 60, 220), -1, cv2.LINE_AA)
        panels.append(img)
    paths.append(out_dir / "human_joints.png")
    cv2.imwrite(str(paths[1]), np.concatenate(panels, 1)[..., ::-1])
    # posed bodies
    rows = []
    win_f, win_s = ((-1.0, -1.0), (1.0, 1.45)), ((-0.8, -1.0), (0.8, 1.45))
    for s in (-2.0, 0.0, 2.0):
        betas = np.zeros(sd.shape[-1])
        betas[0] = s
        row = []
        for name, pose in DOC_POSES.items():
            v = pose_model(z, betas, pose)
            tag = f"{name}, beta1 {s:+.0f}" if s else f"{name}, mean"
            row.append(_label(render(v, faces, "front", (300, 368), win_f), tag))
            row.append(render(v, faces, "side", (240, 368), win_s))
        rows.append(np.concatenate(row, 1))
    paths.append(out_dir / "human_poses.png")
    cv2.imwrite(str(paths[2]), np.concatenate(rows, 0)[..., ::-1])
    return paths


# ------------------------------------------------------------------------------ CLI
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT, help="output .npz")
    ap.add_argument("--full-resolution", action="store_true",
                    help="keep Anny's full mesh (13,492 vertices) instead of decimating")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--train-samples", type=int, default=4000)
    ap.add_argument("--components", type=int, default=16)
    ap.add_argument("--target-vertices", type=int, default=6890)
    ap.add_argument("--evaluate", type=Path, metavar="NPZ",
                    help="only evaluate a built file against Anny's forward pass")
    ap.add_argument("--evaluate-bodies", type=int, default=200)
    ap.add_argument("--render-docs", type=Path, metavar="DIR",
                    help="only render docs/human_*.png from --out")
    ap.add_argument("--json", action="store_true", help="print the report as one JSON line")
    args = ap.parse_args(argv)
    if args.evaluate is not None:
        report = evaluate_file(args.evaluate, args.evaluate_bodies)
    elif args.render_docs is not None:
        report = {"written": [str(p) for p in render_docs(args.out, args.render_docs)]}
    else:
        cfg = BuildConfig(seed=args.seed, train_samples=args.train_samples,
                          components=args.components,
                          target_vertices=None if args.full_resolution else args.target_vertices)
        arrays, report = build(cfg)
        write_npz(args.out, arrays)
        report["written"] = str(args.out)
    print(json.dumps(report) if args.json else json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
