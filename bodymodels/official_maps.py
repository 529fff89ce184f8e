"""Keypoint maps for the official SMPL and SMAL models, as data.

Each map lists, per keypoint name of a layout, a *source*: ``("j", i)`` a model joint,
``("v", i)`` a mesh vertex, ``("mj", (i, k, ...))`` the mean of joints, or ``None`` when the
model does not define the keypoint. Vertex ids and joint choices follow the public fitters:
SMPL face vertices as in SMPLify-X/SPIN (nose 332, eyes 2800/6260, ears 583/4071, feet from
SMPLify-X's BODY-25 vertices), SMAL joints and vertices as SMALify/WLDO define them for
StanfordExtra (nose 1863, chin 26, ear tips 150/2124, eyes 3055/1097).

The official SMAL files' "L"/"R" joint names are not guaranteed to be the animal's anatomical
left (published maps disagree). :func:`bodymodels.loaders.load_smal` therefore decides the side
of every left/right source from the rest-pose geometry and swaps them when needed, so the
resulting map follows DeMR's convention: "left" = subject's left.
"""

from __future__ import annotations

import numpy as np

from bodymodels.layouts import get_layout

__all__ = ["SMPL_MAPS", "SMAL_MAPS", "SMAL_LR_SWAP", "build_regressor"]

Source = tuple | None

_SMPL_COMMON: dict[str, Source] = {
    "nose": ("v", 332), "left_eye": ("v", 2800), "right_eye": ("v", 6260),
    "left_ear": ("v", 583), "right_ear": ("v", 4071),
    "left_shoulder": ("j", 16), "right_shoulder": ("j", 17),
    "left_elbow": ("j", 18), "right_elbow": ("j", 19),
    "left_wrist": ("j", 20), "right_wrist": ("j", 21),
    "left_hip": ("j", 1), "right_hip": ("j", 2), "left_knee": ("j", 4), "right_knee": ("j", 5),
    "left_ankle": ("j", 7), "right_ankle": ("j", 8),
    "left_big_toe": ("v", 3216), "left_small_toe": ("v", 3226), "left_heel": ("v", 3387),
    "right_big_toe": ("v", 6617), "right_small_toe": ("v", 6624), "right_heel": ("v", 6787),
    "neck": ("j", 12), "mid_hip": ("j", 0), "pelvis": ("j", 0),
    "thorax": ("mj", (16, 17)), "upper_neck": ("j", 12), "head_top": ("v", 411),
    "spine": ("mj", (3, 6)), "neck_base": ("mj", (12, 15)), "head": ("v", 411),
}  # fmt: skip

SMPL_MAPS: dict[str, dict[str, Source]] = {
    lay: {n: _SMPL_COMMON[n] for n in get_layout(lay).names}
    for lay in ("coco17", "mpii16", "lsp14", "h36m17", "body25")
}
# H36M's "thorax" sits at the base of the neck, unlike MPII's mid-shoulder thorax.
SMPL_MAPS["h36m17"]["thorax"] = ("j", 12)

_SMAL_SE: dict[str, Source] = {
    "left_front_paw": ("j", 10), "left_front_knee": ("j", 9), "left_front_top": ("j", 8),
    "left_rear_paw": ("j", 20), "left_rear_knee": ("j", 19), "left_rear_top": ("j", 18),
    "right_front_paw": ("j", 14), "right_front_knee": ("j", 13), "right_front_top": ("j", 12),
    "right_rear_paw": ("j", 24), "right_rear_knee": ("j", 23), "right_rear_top": ("j", 22),
    "tail_start": ("j", 25), "tail_end": ("j", 31),
    "left_ear_base": ("j", 33), "right_ear_base": ("j", 34),
    "nose": ("v", 1863), "chin": ("v", 26),
    "left_ear_tip": ("v", 150), "right_ear_tip": ("v", 2124),
    "left_eye": ("v", 3055), "right_eye": ("v", 1097),
    "withers": ("j", 6), "throat": ("j", 15), "neck": ("j", 15),
}  # fmt: skip

SMAL_MAPS: dict[str, dict[str, Source]] = {
    lay: {n: _SMAL_SE[n] for n in get_layout(lay).names}
    for lay in ("stanford_extra24", "animal_pose20", "ap10k17")
}

# (left source, right source) pairs exchanged when the file's "L" side is anatomically right.
SMAL_LR_SWAP: tuple[tuple[Source, Source], ...] = (
    (("j", 7), ("j", 11)), (("j", 8), ("j", 12)), (("j", 9), ("j", 13)), (("j", 10), ("j", 14)),
    (("j", 17), ("j", 21)), (("j", 18), ("j", 22)), (("j", 19), ("j", 23)),
    (("j", 20), ("j", 24)), (("j", 33), ("j", 34)), (("v", 150), ("v", 2124)),
    (("v", 3055), ("v", 1097)),
)  # fmt: skip


def build_regressor(
    mapping: dict[str, Source], layout: str, num_joints: int, num_vertices: int
) -> tuple[np.ndarray, np.ndarray]:
    """Turn a source map into ``(joint_weights (K,J), vertex_weights (K,V))``.

    Sources that reference a joint or vertex the model lacks (e.g. ear joints on the 33-joint
    SMAL) leave the keypoint undefined (zero rows).
    """
    lay = get_layout(layout)
    jw = np.zeros((lay.num_keypoints, num_joints))
    vw = np.zeros((lay.num_keypoints, num_vertices))
    for k, name in enumerate(lay.names):
        src = mapping.get(name)
        if src is None:
            continue
        kind, idx = src
        if kind == "j" and idx < num_joints:
            jw[k, idx] = 1.0
        elif kind == "v" and idx < num_vertices:
            vw[k, idx] = 1.0
        elif kind == "mj" and max(idx) < num_joints:
            jw[k, list(idx)] = 1.0 / len(idx)
    return jw, vw
