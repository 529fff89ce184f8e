"""Keypoint layouts as data: names, left/right flip pairs, skeleton edges.

Left/right convention (pinned by ``tests/test_layouts.py`` and the model tests): a keypoint
called "left" belongs to the *subject's* left side. In the body frame used by every DeMR body
model (Y up, facing +Z) the subject's left side is +X. So on a model in its rest pose every
"left" keypoint has a larger X than its "right" partner. Published SMAL maps disagree on this
(WLDO/SMALify's BADJA map swap the front legs); DeMR follows the anatomical meaning of the
annotation names, which is what StanfordExtra's annotators labelled.

Each layout's keypoint order is the order used by its public dataset, so an annotation's
keypoint ``k`` is this layout's ``names[k]``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

__all__ = ["KeypointLayout", "LAYOUTS", "get_layout", "layout_names"]


@dataclass(frozen=True)
class KeypointLayout:
    """A 2D keypoint convention of an annotation format.

    Attributes:
        name: registry key, e.g. ``"coco17"``.
        body_class: ``"human"`` or ``"quadruped"``: which body model it annotates.
        names: keypoint names in dataset order, ``(K,)``.
        skeleton: pairs of keypoint indices drawn as bones (0-based).
        aliases: other names under which datasets ship the same list (matched case-insensitively
            against a COCO category's ``keypoints`` field).
        description: where the convention comes from.
    """

    name: str
    body_class: str
    names: tuple[str, ...]
    skeleton: tuple[tuple[int, int], ...] = ()
    aliases: tuple[tuple[str, ...], ...] = ()
    description: str = ""
    flip_pairs: tuple[tuple[int, int], ...] = field(init=False)

    def __post_init__(self) -> None:
        if len(set(self.names)) != len(self.names):
            raise ValueError(f"layout {self.name}: duplicate keypoint names")
        object.__setattr__(self, "flip_pairs", _flip_pairs(self.names))

    @property
    def num_keypoints(self) -> int:
        """Number of keypoint slots ``K``."""
        return len(self.names)

    def index(self, name: str) -> int:
        """0-based index of keypoint ``name``; raises ``KeyError`` naming the valid names."""
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(
                f"layout {self.name!r} has no keypoint {name!r}; "
                f"its keypoints are {list(self.names)}"
            ) from None

    def flip_permutation(self) -> list[int]:
        """Permutation mapping each keypoint to its mirror partner (itself when unpaired)."""
        perm = list(range(self.num_keypoints))
        for a, b in self.flip_pairs:
            perm[a], perm[b] = b, a
        return perm


def _flip_pairs(names: tuple[str, ...]) -> tuple[tuple[int, int], ...]:
    """Pairs (left, right) found by swapping the side token of each name."""
    index = {n: i for i, n in enumerate(names)}
    pairs = []
    for i, n in enumerate(names):
        partner = _swap_side(n)
        if partner is not None and partner in index and _is_left(n):
            pairs.append((i, index[partner]))
    return tuple(pairs)


_SIDE_TOKENS = (("left_", "right_"), ("L_", "R_"), ("l_", "r_"), ("_left", "_right"))


def _is_left(name: str) -> bool:
    return any(name.startswith(lt) or name.endswith(lt) for lt, _ in _SIDE_TOKENS)


def _swap_side(name: str) -> str | None:
    for lt, rt in _SIDE_TOKENS:
        for a, b in ((lt, rt), (rt, lt)):
            if name.startswith(a) and a.endswith("_"):
                return b + name[len(a) :]
            if name.endswith(a) and a.startswith("_"):
                return name[: -len(a)] + b
    return None


def _edges(names: tuple[str, ...], pairs: list[tuple[str, str]]) -> tuple[tuple[int, int], ...]:
    idx = {n: i for i, n in enumerate(names)}
    return tuple((idx[a], idx[b]) for a, b in pairs)


# --------------------------------------------------------------------------------------------
# Human layouts
# --------------------------------------------------------------------------------------------
_COCO17 = (
    "nose", "left_eye", "right_eye", "left_ear", "right_ear",
    "left_shoulder", "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist",
    "left_hip", "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle",
)  # fmt: skip
_LIMBS = [
    ("left_shoulder", "left_elbow"), ("left_elbow", "left_wrist"),
    ("right_shoulder", "right_elbow"), ("right_elbow", "right_wrist"),
    ("left_hip", "left_knee"), ("left_knee", "left_ankle"),
    ("right_hip", "right_knee"), ("right_knee", "right_ankle"),
]  # fmt: skip

COCO17 = KeypointLayout(
    "coco17", "human", _COCO17,
    _edges(_COCO17, _LIMBS + [
        ("left_shoulder", "right_shoulder"), ("left_hip", "right_hip"),
        ("left_shoulder", "left_hip"), ("right_shoulder", "right_hip"),
        ("nose", "left_eye"), ("nose", "right_eye"), ("left_eye", "left_ear"),
        ("right_eye", "right_ear"),
    ]),
    description="COCO person keypoints (17), dataset order.",
)  # fmt: skip

_MPII16 = (
    "right_ankle", "right_knee", "right_hip", "left_hip", "left_knee", "left_ankle",
    "pelvis", "thorax", "upper_neck", "head_top",
    "right_wrist", "right_elbow", "right_shoulder", "left_shoulder", "left_elbow", "left_wrist",
)  # fmt: skip
MPII16 = KeypointLayout(
    "mpii16", "human", _MPII16,
    _edges(_MPII16, _LIMBS + [
        ("pelvis", "thorax"), ("thorax", "upper_neck"), ("upper_neck", "head_top"),
        ("left_hip", "pelvis"), ("right_hip", "pelvis"),
        ("left_shoulder", "thorax"), ("right_shoulder", "thorax"),
    ]),
    description="MPII Human Pose (16), dataset order (mmpose's COCO-style export).",
)  # fmt: skip

_LSP14 = (
    "right_ankle", "right_knee", "right_hip", "left_hip", "left_knee", "left_ankle",
    "right_wrist", "right_elbow", "right_shoulder", "left_shoulder", "left_elbow", "left_wrist",
    "neck", "head_top",
)  # fmt: skip
LSP14 = KeypointLayout(
    "lsp14", "human", _LSP14,
    _edges(_LSP14, _LIMBS + [
        ("neck", "head_top"), ("left_shoulder", "neck"), ("right_shoulder", "neck"),
        ("left_hip", "right_hip"), ("left_shoulder", "left_hip"), ("right_shoulder", "right_hip"),
    ]),
    description="Leeds Sports Pose (14), dataset order.",
)  # fmt: skip

_H36M17 = (
    "pelvis", "right_hip", "right_knee", "right_ankle", "left_hip", "left_knee", "left_ankle",
    "spine", "thorax", "neck_base", "head",
    "left_shoulder", "left_elbow", "left_wrist", "right_shoulder", "right_elbow", "right_wrist",
)  # fmt: skip
H36M17 = KeypointLayout(
    "h36m17", "human", _H36M17,
    _edges(_H36M17, _LIMBS + [
        ("pelvis", "spine"), ("spine", "thorax"), ("thorax", "neck_base"), ("neck_base", "head"),
        ("pelvis", "left_hip"), ("pelvis", "right_hip"),
        ("thorax", "left_shoulder"), ("thorax", "right_shoulder"),
    ]),
    aliases=(("root", "right_hip", "right_knee", "right_foot", "left_hip", "left_knee",
              "left_foot", "spine", "thorax", "neck_base", "head", "left_shoulder",
              "left_elbow", "left_wrist", "right_shoulder", "right_elbow", "right_wrist"),),
    description="Human3.6M 17-joint skeleton (as exported by mmpose/COCO-style tools).",
)  # fmt: skip

_BODY25 = (
    "nose", "neck", "right_shoulder", "right_elbow", "right_wrist",
    "left_shoulder", "left_elbow", "left_wrist", "mid_hip",
    "right_hip", "right_knee", "right_ankle", "left_hip", "left_knee", "left_ankle",
    "right_eye", "left_eye", "right_ear", "left_ear",
    "left_big_toe", "left_small_toe", "left_heel", "right_big_toe", "right_small_toe", "right_heel",
)  # fmt: skip
BODY25 = KeypointLayout(
    "body25", "human", _BODY25,
    _edges(_BODY25, _LIMBS + [
        ("nose", "neck"), ("neck", "mid_hip"), ("neck", "left_shoulder"),
        ("neck", "right_shoulder"), ("mid_hip", "left_hip"), ("mid_hip", "right_hip"),
        ("nose", "left_eye"), ("nose", "right_eye"), ("left_eye", "left_ear"),
        ("right_eye", "right_ear"), ("left_ankle", "left_heel"), ("left_ankle", "left_big_toe"),
        ("left_big_toe", "left_small_toe"), ("right_ankle", "right_heel"),
        ("right_ankle", "right_big_toe"), ("right_big_toe", "right_small_toe"),
    ]),
    description="OpenPose BODY_25, OpenPose output order.",
)  # fmt: skip

# --------------------------------------------------------------------------------------------
# Quadruped layouts
# --------------------------------------------------------------------------------------------
_LEGS_A = [
    ("left_front_paw", "left_front_knee"), ("left_front_knee", "left_front_top"),
    ("left_rear_paw", "left_rear_knee"), ("left_rear_knee", "left_rear_top"),
    ("right_front_paw", "right_front_knee"), ("right_front_knee", "right_front_top"),
    ("right_rear_paw", "right_rear_knee"), ("right_rear_knee", "right_rear_top"),
]  # fmt: skip

_SE24 = (
    "left_front_paw", "left_front_knee", "left_front_top",
    "left_rear_paw", "left_rear_knee", "left_rear_top",
    "right_front_paw", "right_front_knee", "right_front_top",
    "right_rear_paw", "right_rear_knee", "right_rear_top",
    "tail_start", "tail_end", "left_ear_base", "right_ear_base", "nose", "chin",
    "left_ear_tip", "right_ear_tip", "left_eye", "right_eye", "withers", "throat",
)  # fmt: skip
STANFORD_EXTRA24 = KeypointLayout(
    "stanford_extra24", "quadruped", _SE24,
    _edges(_SE24, _LEGS_A + [
        ("tail_start", "tail_end"), ("left_ear_base", "left_ear_tip"),
        ("right_ear_base", "right_ear_tip"), ("nose", "chin"), ("left_eye", "nose"),
        ("right_eye", "nose"), ("withers", "tail_start"), ("throat", "withers"),
        ("left_front_top", "withers"), ("right_front_top", "withers"),
        ("left_rear_top", "tail_start"), ("right_rear_top", "tail_start"),
    ]),
    description=(
        "StanfordExtra (24 slots: 20 labelled in StanfordExtra, 20-23 eyes/withers/throat are "
        "Animal-Pose-only and unlabelled in StanfordExtra files); see keypoint_definitions.csv."
    ),
)  # fmt: skip

_AP20 = (
    "left_eye", "right_eye", "left_ear_base", "right_ear_base", "nose", "throat", "tail_start",
    "withers", "left_front_top", "right_front_top", "left_rear_top", "right_rear_top",
    "left_front_knee", "right_front_knee", "left_rear_knee", "right_rear_knee",
    "left_front_paw", "right_front_paw", "left_rear_paw", "right_rear_paw",
)  # fmt: skip
ANIMAL_POSE20 = KeypointLayout(
    "animal_pose20", "quadruped", _AP20,
    _edges(_AP20, _LEGS_A + [
        ("left_eye", "right_eye"), ("left_eye", "left_ear_base"), ("right_eye", "right_ear_base"),
        ("left_eye", "nose"), ("right_eye", "nose"), ("nose", "throat"), ("throat", "withers"),
        ("tail_start", "withers"), ("throat", "left_front_top"), ("throat", "right_front_top"),
        ("tail_start", "left_rear_top"), ("tail_start", "right_rear_top"),
    ]),
    aliases=(("L_Eye", "R_Eye", "L_EarBase", "R_EarBase", "Nose", "Throat", "TailBase",
              "Withers", "L_F_Elbow", "R_F_Elbow", "L_B_Elbow", "R_B_Elbow", "L_F_Knee",
              "R_F_Knee", "L_B_Knee", "R_B_Knee", "L_F_Paw", "R_F_Paw", "L_B_Paw", "R_B_Paw"),),
    description="Animal Pose dataset (20), COCO-format order as shipped by mmpose.",
)  # fmt: skip

_AP10K17 = (
    "left_eye", "right_eye", "nose", "neck", "tail_start",
    "left_front_top", "left_front_knee", "left_front_paw",
    "right_front_top", "right_front_knee", "right_front_paw",
    "left_rear_top", "left_rear_knee", "left_rear_paw",
    "right_rear_top", "right_rear_knee", "right_rear_paw",
)  # fmt: skip
AP10K17 = KeypointLayout(
    "ap10k17", "quadruped", _AP10K17,
    _edges(_AP10K17, _LEGS_A + [
        ("left_eye", "right_eye"), ("left_eye", "nose"), ("right_eye", "nose"), ("nose", "neck"),
        ("neck", "tail_start"), ("neck", "left_front_top"), ("neck", "right_front_top"),
        ("tail_start", "left_rear_top"), ("tail_start", "right_rear_top"),
    ]),
    aliases=(("L_Eye", "R_Eye", "Nose", "Neck", "Root of tail", "L_Shoulder", "L_Elbow",
              "L_F_Paw", "R_Shoulder", "R_Elbow", "R_F_Paw", "L_Hip", "L_Knee", "L_B_Paw",
              "R_Hip", "R_Knee", "R_B_Paw"),
             ("left_eye", "right_eye", "nose", "neck", "root_of_tail", "left_shoulder",
              "left_elbow", "left_front_paw", "right_shoulder", "right_elbow", "right_front_paw",
              "left_hip", "left_knee", "left_back_paw", "right_hip", "right_knee",
              "right_back_paw")),
    description="AP-10K (17), dataset order.",
)  # fmt: skip

LAYOUTS: dict[str, KeypointLayout] = {
    lay.name: lay
    for lay in (COCO17, MPII16, LSP14, H36M17, BODY25, STANFORD_EXTRA24, ANIMAL_POSE20, AP10K17)
}


def layout_names(body_class: str | None = None) -> list[str]:
    """Registered layout names, optionally only those of ``body_class``."""
    return [n for n, lay in LAYOUTS.items() if body_class in (None, lay.body_class)]


def get_layout(name: str) -> KeypointLayout:
    """The layout registered as ``name``; ``KeyError`` listing the known names otherwise."""
    try:
        return LAYOUTS[name]
    except KeyError:
        raise KeyError(
            f"unknown keypoint layout {name!r}; known layouts: {sorted(LAYOUTS)}"
        ) from None
