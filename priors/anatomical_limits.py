"""Anatomical joint limits of the SMAL-35 tree: ranges on joint-coordinate Euler angles.

The ranges and their sources are in :mod:`priors.anatomy`. Each joint's local rotation ``R``
(in the model's own frame: DeMR's body frame for the built-in quadruped, SMAL's native frame
for official files) is read in that joint's coordinate system ``F`` (columns: lateral axis,
axis 2, the distal segment's long axis), right-side joints mirrored onto the left:
``(a, b, c) = euler_xyz(F^T R F)`` (:func:`bodymodels.rotations.matrix_to_euler_xyz`). The
penalty is the squared hinge on those angles,

    E(pose) = sum_j sum_k [max(0, t_jk - upper_jk)^2 + max(0, lower_jk - t_jk)^2]   (rad^2),

zero inside the ranges, C^1, quadratic outside.

Why Euler angles in a joint frame and not boxes on axis-angle components (SMALST's
convention, :class:`priors.joint_limits.JointLimitPrior`): for a hinge flexed far, the
axis-angle components mix flexion with abduction — a 120 deg flexion followed by a 5 deg
abduction has axis-angle components (119, 0, 12) deg, so a 5 deg abduction box would reject it
— and the swing vector of a swing-twist split has the same distortion (factor
``angle / sin(angle)``). With the flexion axis first and the twist about the distal bone last
(the joint coordinate system of clinical gait analysis), the angles are exactly (120, 5, 0):
the flexion range and a few degrees of abduction are limits on what a goniometer measures.
The decomposition is singular only at ``|b| = 90 deg``, far outside every range here.

The fitter charges the penalty every iteration from the rotation matrices it has
(:meth:`AnatomicalJointLimits.energy_from_matrices`), with the gradient in closed form
(``_MatrixLimitEnergy``); :meth:`AnatomicalJointLimits.reference_energy_from_matrices` is the
same energy by autograd, which the tests hold it to.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

from bodymodels.rotations import (
    _EULER_EDGE,
    axis_angle_to_euler_xyz,
    euler_xyz_to_matrix,
    matrix_to_axis_angle,
    matrix_to_euler_xyz,
)
from priors.anatomy import (
    FIXED_RANGES,
    LABRADOR_GONIOMETRY,
    LIMB_JOINTS,
    POSTURE_FLEXION_FROM_REST,
    RIGHT_OF,
    SPINE_INTERVERTEBRAL_JOINTS,
    SPINE_JOINTS,
    SPINE_LATERAL_PER_JOINT_DEG,
    SPINE_NECK_END,
    SPINE_TORSION_PER_JOINT_DEG,
)
from priors.closed_form import first_order_only
from priors.pose import pose_to_axis_angle

__all__ = [
    "AnatomicalJointLimits",
    "anatomical_limits_for_model",
    "joint_frames",
    "rest_joint_angles",
    "spine_ranges",
]

_LEFT_OF = {v: k for k, v in RIGHT_OF.items()}
_ANGLE_NAMES = ("sagittal", "abduction/lateral", "twist")


class AnatomicalJointLimits(nn.Module):
    """Squared-hinge penalty on joint-coordinate Euler angles outside anatomical ranges.

    Args:
        frames: (J,3,3) per joint the joint coordinate system in the model's frame (columns
            ``e1, e2, e3``; a mirrored joint's frame is reflected, determinant -1).
        lower: (J,3) lower bounds of ``(a, b, c)``, radians, relative to the rest pose.
        upper: (J,3) upper bounds.
        active: (J,3) bool, which bounds apply.
        joint_names: (J,) the model's joint names.
        model_kind: ``"smal"`` (informational).
        rest_angles: anatomical rest joint angles of the model, degrees (informational).
        dtype: buffer dtype.
    """

    def __init__(
        self,
        frames: np.ndarray,
        lower: np.ndarray,
        upper: np.ndarray,
        active: np.ndarray,
        joint_names: Sequence[str] = (),
        model_kind: str = "smal",
        rest_angles: dict[str, float] | None = None,
        dtype: torch.dtype = torch.float32,
    ) -> None:
        super().__init__()
        frames, lower, upper = (np.asarray(x, np.float64) for x in (frames, lower, upper))
        active = np.asarray(active, bool)
        j = frames.shape[0]
        if frames.shape != (j, 3, 3) or lower.shape != (j, 3) or upper.shape != (j, 3):
            raise ValueError(
                f"frames (J,3,3), lower/upper (J,3) expected, got {frames.shape}, "
                f"{lower.shape}, {upper.shape}"
            )
        if active.shape != lower.shape or np.any(active & (lower > upper)):
            raise ValueError("active must be (J,3) and every active lower bound <= its upper")
        orth = np.einsum("jab,jac->jbc", frames, frames)
        if not np.allclose(orth, np.eye(3), atol=1e-6):
            raise ValueError("every joint frame must be orthonormal")
        self.joint_names = list(joint_names)
        self.model_kind = model_kind
        self.rest_angles = dict(rest_angles or {})
        self.register_buffer("frames", torch.as_tensor(frames, dtype=dtype))
        det = np.linalg.det(frames)[:, None, None]
        to_joint = det * frames.transpose(0, 2, 1)
        self.register_buffer("to_joint", torch.as_tensor(to_joint, dtype=dtype), persistent=False)
        self.register_buffer("lower", torch.as_tensor(np.where(active, lower, 0.0), dtype=dtype))
        self.register_buffer("upper", torch.as_tensor(np.where(active, upper, 0.0), dtype=dtype))
        self.register_buffer("active", torch.as_tensor(active))

    @property
    def num_joints(self) -> int:
        """``J``."""
        return int(self.lower.shape[0])

    def angles(self, pose: torch.Tensor) -> torch.Tensor:
        """(B,J,3) | (B,3J) | (B,J,3,3) local pose, model frame -> (B,J,3) joint-coordinate
        angles ``(a, b, c)``, radians, relative to rest (mirrored for right-side joints)."""
        aa = pose_to_axis_angle(pose)
        if aa.shape[1] != self.num_joints:
            raise ValueError(f"pose has {aa.shape[1]} joints, the limits cover {self.num_joints}")
        # F^T R(w) F = R(det(F) F^T w): the rotation vector seen in each joint's frame
        w = (self.to_joint @ aa.to(self.lower.dtype)[..., None])[..., 0]
        return axis_angle_to_euler_xyz(w)

    def angles_from_matrices(self, rotations: torch.Tensor) -> torch.Tensor:
        """:meth:`angles` of (B,J,3,3) local rotation matrices (model frame), read from
        ``F^T R F`` (the rotation seen in each joint's frame ``F``; for a mirrored, improper
        ``F`` this is the mirrored rotation): no Rodrigues of its own, so a fitter that has
        the matrices already pays a few products and three trigonometric calls."""
        if rotations.shape[1] != self.num_joints:
            raise ValueError(
                f"pose has {rotations.shape[1]} joints, the limits cover {self.num_joints}"
            )
        f = self.frames.to(rotations.dtype)
        return matrix_to_euler_xyz(f.transpose(-1, -2) @ rotations @ f)

    def violations(self, pose: torch.Tensor) -> torch.Tensor:
        """(B,J,3) signed amount beyond the range (radians; 0 inside, + above, - below)."""
        return self._beyond(self.angles(pose))

    def _beyond(self, t: torch.Tensor) -> torch.Tensor:
        """:meth:`violations` of anatomical angles ``t`` (B,J,3) radians."""
        over = torch.relu(t - self.upper) - torch.relu(self.lower - t)
        return torch.where(self.active, over, torch.zeros_like(over))

    def forward(self, pose: torch.Tensor) -> torch.Tensor:
        """(B,...) pose -> (B,) sum of squared range violations (radians^2)."""
        return (self.violations(pose) ** 2).sum((-1, -2))

    def energy_from_matrices(self, rotations: torch.Tensor) -> torch.Tensor:
        """:meth:`forward` of (B,J,3,3) local rotation matrices (the same value), with its
        gradient in closed form (:class:`_MatrixLimitEnergy`; the fitter calls this every
        iteration)."""
        if rotations.shape[1] != self.num_joints:
            raise ValueError(
                f"pose has {rotations.shape[1]} joints, the limits cover {self.num_joints}"
            )
        return _MatrixLimitEnergy.apply(rotations, self)

    def reference_energy_from_matrices(self, rotations: torch.Tensor) -> torch.Tensor:
        """:meth:`energy_from_matrices` by autograd through :meth:`angles_from_matrices`
        (slower): the reference the tests hold it to."""
        v = self._beyond(self.angles_from_matrices(rotations))
        return (v**2).sum((-1, -2))

    def clamp(
        self,
        pose: torch.Tensor,
        lower: torch.Tensor | None = None,
        upper: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """(B,J,3) axis-angle pose with every limited angle clamped into its range, or into
        ``lower``/``upper`` ((J,3) or (B,J,3) joint-coordinate angles, radians) where given
        (exact: the clamped angles are composed back in each joint's frame)."""
        t = self.angles(pose)
        lo = self.lower if lower is None else lower.to(t.dtype)
        hi = self.upper if upper is None else upper.to(t.dtype)
        t = torch.where(self.active, torch.maximum(torch.minimum(t, hi), lo), t)
        f = self.frames
        return matrix_to_axis_angle(f @ euler_xyz_to_matrix(t) @ f.transpose(-1, -2))

    def report(self, pose: torch.Tensor, tol: float = 1e-6) -> list[str]:
        """Human-readable list of violated limits of the first pose in the batch (degrees)."""
        v = self.violations(pose[:1]).detach()[0].cpu().numpy()
        t = self.angles(pose[:1]).detach()[0].cpu().numpy()
        lo, hi = self.lower.cpu().numpy(), self.upper.cpu().numpy()
        out = []
        for j, k in np.argwhere(np.abs(v) > tol):
            name = self.joint_names[j] if self.joint_names else str(j)
            out.append(
                f"{name} {_ANGLE_NAMES[k]}: {math.degrees(t[j, k]):+.1f} deg outside "
                f"[{math.degrees(lo[j, k]):+.1f}, {math.degrees(hi[j, k]):+.1f}]"
            )
        return out


class _MatrixLimitEnergy(torch.autograd.Function):
    """:meth:`AnatomicalJointLimits.energy_from_matrices` and its gradient with respect to the
    rotations, computed together without an autograd graph.

    With ``M = F^T R F`` per joint, ``a = atan2(-M12, M22)``, ``b = asin(M02)`` (``M02``
    clamped as :func:`~bodymodels.rotations.matrix_to_euler_xyz` clamps it),
    ``c = atan2(-M01, M00)`` and ``E = sum v^2`` of the violations ``v`` (each ``t - bound``
    where beyond it): ``dE/dt = 2 v``; ``da/dM12 = -M22 / r_a``, ``da/dM22 = M12 / r_a``
    (``r_a = M12^2 + M22^2``), ``db/dM02 = 1 / sqrt(1 - M02^2)`` inside the clamp,
    ``dc/dM01 = -M00 / r_c``, ``dc/dM00 = M01 / r_c``; and ``dE/dR = F (dE/dM) F^T``.
    """

    @staticmethod
    def forward(ctx, rotations, limits):  # noqa: D102
        f = limits.frames.to(rotations.dtype)
        m = f.transpose(-1, -2) @ rotations @ f  # (B,J,3,3)
        m00, m01, m02 = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
        m12, m22 = m[..., 1, 2], m[..., 2, 2]
        inside = m02.abs() <= _EULER_EDGE
        s = m02.clamp(-_EULER_EDGE, _EULER_EDGE)
        t = torch.stack([torch.atan2(-m12, m22), torch.asin(s), torch.atan2(-m01, m00)], -1)
        v = limits._beyond(t)  # (B,J,3)
        g = 2.0 * v
        ra = m12 * m12 + m22 * m22
        rc = m01 * m01 + m00 * m00
        gb = torch.where(inside, g[..., 1] / torch.sqrt(1.0 - s * s), torch.zeros_like(s))
        zero = torch.zeros_like(m00)
        # v (and so dm) takes the bounds' dtype where it differs, as in the autograd reference;
        # the gradient goes back in the rotations' dtype
        dm = torch.stack(
            [
                g[..., 2] * m01 / rc, -g[..., 2] * m00 / rc, gb,
                zero, zero, -g[..., 0] * m22 / ra,
                zero, zero, g[..., 0] * m12 / ra,
            ],
            dim=-1,
        ).view(m.shape).to(m.dtype)  # fmt: skip
        ctx.save_for_backward(f @ dm @ f.transpose(-1, -2))
        return (v * v).sum((-1, -2))

    @staticmethod
    def backward(ctx, grad):  # noqa: D102
        first_order_only(
            "AnatomicalJointLimits.energy_from_matrices",
            "AnatomicalJointLimits.reference_energy_from_matrices",
        )
        (g,) = ctx.saved_tensors
        return grad[:, None, None, None] * g, None


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v)
    if n < 1e-9:
        raise ValueError("degenerate skeleton: a bone of zero length")
    return v / n


