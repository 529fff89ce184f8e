"""Keypoint regressors of the quadruped layouts from joints and surface vertices.

Each keypoint is a convex combination of posed joints and posed vertices (weights sum to 1, so
keypoints move rigidly with the body). Semantics follow the annotation formats, with the left
side on +X:

- StanfordExtra / Animal-Pose (``keypoint_definitions.csv``): "paw" is the paw (hoof) itself,
  "middle joint"/"knee" is the carpus (front) or hock (rear), "top"/"elbow" is the elbow (front)
  or stifle (rear) -- the joints SMAL fitting code uses for these slots (``LFoot``/``LLeg3``/
  ``LLeg2`` and ``LFootBack``/``LLegBack3``/``LLegBack2``). The paw keypoint is the centroid of
  the paw vertices (inside the paw, near the ground).
- AP-10K: its legs are shoulder-elbow-paw and hip-knee-paw, so there "top" is the shoulder
  (``LLeg1``) or hip (``LLegBack1``) and "knee" the elbow (``LLeg2``) or stifle
  (``LLegBack2``); "neck" is the neck base joint.
- Surface points: nose tip, chin, eyes, ear tips, withers, throat and tail tip are small
  vertex patches at the template's landmarks, pulled 5 % toward a nearby interior joint so
  they lie just under the skin; ear bases are the ear joints, tail start is ``Tail1``.
"""

from __future__ import annotations

import numpy as np

from bodymodels.layouts import get_layout
from bodymodels.quadruped_gen.skeleton import JOINT_INDEX, BodyGeometry

__all__ = ["KEYPOINT_LAYOUTS", "keypoint_definitions", "keypoint_regressors"]

KEYPOINT_LAYOUTS = ("stanford_extra24", "animal_pose20", "ap10k17")

_J = JOINT_INDEX
#: surface keypoints lean this much toward an interior joint, so that they sit just under the
#: skin even where the surface patch is concave (eye sockets, the stop)
_ANCHOR_WEIGHT = 0.05
# slot name -> ("joint", joint name) | ("surface", landmark, vertex count) | ("paw", landmark)
_COMMON = {
    "left_front_paw": ("paw", "paw_fl"), "right_front_paw": ("paw", "paw_fr"),
    "left_rear_paw": ("paw", "paw_rl"), "right_rear_paw": ("paw", "paw_rr"),
    "left_front_knee": ("joint", "LLeg3"), "right_front_knee": ("joint", "RLeg3"),
    "left_rear_knee": ("joint", "LLegBack3"), "right_rear_knee": ("joint", "RLegBack3"),
    "left_front_top": ("joint", "LLeg2"), "right_front_top": ("joint", "RLeg2"),
    "left_rear_top": ("joint", "LLegBack2"), "right_rear_top": ("joint", "RLegBack2"),
    "tail_start": ("joint", "Tail1"), "tail_end": ("surface", "tail_tip", 3, "Tail7"),
    "left_ear_base": ("joint", "LEar"), "right_ear_base": ("joint", "REar"),
    "nose": ("surface", "nose_tip", 3, "Head"), "chin": ("surface", "chin", 3, "Mouth"),
    "left_ear_tip": ("surface", "ear_tip_l", 2, "LEar"),
    "right_ear_tip": ("surface", "ear_tip_r", 2, "REar"),
    "left_eye": ("surface", "eye_l", 2, "Head"), "right_eye": ("surface", "eye_r", 2, "Head"),
    "withers": ("surface", "withers", 3, "spine3"), "throat": ("surface", "throat", 3, "Neck"),
    "neck": ("joint", "Neck"),
}  # fmt: skip
_AP10K_LEGS = {
    "left_front_top": ("joint", "LLeg1"), "right_front_top": ("joint", "RLeg1"),
    "left_front_knee": ("joint", "LLeg2"), "right_front_knee": ("joint", "RLeg2"),
    "left_rear_top": ("joint", "LLegBack1"), "right_rear_top": ("joint", "RLegBack1"),
    "left_rear_knee": ("joint", "LLegBack2"), "right_rear_knee": ("joint", "RLegBack2"),
}  # fmt: skip


def keypoint_definitions(layout: str) -> dict[str, tuple]:
    """Slot name -> definition for one layout (see the module docstring)."""
    defs = dict(_COMMON)
    if layout == "ap10k17":
        defs.update(_AP10K_LEGS)
    return defs


def _paw_vertices(
    geom: BodyGeometry, verts: np.ndarray, landmark: str, count: int = 10
) -> np.ndarray:
    c = geom.landmarks[landmark]
    d = np.linalg.norm(verts - c, axis=1)
    return np.argsort(d)[:count]


def keypoint_regressors(
    geom: BodyGeometry,
    verts: np.ndarray,
    mirror: np.ndarray,
    layouts: tuple[str, ...] = KEYPOINT_LAYOUTS,
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Joint and vertex weights of every keypoint of ``layouts``.

    Args:
        geom: the body the template was meshed from (its landmarks pick the vertices).
        verts: (V,3) that body's mesh vertices.
        mirror: (V,) vertex mirror map; right-side patches are the mirror images of the left
            ones, so the regressors are exactly symmetric.
        layouts: layout names.

    Returns:
        layout -> ((K,35) joint weights, (K,V) vertex weights), float64, rows summing to 1.
    """
    nv = len(verts)
    out = {}
    for lay_name in layouts:
        lay = get_layout(lay_name)
        defs = keypoint_definitions(lay_name)
        jw = np.zeros((lay.num_keypoints, 35))
        vw = np.zeros((lay.num_keypoints, nv))
        for k, slot in enumerate(lay.names):
            if slot not in defs:
                continue  # undefined for this model: both rows stay zero
            kind, what, *rest = defs[slot]
            if kind == "joint":
                jw[k, _J[what]] = 1.0
                continue
            right = what.endswith("_r") or what.endswith("fr") or what.endswith("rr")
            left_name = what[:-1] + "l" if right else what
            if kind == "paw":
                idx = _paw_vertices(geom, verts, left_name)
            else:
                c = geom.landmarks[left_name]
                idx = np.argsort(np.linalg.norm(verts - c, axis=1))[: rest[0]]
            if right:
                idx = mirror[idx]
            elif kind == "surface" and not left_name.endswith("_l"):
                idx = np.unique(np.concatenate([idx, mirror[idx]]))  # mid-line: symmetric patch
            anchor = _ANCHOR_WEIGHT if kind == "surface" else 0.0
            vw[k, idx] = (1.0 - anchor) / len(idx)
            if anchor:
                jw[k, _J[rest[1]]] = anchor
        out[lay_name] = (jw, vw)
    return out
