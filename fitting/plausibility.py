"""Plausibility of a fitted body in 3D: joint-range violations, spine curvature, paw plane.

Pure functions of the fitted parameters; :func:`plausibility` gives the quality-record fields
(:class:`fitting.problem.FitQuality`) of a batch. Definitions, in the body frame (+Y up, facing
+Z, the animal's left +X) and each joint's frame:

- **Joint-range violations**: the joint-limit prior's signed excess beyond each limited angle
  (:meth:`violations`: joint-coordinate angles of :mod:`priors.anatomical_limits` for SMAL-tree
  quadrupeds, axis-angle components for the SMPL table), in degrees. ``limit_violations``
  counts the limits exceeded by more than :data:`VIOLATION_TOL_DEG`; ``limit_worst_deg`` is
  the largest excess and ``limit_worst_joint`` its joint and angle (``"LLeg2:sagittal"``).
- **Spine lateral curvature and torsion**: each spine joint's local rotation is split into a
  swing and a twist about that segment's long axis (its rest direction to the next spine
  joint, :func:`bodymodels.rotations.swing_twist`); torsion is the twist, lateral bending the
  swing's component about the segment's dorsal axis (perpendicular to the long axis in the
  mid-sagittal plane). Both are summed in absolute value along ``pelvis0 .. spine3`` (total
  curvature: a C-shaped and an S-shaped spine both count), in degrees.
- **Paw plane**: the RMS distance of the four paw joints (``LFoot``, ``RFoot``,
  ``LFootBack``, ``RFootBack``) to their best-fitting plane (total least squares), in percent
  of the body length (the rest mesh's extent along the facing axis). Zero when the paws lie in
  one plane, as for an animal standing on level ground; one paw lifted by ``h`` above the
  plane of the three others gives ``h/4`` for paws at the corners of a rectangle. Meaningful
  for standing postures; sitting and lying animals legitimately give large values.
- **Ground elevation** (with the fit's global pose and translation, camera frame): the angle,
  in degrees, between the line of sight to the paws' centroid and the paws' plane (its normal
  turned towards the body), positive when the camera looks down on it. Photographs are taken
  from about eye level to some 30-45° down, so a standing, sitting or sternal-lying animal
  whose paws' plane the camera sees from 60° above, or from below, has been turned in depth
  (a sitting dog facing the camera fitted as a sitting dog seen from above, or as one lying
  along the line of sight). Meaningful where the paws stand on the ground; not for an animal
  lying on its side.

Humans get the joint violations and NaN for the quadruped-only figures.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from bodymodels.rotations import axis_angle_to_matrix, swing_twist

__all__ = [
    "PAW_JOINTS",
    "ground_elevation_deg",
    "VIOLATION_TOL_DEG",
    "limit_violations",
    "paw_plane_rms",
    "plausibility",
    "spine_curvature",
]

#: Excess over a limit counted as a violation, degrees (the smooth penalty lets limits be
#: exceeded by a fraction of a degree wherever they bind).
VIOLATION_TOL_DEG = 1.0
#: Paw joints of the SMAL tree, used for the paw plane.
PAW_JOINTS = ("LFoot", "RFoot", "LFootBack", "RFootBack")
_ANGLE_NAMES = {"smal_anatomical": ("sagittal", "abduction", "twist"), "": ("x", "y", "z")}


def limit_violations(limits, pose: torch.Tensor) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Violated joint limits of (B,J,3) local axis-angle poses (the root is ignored).

    Args:
        limits: a joint-limit prior with ``violations(pose) -> (B,J,3)`` radians and
            ``joint_names``.
        pose: (B,J,3) radians, the model's joint frames.

    Returns:
        ``(count (B,), worst_deg (B,), worst_joint)``: the number of limits exceeded by more
        than :data:`VIOLATION_TOL_DEG`, the largest excess in degrees (0 when none) and
        ``"joint:angle"`` of it (``""`` when none).
    """
    full = torch.cat([torch.zeros_like(pose[:, :1]), pose[:, 1:]], dim=1)
    with torch.no_grad():
        v = limits.violations(full).abs().double().cpu().numpy() * (180.0 / math.pi)
    v[:, 0] = 0.0
    b = v.shape[0]
    flat = v.reshape(b, -1)
    worst = flat.max(-1)
    arg = flat.argmax(-1)
    kind = "smal_anatomical" if hasattr(limits, "frames") else ""
    names = list(getattr(limits, "joint_names", [])) or [str(j) for j in range(v.shape[1])]
    where = [
        f"{names[a // 3]}:{_ANGLE_NAMES[kind][a % 3]}" if w > 0 else ""
        for a, w in zip(arg, worst, strict=True)
    ]
    return (flat > VIOLATION_TOL_DEG).sum(-1), worst, where