def _segment(names: list[str], parents: list[int], joints: np.ndarray, j: int) -> np.ndarray:
    """(3,) rest direction of joint ``j``'s distal segment: to its child (the spine's next
    joint, else the only child), else (several children, or a leaf) its parent bone."""
    name = names[j]
    chain = [*SPINE_JOINTS, SPINE_NECK_END]
    if name in chain[:-1] and chain[chain.index(name) + 1] in names:
        return joints[names.index(chain[chain.index(name) + 1])] - joints[j]
    kids = [i for i, p in enumerate(parents) if p == j]
    if len(kids) == 1:
        return joints[kids[0]] - joints[j]
    return joints[j] - joints[parents[j]]


def joint_frames(
    names: Sequence[str], parents: Sequence[int], joints: np.ndarray, lateral: np.ndarray
) -> np.ndarray:
    """(J,3,3) joint coordinate systems (columns ``e1, e2, e3``) in the model's frame.

    Args:
        names: (J,) joint names.
        parents: (J,) parent indices (root -1).
        joints: (J,3) rest joint positions, metres, model frame.
        lateral: (3,) the animal's left axis in the model frame.
    """
    names, parents = list(names), [int(p) for p in parents]
    e1 = _unit(np.asarray(lateral, np.float64))
    mirror = np.eye(3) - 2 * np.outer(e1, e1)
    out = np.tile(np.eye(3), (len(names), 1, 1))
    for j in range(1, len(names)):
        right = names[j] in _LEFT_OF
        d = _segment(names, parents, joints, j)
        if right:
            d = mirror @ d
        e3 = _unit(d - (d @ e1) * e1)
        f = np.stack([e1, np.cross(e3, e1), e3], axis=1)
        out[j] = mirror @ f if right else f
    return out


