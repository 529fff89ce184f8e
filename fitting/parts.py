"""Alternative poses of weakly observed parts (tail, ears), tried against the silhouette.

A tail that hangs behind a leg in the keypoint-only fit is hidden inside the leg's outline, so
the silhouette term has no gradient to lift it into the tail region of the mask; ears behave
the same against the head. Before the silhouette stage the fitter therefore scores a few
discrete alternatives of such parts (raised, tucked, swung sideways, drooping…) by the full
objective, silhouette included, and keeps the best (``FitConfig.part_hypotheses``).

Moves are defined in the DeMR body frame (+X subject's left, +Y up, +Z towards the head) and
converted into each model's native joint frames, so they mean the same on the built-in
quadruped and on official SMAL files (whose rest frame differs). A move pre-multiplies the
local rotation of each joint of a chain by a rotation expressed in that joint's parent frame;
a tail's rotation is spread over its first joints to stay inside the joint limits.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from bodymodels.model import BodyModel
from bodymodels.rotations import axis_angle_to_matrix

__all__ = ["EAR_MOVES_DEG", "TAIL_MOVES_DEG", "PartMoves", "part_moves"]

#: Tail moves: (axis in the body frame, total angle in degrees). Pitch about the lateral axis
#: raises (+) or tucks (-) the tail, yaw about the vertical swings it sideways.
TAIL_MOVES_DEG: tuple[tuple[tuple[float, float, float], float], ...] = (
    ((1.0, 0.0, 0.0), 50.0),
    ((1.0, 0.0, 0.0), 100.0),
    ((1.0, 0.0, 0.0), 150.0),
    ((1.0, 0.0, 0.0), -50.0),
    ((0.0, 1.0, 0.0), 70.0),
    ((0.0, 1.0, 0.0), -70.0),
)
#: Number of chain joints (from the base) a tail move is spread over.
TAIL_SPREAD = 3
#: Ear moves, both ears together: (axis in the body frame for the left ear, degrees); the right
#: ear gets the mirrored rotation. Roll about the forward axis droops the ears (floppy ears hang
#: beside the cheeks); pitch turns them forwards or backwards.
EAR_MOVES_DEG: tuple[tuple[tuple[float, float, float], float], ...] = (
    ((0.0, 0.0, 1.0), -35.0),
    ((0.0, 0.0, 1.0), -70.0),
    ((1.0, 0.0, 0.0), 35.0),
    ((1.0, 0.0, 0.0), -35.0),
)


@dataclass
class PartMoves:
    """Discrete alternatives for one part.

    Attributes:
        name: ``"tail"`` or ``"ears"``.
        joints: (n,) joint indices the moves act on.
        rotations: (M,n,3,3) rotation pre-multiplying each joint's local rotation, in the
            model's native frame (parent frame of the joint), for each of ``M`` moves.
    """

    name: str
    joints: torch.Tensor
    rotations: torch.Tensor

    def apply(self, rotmats: torch.Tensor, move: torch.Tensor) -> torch.Tensor:
        """Apply move ``move[b]`` to problem ``b`` (-1 = unchanged).

        Args:
            rotmats: (B,J,3,3) local rotations of all joints including the root (joint 0).
            move: (B,) long, index into the moves or -1.

        Returns:
            (B,J,3,3) the rotations after the moves (a new tensor).
        """
        out = rotmats.clone()
        has = move >= 0
        if has.any():
            r = self.rotations.to(rotmats)[move[has]]  # (b',n,3,3)
            sel = out[has]
            sel[:, self.joints] = r @ sel[:, self.joints]
            out[has] = sel
        return out


def _native(model: BodyModel, r_body: torch.Tensor) -> torch.Tensor:
    """Body-frame rotations (...,3,3) -> the model's native joint frame."""
    f = model.frame_rotation.to(r_body)
    return f.T @ r_body @ f


def _tail_chain(names: list[str]) -> list[int]:
    """Joints ``Tail1``, ``Tail2``… in chain order."""
    found = []
    for i, n in enumerate(names):
        low = n.lower()
        if low.startswith("tail") and low[4:].isdigit():
            found.append((int(low[4:]), i))
    return [i for _, i in sorted(found)]


def part_moves(model: BodyModel) -> list[PartMoves]:
    """The tail and ear alternatives this model supports (none for a body without them).

    A tail is the joints named ``Tail1``, ``Tail2``… (SMAL/SMALST naming, also used by the
    built-in quadruped); ears are ``LEar``/``REar``.
    """
    names = list(model.joint_names)
    dt = model.v_template.dtype
    out: list[PartMoves] = []
    tail = _tail_chain(names)[:TAIL_SPREAD]
    if tail:
        rots = []
        for axis, deg in TAIL_MOVES_DEG:
            aa = torch.tensor(axis, dtype=torch.float64) * math.radians(deg) / len(tail)
            rots.append(_native(model, axis_angle_to_matrix(aa)).expand(len(tail), 3, 3))
        out.append(PartMoves("tail", torch.tensor(tail), torch.stack(rots).to(dt)))
    lower = [n.lower() for n in names]
    if "lear" in lower and "rear" in lower:
        ears = [lower.index("lear"), lower.index("rear")]
        rots = []
        for axis, deg in EAR_MOVES_DEG:
            left = torch.tensor(axis, dtype=torch.float64) * math.radians(deg)
            right = left * torch.tensor([1.0, -1.0, -1.0], dtype=torch.float64)  # x -> -x
            rots.append(_native(model, axis_angle_to_matrix(torch.stack([left, right]))))
        out.append(PartMoves("ears", torch.tensor(ears), torch.stack(rots).to(dt)))
    return out
