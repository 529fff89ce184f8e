"""Rotation conversions: the one rotations module of DeMR, with pinned conventions.

Conventions (pinned by ``tests/test_rotations.py``):
- A rotation matrix ``R`` acts on column vectors: ``x' = R @ x``.
- Axis-angle ``r`` (…,3): unit axis ``r/|r|`` times angle ``|r|`` in radians, right-handed
  (counter-clockwise looking down the axis toward the origin), as in SMPL/SMAL pose vectors.
- 6D (…,6): the first two *columns* of ``R`` concatenated, ``[R[:,0], R[:,1]]`` (Zhou et al.
  2019); decoding uses Gram–Schmidt, so any 6D vector with independent halves is valid.
- Quaternions (…,4) are ``(w, x, y, z)``, scalar first, unit norm.
- Euler angles (…,3) with an axis string such as ``"ZXY"`` are *intrinsic* rotations applied
  in the order listed, ``R = R_Z(a0) @ R_X(a1) @ R_Y(a2)`` (the BVH convention for channels
  ``Zrotation Xrotation Yrotation``), radians; ``*_euler_xyz`` are the ``"XYZ"`` case,
  ``R = Rx(a) @ Ry(b) @ Rz(c)``, read back with ``b`` in ``[-π/2, π/2]``.
- Swing-twist about a unit axis ``u``: ``R = S @ T`` with ``T`` a rotation about ``u`` (the
  twist) and ``S`` a rotation about an axis perpendicular to ``u`` (the swing).

All functions are batched over leading dimensions, differentiable, and keep dtype/device.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from bodymodels.closed_form import closed_form_applies

__all__ = [
    "canonical_axis_angle",
    "axis_angle_to_matrix",
    "reference_axis_angle_to_matrix",
    "matrix_to_axis_angle",
    "rot6d_to_matrix",
    "matrix_to_rot6d",
    "quaternion_to_matrix",
    "matrix_to_quaternion",
    "to_rotation_matrix",
    "euler_to_matrix",
    "euler_xyz_to_matrix",
    "matrix_to_euler_xyz",
    "axis_angle_to_euler_xyz",
    "swing_twist",
]

_SMALL_ANGLE = 1e-4  # rad; below this the Taylor series of sin/cos terms is used


def _skew(v: torch.Tensor) -> torch.Tensor:
    """Cross-product matrix ``[v]_x`` of ``v`` (…,3) -> (…,3,3)."""
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([o, -z, y, z, o, -x, -y, x, o], dim=-1).reshape(*v.shape[:-1], 3, 3)


def axis_angle_to_matrix(axis_angle: torch.Tensor) -> torch.Tensor:
    """Rodrigues' formula.

    The values are :func:`reference_axis_angle_to_matrix`'s bit for bit; the gradient is
    computed in closed form (:class:`_Rodrigues`) instead of by an autograd graph over the
    formula's operations. Second derivatives go through the reference by autograd.

    Args:
        axis_angle: (…,3) rotation vectors, radians.

    Returns:
        (…,3,3) rotation matrices. Smooth (and with finite gradients) at zero angle.
    """
    if closed_form_applies(axis_angle):
        return _Rodrigues.apply(axis_angle)
    return _rodrigues(axis_angle)[0]


def reference_axis_angle_to_matrix(axis_angle: torch.Tensor) -> torch.Tensor:
    """:func:`axis_angle_to_matrix` differentiated by plain autograd (the reference its
    closed-form gradient is tested against)."""
    return _rodrigues(axis_angle)[0]


def _rodrigues(axis_angle: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``R = I + a K + b K²`` with ``K = [r]_x``, ``a = sin θ / θ``, ``b = (1 - cos θ) / θ²``
    (Taylor expansions below ``_SMALL_ANGLE``); returns ``R``, ``θ²`` (…,1) and ``b`` (…,1)."""
    theta2 = (axis_angle * axis_angle).sum(-1, keepdim=True)  # (…,1)
    small = theta2 < _SMALL_ANGLE**2
    theta2_safe = torch.where(small, torch.ones_like(theta2), theta2)
    theta = theta2_safe.sqrt()
    # a = sin(t)/t, b = (1-cos(t))/t^2 with Taylor expansions near zero
    a = torch.where(small, 1 - theta2 / 6, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24, (1 - torch.cos(theta)) / theta2_safe)
    k = _skew(axis_angle)
    eye = torch.eye(3, dtype=axis_angle.dtype, device=axis_angle.device).expand_as(k)
    return eye + a[..., None] * k + b[..., None] * (k @ k), theta2, b