def rest_joint_angles(
    names: Sequence[str], joints: np.ndarray, lateral: np.ndarray
) -> dict[str, float]:
    """Rest joint angles (degrees, goniometric: 180 = straight, flexion closes) of the limb
    joints of :data:`priors.anatomy.LIMB_JOINTS` (both sides; each side's own skeleton),
    measured in the sagittal plane between the proximal and distal segments."""
    names = list(names)
    e1 = _unit(np.asarray(lateral, np.float64))
    out = {}
    for left, spec in LIMB_JOINTS.items():
        for name in (left, RIGHT_OF[left]):
            if name not in names:
                continue
            j = names.index(name)
            child = LIMB_JOINTS_CHILD[left]
            prox = spec.proximal if name == left else RIGHT_OF.get(spec.proximal, spec.proximal)
            cname = child if name == left else RIGHT_OF[child]
            if prox not in names or cname not in names:
                continue
            d = joints[names.index(cname)] - joints[j]
            p = joints[names.index(prox)] - joints[j]
            d, p = d - (d @ e1) * e1, p - (p @ e1) * e1
            ang = math.atan2(spec.flexion_sign * e1 @ np.cross(d, p), d @ p)
            out[name] = math.degrees(ang) % 360.0
    return out


#: The child joint ending each limb joint's distal segment (left side).
LIMB_JOINTS_CHILD = {
    "LLeg1": "LLeg2",
    "LLeg2": "LLeg3",
    "LLeg3": "LFoot",
    "LLegBack1": "LLegBack2",
    "LLegBack2": "LLegBack3",
    "LLegBack3": "LFootBack",
}


