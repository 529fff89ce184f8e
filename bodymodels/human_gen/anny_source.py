"""Anny, the source of the built-in human: loading it as affine maps of its blend-shape
coefficients, its population prior, and the assignment of its 104 bones to SMPL's 24 joints.

Frames: Anny's own (Z up, facing -Y, subject's left +X), metres; :data:`ANNY_TO_BODY` maps it
to the DeMR body frame (Y up, facing +Z, left +X).
"""

from __future__ import annotations

import os
import re
import warnings
from dataclasses import dataclass

import numpy as np

from bodymodels.skeletons import SMPL_JOINT_NAMES

__all__ = [
    "ANNY_TO_BODY",
    "ANNY_VERSION_TESTED",
    "BONE_GROUPS",
    "JOINT_ANCHORS",
    "AnnyData",
    "bone_groups",
    "load_anny",
    "sample_phenotypes",
    "sample_population",
]

ANNY_VERSION_TESTED = "0.6.2"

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

    try:
        import anny
        from anny.paths import get_anny_root_dir
    except ImportError as exc:
        raise ImportError(
            "anny is not installed (the build-models extra): pip install --no-deps "
            "anny==0.6.2 && pip install roma pyyaml pillow requests safetensors"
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