#: θ² below which ``c = (θ - sin θ) / θ³`` (:class:`_Rodrigues`) is its Taylor series
#: ``1/6 - θ²/120 + θ⁴/5040`` (the closed form cancels badly for small θ; the series'
#: truncation error there is below 3e-11).
_SERIES_THETA2 = 1e-2
_SKEW_ENTRIES = [7, 2, 3]  # row-major flat indices of (2,1), (0,2), (1,0)


class _Rodrigues(torch.autograd.Function):
    """Rodrigues' formula with its gradient in closed form.

    ``∂R/∂r_i = R [J_r e_i]_x`` with the right Jacobian of SO(3) ``J_r = I - b K + c K²``
    (``K = [r]_x``, ``c = (θ - sin θ) / θ³``), so for an upstream gradient ``G`` on ``R``::

        dL/dr = J_r^T ω = ω + b r × ω + c r × (r × ω),   ω = vee(R^T G - G^T R)

    exact for any ``G`` (``vee`` reads ``(A₂₁, A₀₂, A₁₀)`` of the skew matrix ``A``).
    """

    @staticmethod
    def forward(ctx, axis_angle):  # noqa: D102
        rot, theta2, b = _rodrigues(axis_angle)
        ctx.save_for_backward(axis_angle, rot, theta2, b)
        return rot

    @staticmethod
    def backward(ctx, grad):  # noqa: D102
        r, rot, theta2, b = ctx.saved_tensors
        if torch.is_grad_enabled():  # create_graph=True: differentiate the reference instead
            with torch.enable_grad():
                ref = reference_axis_angle_to_matrix(r)
                return torch.autograd.grad(ref, r, grad, create_graph=True)[0]
        m = rot.transpose(-1, -2) @ grad
        omega = (m - m.transpose(-1, -2)).flatten(-2)[..., _SKEW_ENTRIES]
        series = theta2 < _SERIES_THETA2
        t2 = torch.where(series, torch.ones_like(theta2), theta2)
        theta = t2.sqrt()
        c = torch.where(
            series,
            1 / 6 - theta2 / 120 + theta2 * theta2 / 5040,
            (theta - torch.sin(theta)) / (theta * t2),
        )
        rw = torch.linalg.cross(r, omega)
        return omega + b * rw + c * torch.linalg.cross(r, rw)


def quaternion_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """(…,4) quaternions ``(w,x,y,z)`` (normalised here) -> (…,3,3) rotation matrices."""
    q = F.normalize(q, dim=-1)
    w, x, y, z = q.unbind(-1)
    m = [
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ]  # fmt: skip
    return torch.stack(m, dim=-1).reshape(*q.shape[:-1], 3, 3)


