"""Quadruped postures: anatomical joint angles -> SMAL-tree poses, and posture hypotheses.

A posture is a rotation of the whole body relative to gravity (``root``) plus local joint
rotations (``pose``). The two are kept apart on purpose: a sitting dog is its trunk pitched
nose-up by ~40° *and* folded hind limbs; a fit that starts from a sitting hypothesis needs
both, and the pose prior (:mod:`priors.posture_prior`) covers only the joint rotations (the
root describes where the camera is, which no prior over bodies should know).

Anatomical convention (DeMR body frame: +Y up, facing +Z, the animal's left +X; rest =
standing). A pose is *data*: a mapping ``"<part>.<dof>" -> degrees`` (``"L."``/``"R."`` in
front of a limb part restricts it to one side; without it both sides get the value), turned
into local axis-angle components about the joint's anatomical axes:

- limbs (:data:`LIMB_PARTS`): ``flex`` (sagittal, about +X, signed so that + is anatomical
  flexion of that joint: shoulder and carpus swing their distal segment caudally, elbow and
  hip cranially, stifle caudally, tarsus cranially, digits palmar/plantar), ``abd`` (about +Z,
  + moves the distal segment away from the midline) and ``rot`` (about +Y, + turns the toes
  outwards);
- axial parts (:data:`AXIAL_PARTS`: spine, lumbar, thoracic, neck, head, jaw): ``flex`` (+ =
  ventral flexion: the cranial end goes down; for the jaw, opening), ``bend`` (+ = the cranial
  end to the animal's left) and ``twist`` (about +Z);
- tail (``tail``: all seven segments; ``tail_base``: the first): ``raise`` (+ = the tip goes up),
  ``bend`` (+ = the tip to the animal's left).

A part spanning several joints (spine, lumbar, thoracic, tail) shares its angle equally among
them, so ``"spine.bend": 12`` is 12° of lateral bend summed along the spine. The SMAL joint
mapping was read from the built-in model's rest joints: LLeg1 shoulder (scapulohumeral),
LLeg2 elbow, LLeg3 carpus, LFoot metacarpophalangeal; LLegBack1 hip (at the root), LLegBack2
stifle, LLegBack3 tarsus, LFootBack metatarsophalangeal.

Models: the built-in quadruped's local rotations are in the body frame; an official SMAL file
keeps its native frame (``frame_rotation`` F maps it to the body frame), so a body-frame local
rotation vector ``r`` becomes ``F^T r`` there (:func:`to_model_frames`). The posture root is a
body-frame rotation for every model: a fit's global orientation is ``R_upright @ root``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import torch

from bodymodels.rotations import axis_angle_to_matrix
from bodymodels.skeletons import SMAL_JOINT_NAMES

__all__ = [
    "AXIAL_PARTS",
    "LIMB_PARTS",
    "Posture",
    "anatomical_pose",
    "classify_posture",
    "cluster_of",
    "posture_clusters",
    "root_rotation",
    "to_model_frames",
]

_X, _Y, _Z = np.eye(3)

#: limb part -> ((left joint, right joint), sign of flexion about +X)
LIMB_PARTS: dict[str, tuple[tuple[str, str], float]] = {
    "shoulder": (("LLeg1", "RLeg1"), +1.0),
    "elbow": (("LLeg2", "RLeg2"), -1.0),
    "carpus": (("LLeg3", "RLeg3"), +1.0),
    "fore_digits": (("LFoot", "RFoot"), +1.0),
    "hip": (("LLegBack1", "RLegBack1"), -1.0),
    "stifle": (("LLegBack2", "RLegBack2"), +1.0),
    "tarsus": (("LLegBack3", "RLegBack3"), -1.0),
    "hind_digits": (("LFootBack", "RFootBack"), +1.0),
}
#: axial part -> joints sharing its angle
AXIAL_PARTS: dict[str, tuple[str, ...]] = {
    "spine": ("pelvis0", "spine", "spine0", "spine1", "spine2", "spine3"),
    "lumbar": ("pelvis0", "spine", "spine0"),
    "thoracic": ("spine1", "spine2", "spine3"),
    "neck": ("Neck",),
    "head": ("Head",),
    "jaw": ("Mouth",),
}
TAIL_PARTS: dict[str, tuple[str, ...]] = {
    "tail": ("Tail1", "Tail2", "Tail3", "Tail4", "Tail5", "Tail6", "Tail7"),
    "tail_base": ("Tail1",),
}
_AXIAL_DOFS = {"flex": _X, "bend": _Y, "twist": _Z}
_TAIL_DOFS = {"raise": _X, "bend": -_Y}  # the tail points backwards: its tip left is -Y


def _limb_axis(part: str, dof: str, side: int) -> np.ndarray:
    """Unit axis (body frame) of a limb DOF; ``side`` +1 left, -1 right."""
    sign = LIMB_PARTS[part][1]
    if dof == "flex":
        return sign * _X
    if dof == "abd":
        return side * _Z
    if dof == "rot":
        return side * _Y
    raise KeyError(f"limb DOF {dof!r} unknown (flex, abd, rot)")


def anatomical_pose(
    angles: Mapping[str, float], joint_names: tuple[str, ...] = SMAL_JOINT_NAMES
) -> np.ndarray:
    """(J,3) body-frame local axis-angle (radians) of anatomical ``angles`` (degrees).

    Args:
        angles: ``"<part>.<dof>"`` (optionally ``"L."``/``"R."`` first for a limb) -> degrees;
            see the module docstring. Unknown parts or DOFs raise ``KeyError``.
        joint_names: the SMAL-tree joint names of the model (35 or the first 33); a part whose
            joints the model lacks is skipped.

    Returns:
        (J,3) float64; the root (joint 0) is zero.
    """
    index = {n: i for i, n in enumerate(joint_names)}
    out = np.zeros((len(joint_names), 3))

    def add(joint: str, vec: np.ndarray) -> None:
        if joint in index:
            out[index[joint]] += vec

    for key, deg in angles.items():
        rad = np.radians(float(deg))
        side_spec, _, rest = key.partition(".") if key[:2] in ("L.", "R.") else ("", "", key)
        part, _, dof = rest.partition(".")
        if part in LIMB_PARTS:
            sides = {"L": (0, 1), "R": (1, -1)}
            for s in [side_spec] if side_spec else ["L", "R"]:
                k, sign = sides[s]
                add(LIMB_PARTS[part][0][k], rad * _limb_axis(part, dof, sign))
        elif side_spec:
            raise KeyError(f"{key!r}: only limb parts take a side prefix")
        elif part in AXIAL_PARTS or part in TAIL_PARTS:
            joints = AXIAL_PARTS.get(part) or TAIL_PARTS[part]
            dofs = _AXIAL_DOFS if part in AXIAL_PARTS else _TAIL_DOFS
            if dof not in dofs:
                raise KeyError(f"{key!r}: DOF {dof!r} unknown for {part} ({', '.join(dofs)})")
            for j in joints:
                add(j, rad / len(joints) * dofs[dof])
        else:
            parts = [*LIMB_PARTS, *AXIAL_PARTS, *TAIL_PARTS]
            raise KeyError(f"{key!r}: part {part!r} unknown (known: {', '.join(parts)})")
    return out


def root_rotation(pitch_up: float = 0.0, roll_right: float = 0.0, yaw_left: float = 0.0):
    """(3,3) body-frame rotation of the trunk relative to upright standing (degrees in).

    ``pitch_up``: nose up about the animal's left-right axis (a sitting dog ~40°);
    ``roll_right``: rolled onto its right flank (left side up; 90° = lateral recumbency on the
    right side); ``yaw_left``: turned to its left about the vertical. Applied as
    ``R = R_yaw R_roll R_pitch`` (pitch first, in the body frame).
    """
    p, r, y = np.radians([pitch_up, roll_right, yaw_left])
    aa = torch.tensor([[-p, 0, 0], [0, 0, r], [0, y, 0]], dtype=torch.float64)
    r = axis_angle_to_matrix(aa).numpy()
    return r[2] @ r[1] @ r[0]


def to_model_frames(pose_body: np.ndarray, model) -> np.ndarray:
    """(J,3) body-frame local rotation vectors -> the model's joint frames (``F^T r``; joint
    0 is passed through unchanged: the root is handled separately, as a body-frame rotation)."""
    from priors.joint_limits import model_frame_rotation

    f = model_frame_rotation(model)
    out = np.asarray(pose_body, np.float64).copy()
    out[1:] = out[1:] @ f  # row vectors: (F^T r)^T = r^T F
    return out


@dataclass(frozen=True)
class Posture:
    """A posture hypothesis.

    Attributes:
        name: cluster name (``"stand"``, ``"sit"``, ``"lie"``, ``"lie_lateral"``).
        root: (3,3) rotation of the body relative to upright standing, DeMR body frame
            (compose as ``R_fit_root = R_upright_hypothesis @ root``).
        pose: (J,3) local axis-angle of every joint in the MODEL's joint frames, radians;
            row 0 (the root) is zero.
    """

    name: str
    root: np.ndarray
    pose: np.ndarray


def posture_clusters(model, family: str = "dog") -> list[Posture]:
    """The cluster representatives of the posture library for ``model`` (a ``BodyModel`` or
    ``BodyModelData`` of the SMAL tree, built-in or official): stand, sit, lie (sternal,
    "sphinx") and lie_lateral, as authored in :mod:`priors.posture_library` for ``family``
    (``cat``/``dog``/``horse``/``cow``; a family that does not sit, e.g. horse, gets the
    dog's sitting posture too — a hypothesis, not a claim)."""
    from priors.posture_library import CLUSTERS

    return library_postures(model, CLUSTERS, family)


def library_postures(model, names: tuple[str, ...], family: str = "dog") -> list[Posture]:
    """Entries ``names`` of the posture library (:mod:`priors.posture_library`) for ``model`` (a
    SMAL-tree ``BodyModel`` or ``BodyModelData``), as :class:`Posture` starts named by their
    cluster (``stand_head_left`` -> ``"stand"``); the dog's entry where ``family`` has none."""
    from priors.posture_library import representative

    names_j = tuple(getattr(model, "joint_names", SMAL_JOINT_NAMES))
    if getattr(model, "kind", "smal") != "smal" or names_j != SMAL_JOINT_NAMES[: len(names_j)]:
        raise ValueError(f"posture starts need a SMAL-tree model; got joints {names_j[:4]}...")
    out = []
    for name in names:
        entry = representative(name, family)
        pose = to_model_frames(anatomical_pose(entry.angles, names_j), model)
        out.append(Posture(cluster_of(name), root_rotation(**entry.root), pose))
    return out


def cluster_of(name: str) -> str:
    """The cluster (``stand``/``sit``/``lie``/``lie_lateral``/...) a library entry belongs to."""
    from priors.posture_library import LIBRARY_CLUSTER

    return LIBRARY_CLUSTER[name]


#: :func:`classify_posture` thresholds: heights in front-leg lengths above the lowest limb
#: joint, angles in degrees. On held-out perturbed library poses with sampled family shapes
#: the trunk's higher end (hips or shoulders) is 0.81-1.6 leg lengths up standing and
#: walking, 0.28-0.76 lying; a sitting animal's hips 0.08-0.65 (galloping: 0.59 and up, but
#: level); the rule names every one of them right (``tests/test_postures.py``).
LIE_TRUNK_HEIGHT = 0.78
SIT_HIP_HEIGHT = 0.7
SIT_MIN_PITCH_DEG = 20.0
LATERAL_MIN_ROLL_DEG = 50.0
_GROUND_JOINTS = ("Leg2", "Leg3", "Foot", "LegBack2", "LegBack3", "FootBack")


def classify_posture(joints: np.ndarray, up: np.ndarray, joint_names=SMAL_JOINT_NAMES) -> str:
    """Geometric posture of a posed SMAL-tree body: ``stand``, ``sit``, ``lie`` or
    ``lie_lateral``.

    From the trunk's axes (forward: hips to withers; left: between the left and right
    shoulders and hips) and heights above the ground (the lowest limb joint along ``up``:
    paws, carpi, tarsi, elbows and stifles; a head or tail held low does not move it), in
    units of the front leg's length (shoulder-elbow-carpus-paw, pose-independent):
    ``lie_lateral`` when the left-right axis is tilted more than
    :data:`LATERAL_MIN_ROLL_DEG` from horizontal; ``lie`` when hips and shoulders are both
    lower than :data:`LIE_TRUNK_HEIGHT`; ``sit`` when the trunk is pitched nose-up by more
    than :data:`SIT_MIN_PITCH_DEG` with the hips lower than :data:`SIT_HIP_HEIGHT`; else
    ``stand``.

    Args:
        joints: (J,3) joint positions, metres, any frame.
        up: (3,) the world's up (against gravity) in that frame.
        joint_names: the model's joint names.
    """
    idx = {n: i for i, n in enumerate(joint_names)}
    j = np.asarray(joints, np.float64)
    up = np.asarray(up, np.float64) / np.linalg.norm(up)
    hips, withers = j[idx["root"]], j[idx["spine3"]]
    sh = 0.5 * (j[idx["LLeg1"]] + j[idx["RLeg1"]])
    left = (j[idx["LLeg1"]] - j[idx["RLeg1"]]) + (j[idx["LLegBack1"]] - j[idx["RLegBack1"]])
    fwd = (withers - hips) / np.linalg.norm(withers - hips)
    left /= np.linalg.norm(left)
    chain = [j[idx[n]] for n in ("LLeg1", "LLeg2", "LLeg3", "LFoot")]
    leg = sum(np.linalg.norm(b - a) for a, b in zip(chain[:-1], chain[1:], strict=True))
    low = [idx[f"{s}{n}"] for s in "LR" for n in _GROUND_JOINTS]
    ground = float((j[low] @ up).min())
    h_hip, h_sh = (hips @ up - ground) / leg, (sh @ up - ground) / leg
    if abs(left @ up) > np.sin(np.radians(LATERAL_MIN_ROLL_DEG)):
        return "lie_lateral"
    if max(h_hip, h_sh) < LIE_TRUNK_HEIGHT:
        return "lie"
    pitch = np.degrees(np.arcsin(np.clip(fwd @ up, -1.0, 1.0)))
    if pitch > SIT_MIN_PITCH_DEG and h_hip < SIT_HIP_HEIGHT:
        return "sit"
    return "stand"
