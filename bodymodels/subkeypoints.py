"""Sub-keypoints: morphologically matching keypoints shared by human and animal layouts.

DeMR (BMVC 2021, Sec. 3.3 and supplement) fits the body of one class to the matching keypoints
of the other — left wrist ↔ left front paw, hips ↔ tops of the rear legs, eyes ↔ eyes — in four
settings:

- ``0``: none;
- ``6``: eyes + bottom-of-limb (BL: wrists/ankles ↔ paws);
- ``10`` (the paper's default): eyes + top-of-limb (TL: shoulders/hips ↔ elbow/hip tops) + BL;
- ``15``: adds middle-of-limb (ML: elbows/knees ↔ front/rear knees) and the nose.

Correspondences are by semantic names, so any pair of layouts works; a pair missing in either
layout (e.g. MPII has no eyes) is dropped.
"""

from __future__ import annotations

from dataclasses import dataclass

from bodymodels.layouts import get_layout

__all__ = ["SUBKEYPOINT_SETTINGS", "SubkeypointPairs", "subkeypoint_names", "subkeypoint_pairs"]

_EYES = ("left_eye", "right_eye")
_SIDES = ("left", "right")
_LIMBS = ("front", "rear")


def _limb(level: str) -> tuple[str, ...]:
    return tuple(f"{s}_{limb}_{level}" for limb in _LIMBS for s in _SIDES)


SUBKEYPOINT_SETTINGS: dict[int, tuple[str, ...]] = {
    0: (),
    6: _EYES + _limb("bottom"),
    10: _EYES + _limb("top") + _limb("bottom"),
    15: _EYES + ("nose",) + _limb("top") + _limb("middle") + _limb("bottom"),
}

# semantic name -> keypoint name, per body class
_HUMAN = {
    "left_eye": "left_eye", "right_eye": "right_eye", "nose": "nose",
    "left_front_top": "left_shoulder", "right_front_top": "right_shoulder",
    "left_front_middle": "left_elbow", "right_front_middle": "right_elbow",
    "left_front_bottom": "left_wrist", "right_front_bottom": "right_wrist",
    "left_rear_top": "left_hip", "right_rear_top": "right_hip",
    "left_rear_middle": "left_knee", "right_rear_middle": "right_knee",
    "left_rear_bottom": "left_ankle", "right_rear_bottom": "right_ankle",
}  # fmt: skip
_QUADRUPED = {
    "left_eye": "left_eye",
    "right_eye": "right_eye",
    "nose": "nose",
    **{f"{s}_{limb}_top": f"{s}_{limb}_top" for s in _SIDES for limb in _LIMBS},
    **{f"{s}_{limb}_middle": f"{s}_{limb}_knee" for s in _SIDES for limb in _LIMBS},
    **{f"{s}_{limb}_bottom": f"{s}_{limb}_paw" for s in _SIDES for limb in _LIMBS},
}
_BY_CLASS = {"human": _HUMAN, "quadruped": _QUADRUPED}


@dataclass(frozen=True)
class SubkeypointPairs:
    """Matched indices between two layouts.

    Attributes:
        names: semantic sub-keypoint names, ``(N,)``.
        source_index: indices into the source layout (the annotation), ``(N,)``.
        target_index: indices into the target layout (the other class's model keypoints).
    """

    names: tuple[str, ...]
    source_index: tuple[int, ...]
    target_index: tuple[int, ...]

    def __len__(self) -> int:
        return len(self.names)


def subkeypoint_names(setting: int) -> tuple[str, ...]:
    """Semantic names used by ``setting`` (0, 6, 10 or 15)."""
    if setting not in SUBKEYPOINT_SETTINGS:
        raise ValueError(
            f"sub-keypoint setting must be one of {sorted(SUBKEYPOINT_SETTINGS)}, got {setting}"
        )
    return SUBKEYPOINT_SETTINGS[setting]


def subkeypoint_pairs(setting: int, source_layout: str, target_layout: str) -> SubkeypointPairs:
    """Sub-keypoint correspondences from ``source_layout`` to ``target_layout``.

    Args:
        setting: 0, 6, 10 or 15.
        source_layout: layout of the observed keypoints (e.g. ``"stanford_extra24"``).
        target_layout: layout regressed from the mimic body (e.g. ``"coco17"``), normally of
            the other body class.
    """
    src, tgt = get_layout(source_layout), get_layout(target_layout)
    smap, tmap = _BY_CLASS[src.body_class], _BY_CLASS[tgt.body_class]
    names, si, ti = [], [], []
    for sem in subkeypoint_names(setting):
        a, b = smap[sem], tmap[sem]
        if a in src.names and b in tgt.names:
            names.append(sem)
            si.append(src.index(a))
            ti.append(tgt.index(b))
    return SubkeypointPairs(tuple(names), tuple(si), tuple(ti))