def matrix_to_quaternion(matrix: torch.Tensor) -> torch.Tensor:
    """(…,3,3) rotation matrices -> (…,4) unit quaternions ``(w,x,y,z)`` with ``w >= 0``.

    Uses the numerically best of the four Shepperd branches per element.
    """
    m = matrix
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    # 4*q_i^2 for each component, clamped for safety
    q_abs2 = torch.stack(
        [1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1
    )
    q_abs = torch.sqrt(q_abs2.clamp_min(1e-12))
    m21_12 = m[..., 2, 1] - m[..., 1, 2]
    m02_20 = m[..., 0, 2] - m[..., 2, 0]
    m10_01 = m[..., 1, 0] - m[..., 0, 1]
    m10p01 = m[..., 1, 0] + m[..., 0, 1]
    m02p20 = m[..., 0, 2] + m[..., 2, 0]
    m21p12 = m[..., 2, 1] + m[..., 1, 2]
    cands = torch.stack(
        [
            torch.stack([q_abs[..., 0] ** 2, m21_12, m02_20, m10_01], -1),
            torch.stack([m21_12, q_abs[..., 1] ** 2, m10p01, m02p20], -1),
            torch.stack([m02_20, m10p01, q_abs[..., 2] ** 2, m21p12], -1),
            torch.stack([m10_01, m02p20, m21p12, q_abs[..., 3] ** 2], -1),
        ],
        dim=-2,
    ) / (2 * q_abs[..., None])
    best = q_abs.argmax(-1)
    q = torch.gather(cands, -2, best[..., None, None].expand(*best.shape, 1, 4)).squeeze(-2)
    q = F.normalize(q, dim=-1)
    return torch.where(q[..., :1] < 0, -q, q)


def matrix_to_axis_angle(matrix: torch.Tensor) -> torch.Tensor:
    """(…,3,3) rotation matrices -> (…,3) axis-angle with angle in ``[0, π]``.

    At exactly π the axis sign is ambiguous; the quaternion branch picks one consistently.
    """
    q = matrix_to_quaternion(matrix)
    w = q[..., :1]
    xyz = q[..., 1:]
    s = xyz.norm(dim=-1, keepdim=True)
    angle = 2 * torch.atan2(s, w)
    small = s < 1e-6
    w_safe = w.clamp_min(1e-6)
    # angle/s -> (2/w)(1 - s^2/(3w^2)) as s -> 0 (w >= 0 after matrix_to_quaternion)
    series = 2 / w_safe * (1 - s * s / (3 * w_safe * w_safe))
    scale = torch.where(small, series, angle / torch.where(small, torch.ones_like(s), s))
    return xyz * scale


def canonical_axis_angle(axis_angle: torch.Tensor) -> torch.Tensor:
    """(…,3) axis-angle -> the same rotations with angle in ``[-π, π]`` (norm ``<= π``).

    A rotation by ``θ`` about ``u`` is the rotation by ``θ - 2πk`` about ``u``; this picks the
    ``k`` (``round(θ / 2π)``) that brings the norm to at most π, so every rotation has one
    vector (up to the sign at exactly π). Differentiable, and the identity where ``|r| <= π``
    (the same values and gradients there).
    """
    theta = axis_angle.norm(dim=-1, keepdim=True)
    over = theta > torch.pi
    safe = torch.where(over, theta, torch.ones_like(theta))
    turns = torch.round(safe / (2 * torch.pi))
    return torch.where(over, axis_angle * (1 - 2 * torch.pi * turns / safe), axis_angle)


def rot6d_to_matrix(d6: torch.Tensor) -> torch.Tensor:
    """(…,6) 6D representation ``[col0, col1]`` -> (…,3,3) via Gram–Schmidt."""
    a1, a2 = d6[..., :3], d6[..., 3:]
    b1 = F.normalize(a1, dim=-1)
    b2 = F.normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1, dim=-1)
    b3 = torch.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)


def matrix_to_rot6d(matrix: torch.Tensor) -> torch.Tensor:
    """(…,3,3) -> (…,6): the first two columns ``[R[:,0], R[:,1]]``."""
    return torch.cat([matrix[..., :, 0], matrix[..., :, 1]], dim=-1)


def to_rotation_matrix(pose: torch.Tensor, num_joints: int) -> torch.Tensor:
    """Accept a pose in any supported format and return rotation matrices.

    Args:
        pose: (B,J,3) axis-angle, (B,J*3) flat axis-angle, (B,J,6) 6D, or (B,J,3,3) matrices.
        num_joints: expected ``J``.

    Returns:
        (B,J,3,3) rotation matrices.

    Raises:
        ValueError: when the shape matches none of the formats for ``num_joints`` joints.
    """
    shape = tuple(pose.shape)
    if pose.dim() == 4 and shape[1:] == (num_joints, 3, 3):
        return pose
    if pose.dim() == 2 and shape[1] == 3 * num_joints:
        pose = pose.reshape(shape[0], num_joints, 3)
        shape = tuple(pose.shape)
    if pose.dim() == 3 and shape[1] == num_joints and shape[2] == 3:
        return axis_angle_to_matrix(pose)
    if pose.dim() == 3 and shape[1] == num_joints and shape[2] == 6:
        return rot6d_to_matrix(pose)
    raise ValueError(
        f"pose of shape {shape} is not (B,{num_joints},3) axis-angle, (B,{3 * num_joints}) flat "
        f"axis-angle, (B,{num_joints},6) 6D, or (B,{num_joints},3,3) rotation matrices"
    )