def spine_ranges(names: Sequence[str], joints: np.ndarray) -> dict[str, tuple[float, float]]:
    """Per spine joint (lateral, torsion) half-ranges, degrees: the thoracolumbar
    intervertebral joints shared out in proportion to the rest segment lengths, times the
    per-joint motion of :mod:`priors.anatomy`."""
    names = list(names)
    chain = [n for n in (*SPINE_JOINTS, SPINE_NECK_END) if n in names]
    if len(chain) < 2:
        return {}
    pts = joints[[names.index(n) for n in chain]]
    lengths = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    share = SPINE_INTERVERTEBRAL_JOINTS * lengths / lengths.sum()
    return {
        n: (SPINE_LATERAL_PER_JOINT_DEG * s, SPINE_TORSION_PER_JOINT_DEG * s)
        for n, s in zip(chain[:-1], share, strict=True)
    }


def _rest_joints(model) -> np.ndarray:
    jt = getattr(model, "j_template", None)
    if jt is not None:
        return jt.detach().cpu().numpy().astype(np.float64)
    data = getattr(model, "data", model)
    jreg, v = getattr(data, "j_regressor", None), getattr(data, "v_template", None)
    if jreg is None or v is None:
        raise ValueError(
            f"model {getattr(model, 'name', model)!r} has no rest skeleton (j_regressor, "
            "v_template): anatomical limits are measured from it"
        )
    jreg = jreg.toarray() if hasattr(jreg, "toarray") else np.asarray(jreg)
    return jreg @ np.asarray(v, np.float64)