def spine_curvature(
    rot: torch.Tensor, long_axes: torch.Tensor, dorsal_axes: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Total lateral bending and torsion of a spine chain, degrees.

    Args:
        rot: (B,S,3,3) local rotations of the ``S`` spine joints, the model's frame.
        long_axes: (S,3) unit long axis of each segment (rest, model frame).
        dorsal_axes: (S,3) unit dorsal axis of each segment, perpendicular to its long axis.

    Returns:
        ``(lateral (B,), torsion (B,))``: sums over the chain of the absolute lateral-bending
        and twist angles.
    """
    swing, twist = swing_twist(rot, long_axes.to(rot))
    lateral = (swing * dorsal_axes.to(rot)).sum(-1)
    deg = 180.0 / math.pi
    return lateral.abs().sum(-1) * deg, twist.abs().sum(-1) * deg


def paw_plane_rms(points: torch.Tensor) -> torch.Tensor:
    """(B,P,3) points -> (B,) RMS distance to their total-least-squares plane (same units)."""
    centred = points - points.mean(-2, keepdim=True)
    sv = torch.linalg.svdvals(centred.double())
    return sv[..., -1] / math.sqrt(points.shape[-2])


def ground_elevation_deg(paws: torch.Tensor, body: torch.Tensor) -> torch.Tensor:
    """(B,) elevation of the camera above the paws' plane, degrees (module docstring).

    Args:
        paws: (B,P,3) paw positions, camera frame (+X right, +Y down, +Z forward), metres.
        body: (B,3) a point of the body above its paws (e.g. the joints' centroid), the same
            frame; orients the plane's normal.
    """
    paws, body = paws.double(), body.double()
    centre = paws.mean(-2)
    normal = torch.linalg.svd(paws - centre[:, None]).Vh[:, -1]  # (B,3) least-variance axis
    normal = torch.where(((body - centre) * normal).sum(-1, keepdim=True) < 0, -normal, normal)
    sight = centre / centre.norm(dim=-1, keepdim=True)  # camera -> paws
    return torch.rad2deg(torch.asin((-(sight * normal).sum(-1)).clamp(-1.0, 1.0)))


def _spine_axes(model, limits) -> tuple[list[int], torch.Tensor, torch.Tensor] | None:
    """Spine joint indices and their (long, dorsal) axes from the anatomical limits' frames."""
    from priors.anatomy import SPINE_JOINTS

    frames = getattr(limits, "frames", None)
    names = list(model.joint_names)
    idx = [names.index(n) for n in SPINE_JOINTS if n in names]
    if frames is None or not idx:
        return None
    f = frames.double().cpu()[idx]
    return idx, f[:, :, 2], f[:, :, 1]


def plausibility(
    model, limits, betas: torch.Tensor, pose: torch.Tensor, transl: torch.Tensor | None = None
) -> list[dict]:
    """Plausibility fields of ``B`` fits (keys as :class:`fitting.problem.FitQuality`'s).

    Args:
        model: the :class:`bodymodels.model.BodyModel` fitted.
        limits: its joint-limit prior, or None (no violation figures).
        betas: (B,S) fitted shapes.
        pose: (B,J,3) fitted local axis-angle, radians; joint 0, the global orientation in the
            camera frame, is used only for the ground elevation (the rest is measured in the
            body frame).
        transl: (B,3) fitted translations, camera frame, metres; None: no ground elevation.
    """
    b = pose.shape[0]
    nan = float("nan")
    out = [
        {"limit_violations": 0, "limit_worst_deg": nan, "limit_worst_joint": ""}
        | {"spine_lateral_deg": nan, "spine_torsion_deg": nan, "paw_plane_pct": nan}
        | {"ground_elevation_deg": nan}
        for _ in range(b)
    ]
    if b == 0:
        return out
    if limits is not None:
        count, worst, where = limit_violations(limits, pose)
        for i in range(b):
            out[i].update(
                limit_violations=int(count[i]),
                limit_worst_deg=float(worst[i]),
                limit_worst_joint=where[i],
            )
    if model.body_class != "quadruped":
        return out
    spine = _spine_axes(model, limits)
    if spine is not None:
        idx, long_axes, dorsal = spine
        rot = axis_angle_to_matrix(pose[:, idx].detach().double().cpu())
        lat, tor = spine_curvature(rot, long_axes, dorsal)
        for i in range(b):
            out[i].update(spine_lateral_deg=float(lat[i]), spine_torsion_deg=float(tor[i]))
    names = list(model.joint_names)
    if all(n in names for n in PAW_JOINTS):
        body = torch.cat([torch.zeros_like(pose[:, :1]), pose[:, 1:]], dim=1)
        with torch.no_grad():
            joints = model(betas, body).joints
            rest = model(betas).vertices[..., 2]
        length = (rest.amax(-1) - rest.amin(-1)).double().cpu()
        paw_idx = [names.index(n) for n in PAW_JOINTS]
        rms = paw_plane_rms(joints[:, paw_idx].cpu())
        for i in range(b):
            out[i]["paw_plane_pct"] = float(100.0 * rms[i] / length[i])
        if transl is not None:  # the same joints turned by the global pose, about the root
            r0 = axis_angle_to_matrix(pose[:, 0].detach().to(joints.dtype))
            j0 = joints[:, :1]
            cam = ((joints - j0) @ r0.transpose(1, 2) + j0 + transl[:, None]).cpu()
            elev = ground_elevation_deg(cam[:, paw_idx], cam.mean(1))
            for i in range(b):
                out[i]["ground_elevation_deg"] = float(elev[i])
    return out