def euler_to_matrix(angles: torch.Tensor, axes: str) -> torch.Tensor:
    """Intrinsic Euler angles -> rotation matrices.

    Args:
        angles: (…,N) radians, one per letter of ``axes``.
        axes: N letters from ``XYZ`` (any order, repeats allowed, e.g. ``"ZXY"``, ``"XYX"``);
            the rotation is the product ``R_{axes[0]}(angles[...,0]) @ R_{axes[1]}(...) @ ...``
            (intrinsic: each rotation about the already rotated axes).

    Returns:
        (…,3,3) rotation matrices (the identity for ``N = 0``).
    """
    axes = axes.upper()
    if any(a not in "XYZ" for a in axes):
        raise ValueError(f"Euler axes must be letters of XYZ, got {axes!r}")
    if angles.shape[-1] != len(axes):
        raise ValueError(
            f"{len(axes)} Euler axes {axes!r} but angles of shape {tuple(angles.shape)}"
        )
    out = torch.eye(3, dtype=angles.dtype, device=angles.device).expand(*angles.shape[:-1], 3, 3)
    for k, a in enumerate(axes):
        aa = torch.zeros(*angles.shape[:-1], 3, dtype=angles.dtype, device=angles.device)
        aa[..., "XYZ".index(a)] = angles[..., k]
        out = out @ axis_angle_to_matrix(aa)
    return out


_EULER_EDGE = 1.0 - 1e-7  # |sin b| clamp: asin's gradient is infinite at ±1 (gimbal lock)


def euler_xyz_to_matrix(angles: torch.Tensor) -> torch.Tensor:
    """(…,3) intrinsic x-y-z Euler angles, radians -> (…,3,3) ``Rx(a) @ Ry(b) @ Rz(c)``."""
    return euler_to_matrix(angles, "XYZ")


def matrix_to_euler_xyz(matrix: torch.Tensor) -> torch.Tensor:
    """(…,3,3) rotation matrices -> (…,3) intrinsic x-y-z Euler angles ``(a, b, c)``, radians.

    ``a, c`` in ``(-π, π]``, ``b`` in ``[-π/2, π/2]``; differentiable away from ``|b| = π/2``
    (gimbal lock, where ``sin b`` is clamped to keep gradients finite).
    """
    a = torch.atan2(-matrix[..., 1, 2], matrix[..., 2, 2])
    b = torch.asin(matrix[..., 0, 2].clamp(-_EULER_EDGE, _EULER_EDGE))
    c = torch.atan2(-matrix[..., 0, 1], matrix[..., 0, 0])
    return torch.stack([a, b, c], dim=-1)


def swing_twist(matrix: torch.Tensor, axis: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Swing-twist decomposition ``R = S @ T`` about a unit ``axis``.

    Args:
        matrix: (…,3,3) rotations.
        axis: (…,3) or (3,) unit twist axis, in the frame ``matrix`` acts in.

    Returns:
        ``(swing, twist)``: (…,3) the swing's axis-angle vector (perpendicular to ``axis``) and
        (…,) the signed twist angle about ``axis`` in ``(-π, π]``, radians.
    """
    q = matrix_to_quaternion(matrix)
    u = torch.broadcast_to(axis.to(q), q[..., 1:].shape)
    w, v = q[..., 0], q[..., 1:]
    p = (v * u).sum(-1)  # twist quaternion = normalise(w, p u)
    twist = 2 * torch.atan2(p, w)
    twist = torch.where(twist > torch.pi, twist - 2 * torch.pi, twist)
    twist_q = torch.cat([torch.cos(twist / 2)[..., None], torch.sin(twist / 2)[..., None] * u], -1)
    swing = matrix @ quaternion_to_matrix(twist_q).transpose(-1, -2)
    return matrix_to_axis_angle(swing), twist


def axis_angle_to_euler_xyz(axis_angle: torch.Tensor) -> torch.Tensor:
    """(…,3) axis-angle, radians -> (…,3) intrinsic x-y-z Euler angles, radians.

    Equal to ``matrix_to_euler_xyz(axis_angle_to_matrix(axis_angle))``, computed from the five
    matrix entries the angles need (Rodrigues, with its Taylor series near zero angle), for
    penalties evaluated at every optimiser step.
    """
    theta2 = (axis_angle * axis_angle).sum(-1)
    small = theta2 < _SMALL_ANGLE**2
    theta2_safe = torch.where(small, torch.ones_like(theta2), theta2)
    theta = theta2_safe.sqrt()
    a = torch.where(small, 1 - theta2 / 6, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24, (1 - torch.cos(theta)) / theta2_safe)
    x, y, z = axis_angle.unbind(-1)
    r00 = 1 - b * (y * y + z * z)
    r01 = b * x * y - a * z
    r02 = b * x * z + a * y
    r12 = b * y * z - a * x
    r22 = 1 - b * (x * x + y * y)
    return torch.stack(
        [
            torch.atan2(-r12, r22),
            torch.asin(r02.clamp(-_EULER_EDGE, _EULER_EDGE)),
            torch.atan2(-r01, r00),
        ],
        dim=-1,
    )