def anatomical_limits_for_model(
    model, native_to_body: np.ndarray, dtype: torch.dtype = torch.float32
) -> AnatomicalJointLimits:
    """Anatomical limits for a SMAL-tree model (``BodyModel`` or ``BodyModelData``).

    Args:
        model: the model (joint names, parents and rest skeleton of its mean shape are used).
        native_to_body: (3,3) rotation from the model's local-rotation frame to DeMR's body
            frame (:func:`priors.joint_limits.model_frame_rotation`).
        dtype: buffer dtype.
    """
    joints = _rest_joints(model)
    names = list(model.joint_names)
    parents = [int(p) for p in model.parents]
    lateral = np.asarray(native_to_body, np.float64).T @ np.array([1.0, 0.0, 0.0])
    frames = joint_frames(names, parents, joints, lateral)
    rest = rest_joint_angles(names, joints, lateral)
    spine = spine_ranges(names, joints)
    nj = len(names)
    lower, upper = np.zeros((nj, 3)), np.zeros((nj, 3))
    active = np.zeros((nj, 3), bool)
    for j, name in enumerate(names):
        left = _LEFT_OF.get(name, name)
        if left in LIMB_JOINTS and name in rest:
            spec = LIMB_JOINTS[left]
            flex, ext = LABRADOR_GONIOMETRY[spec.anatomy]
            f_lo, f_hi = rest[name] - ext, rest[name] - flex
            f_hi = max(f_hi, POSTURE_FLEXION_FROM_REST.get(spec.anatomy, f_hi))
            a = (f_lo, f_hi) if spec.flexion_sign > 0 else (-f_hi, -f_lo)
            rng = (a, spec.abduction, spec.twist)
        elif left in FIXED_RANGES and j > 0:
            r = FIXED_RANGES[left]
            rng = (r.a, r.b, r.c)
            if name in spine:
                lat, tor = spine[name]
                rng = (r.a, (-lat, lat), (-tor, tor))
        else:
            continue
        deg = np.radians(np.asarray(rng, np.float64))
        lower[j], upper[j], active[j] = deg[:, 0], deg[:, 1], True
    if not active.any():
        raise ValueError(f"none of the joint names {names[:5]}... has an anatomical range")
    return AnatomicalJointLimits(frames, lower, upper, active, names, "smal", rest, dtype)
