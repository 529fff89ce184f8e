"""Known human poses (e.g. retargeted motion capture) seen through realistic cameras.

The realistic-human benchmark (``bench/bench_human_mocap.py``) poses the body model with real
poses, looks at it with a camera placed as people are photographed (any direction around
them, from slightly above, a few metres away, a normal lens) and scores fits against the
motion-capture joints. This module holds its pure parts:

- :func:`look_down_cameras` — world-to-camera rotations and distances;
- :func:`observe_posed_bodies` — keypoint observations (pixel noise, keypoints outside the
  image or not kept are unlabelled) and the camera-frame truth;
- :func:`torso_facing` / :func:`facing_flips` — which way a body faces, from its hips and
  shoulders, and whether a fit faces the other way.

Frames: the world is +Y up (the body model's and the motion capture's frame); the camera
frame is x right, y down, z forward (:mod:`fitting.camera`).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from bodymodels.layouts import get_layout
from bodymodels.model import BodyModel
from bodymodels.rotations import axis_angle_to_matrix, matrix_to_axis_angle
from fitting.camera import project_perspective, world_to_camera
from fitting.problem import BodyParams, Observations

__all__ = [
    "FACING_FLIP_DEG",
    "LIMB_ORDER",
    "facing_flips",
    "look_down_cameras",
    "observe_points",
    "observe_posed_bodies",
    "torso_facing",
    "trunk_tilt_deg",
]

#: The 12 limb joints in the order :func:`torso_facing` expects (names of SMPL joints and of
#: the keypoint layouts alike).
LIMB_ORDER = (
    "left_hip", "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle",
    "left_shoulder", "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist",
)  # fmt: skip

#: A fit is a front/back flip when its torso faces more than this many degrees away from the
#: truth's.
FACING_FLIP_DEG = 90.0


def look_down_cameras(
    n: int,
    gen: torch.Generator,
    tilt_deg: tuple[float, float] = (0.0, 25.0),
    distance_m: tuple[float, float] = (3.0, 8.0),
) -> tuple[torch.Tensor, torch.Tensor]:
    """Cameras around a subject: yaw uniform over 360°, tilted down, at a distance.

    Args:
        n: number of cameras.
        gen: random generator.
        tilt_deg: range of the downward tilt of the optical axis, degrees (uniform).
        distance_m: range of the distance to the subject's pelvis, metres (uniform).

    Returns:
        rotation: (n,3,3) world (+Y up) -> camera (x right, y down, z forward), float64.
        distance: (n,) metres along the optical axis.
    """
    u = torch.rand(n, 3, generator=gen, dtype=torch.float64)
    yaw = u[:, 0] * 2 * math.pi
    tilt = torch.deg2rad(tilt_deg[0] + u[:, 1] * (tilt_deg[1] - tilt_deg[0]))
    dist = distance_m[0] + u[:, 2] * (distance_m[1] - distance_m[0])
    return world_to_camera(yaw, tilt), dist


def observe_posed_bodies(
    model: BodyModel,
    pose: torch.Tensor,
    layout: str,
    rotation: torch.Tensor,
    distance: torch.Tensor,
    gen: torch.Generator,
    image_size: tuple[int, int] = (1000, 1000),
    focal_factor: float = 1.5,
    noise_px: float = 2.0,
    keep: tuple[str, ...] | None = None,
    betas: torch.Tensor | None = None,
) -> tuple[Observations, BodyParams, torch.Tensor]:
    """Keypoints of posed bodies seen by the given cameras.

    Args:
        model: the body model.
        pose: (B,J,3) axis-angle; joint 0 the orientation in the world frame (+Y up).
        layout: keypoint layout observed.
        rotation: (B,3,3) world -> camera (:func:`look_down_cameras`).
        distance: (B,) metres: the pelvis is put on the optical axis at this depth.
        gen: generator of the pixel noise.
        image_size: (H, W) pixels; the principal point is the image centre.
        focal_factor: f = focal_factor · max(H, W) pixels.
        noise_px: std of the Gaussian keypoint noise, pixels.
        keep: keypoint names to label (None: every keypoint the model defines).
        betas: (B,S) shapes (default: the mean shape).

    Returns:
        observations (keypoint-only: no masks; unlabelled: undefined, not kept, or outside the
        image), the camera-frame truth parameters, and the (B,J,3) camera-frame joints.
    """
    dt = torch.float64
    b = pose.shape[0]
    h, w = image_size
    focal = torch.full((b,), focal_factor * max(h, w), dtype=dt)
    betas = torch.zeros(b, model.num_betas, dtype=dt) if betas is None else betas.to(dt)
    root = rotation.to(dt) @ axis_angle_to_matrix(pose[:, 0].to(dt))
    cam_pose = torch.cat([matrix_to_axis_angle(root)[:, None], pose[:, 1:].to(dt)], 1)
    mdt = model.v_template.dtype
    with torch.no_grad():
        pelvis = model(betas.to(mdt), cam_pose.to(mdt), vertex_ids=torch.zeros(0, dtype=torch.long))
        pelvis = pelvis.joints[:, 0].to(dt)
        transl = torch.stack([torch.zeros_like(distance), torch.zeros_like(distance), distance], -1)
        transl = transl.to(dt) - pelvis
        kp3d, joints = model.keypoints(layout, betas.to(mdt), cam_pose.to(mdt), transl.to(mdt))
    defined = model.keypoint_defined(layout).to(dt).expand(b, -1).clone()
    obs = _observe(kp3d.to(dt), defined, layout, focal, gen, image_size, noise_px, keep)
    return obs, BodyParams(betas, cam_pose, transl, focal), joints.to(dt)


def observe_points(
    points: torch.Tensor,
    layout: str,
    names: tuple[str, ...],
    gen: torch.Generator,
    image_size: tuple[int, int] = (1000, 1000),
    focal_factor: float = 1.5,
    noise_px: float = 2.0,
) -> Observations:
    """Keypoint observations of 3D points that are not a body model's (motion-capture joints
    themselves): the keypoints ``names`` of ``layout`` labelled, the rest not.

    Args:
        points: (B,K,3) camera frame metres, the keypoints ``names`` (K,) in that order.
        layout: the layout the observations are in (it must hold every name).
        names: which keypoint of the layout each point is.
        gen, image_size, focal_factor, noise_px: as :func:`observe_posed_bodies`.
    """
    dt = torch.float64
    lay = get_layout(layout).names
    unknown = sorted(set(names) - set(lay))
    if unknown:
        raise ValueError(f"layout {layout!r} has no keypoints {unknown}")
    b = points.shape[0]
    full = torch.zeros(b, len(lay), 3, dtype=dt)
    full[..., 2] = 1.0  # unlabelled slots: any point in front of the camera
    idx = [lay.index(n) for n in names]
    full[:, idx] = points.to(dt)
    defined = torch.zeros(b, len(lay), dtype=dt)
    defined[:, idx] = 1.0
    focal = torch.full((b,), focal_factor * max(image_size), dtype=dt)
    return _observe(full, defined, layout, focal, gen, image_size, noise_px, None)


def _observe(kp3d, defined, layout, focal, gen, image_size, noise_px, keep) -> Observations:
    """Observations of camera-frame keypoints ``kp3d`` (B,K,3) metres of ``layout``, labelled
    where ``defined`` (B,K), kept and projected inside the image in front of the camera."""
    dt = torch.float64
    b = kp3d.shape[0]
    h, w = image_size
    principal = torch.tensor([w / 2, h / 2], dtype=dt).expand(b, 2)
    px, depth = project_perspective(kp3d, focal, principal)
    px = px + torch.randn(px.shape, generator=gen, dtype=dt) * noise_px
    conf = defined.clone()
    if keep is not None:
        names = get_layout(layout).names
        unknown = sorted(set(keep) - set(names))
        if unknown:
            raise ValueError(f"layout {layout!r} has no keypoints {unknown}")
        conf[:, [k for k, n in enumerate(names) if n not in keep]] = 0.0
    inside = (px[..., 0] >= 0) & (px[..., 0] < w) & (px[..., 1] >= 0) & (px[..., 1] < h)
    conf = conf * (inside & (depth > 0)).to(dt)
    lab = conf > 0
    big = torch.finfo(dt).max
    lo = torch.where(lab[..., None], px, big).amin(1)
    hi = torch.where(lab[..., None], px, -big).amax(1)
    return Observations(
        layout=layout, keypoints=px, confidence=conf,
        image_size=torch.tensor([h, w], dtype=dt).expand(b, 2).clone(),
        bbox=torch.cat([lo, hi - lo], -1), masks=[None] * b,
    )  # fmt: skip


def torso_facing(limbs: torch.Tensor) -> torch.Tensor:
    """(B,3) unit facing direction of bodies from their (B,12,3) limb joints (:data:`LIMB_ORDER`).

    ``normalize(across × up)`` with ``across`` = left minus right hip plus left minus right
    shoulder and ``up`` = shoulder midpoint minus hip midpoint: +Z for a body in its rest frame
    (+Y up, left +X, facing +Z).
    """
    hip_l, hip_r, sh_l, sh_r = limbs[:, 0], limbs[:, 1], limbs[:, 6], limbs[:, 7]
    across = (hip_l - hip_r) + (sh_l - sh_r)
    return F.normalize(torch.cross(across, _trunk_axis(limbs), dim=-1), dim=-1)


def _trunk_axis(limbs: torch.Tensor) -> torch.Tensor:
    """(B,3) hip midpoint to shoulder midpoint of (B,12,3) limb joints (:data:`LIMB_ORDER`)."""
    return (limbs[:, 6] + limbs[:, 7] - limbs[:, 0] - limbs[:, 1]) / 2


def trunk_tilt_deg(pred_limbs: torch.Tensor, true_limbs: torch.Tensor) -> torch.Tensor:
    """(B,) degrees between the predicted and true trunk axes (hip midpoint to shoulder
    midpoint) in one frame, WITHOUT alignment: the whole-body lean (towards or away from the
    camera, or sideways) that Procrustes-aligned errors remove.

    Args:
        pred_limbs, true_limbs: (B,12,3) limb joints (:data:`LIMB_ORDER`) in one frame (e.g.
            the camera's; any units).
    """
    cos = (F.normalize(_trunk_axis(pred_limbs), dim=-1)
           * F.normalize(_trunk_axis(true_limbs), dim=-1)).sum(-1)  # fmt: skip
    return torch.rad2deg(torch.arccos(cos.clamp(-1.0, 1.0)))


def facing_flips(
    pred_limbs: torch.Tensor, true_limbs: torch.Tensor, max_deg: float = FACING_FLIP_DEG
) -> torch.Tensor:
    """(B,) bool: the predicted torso faces more than ``max_deg`` away from the truth's.

    Args:
        pred_limbs, true_limbs: (B,12,3) limb joints (:data:`LIMB_ORDER`) in one frame (e.g.
            the camera's; any units).
    """
    cos = (torso_facing(pred_limbs) * torso_facing(true_limbs)).sum(-1)
    return cos < math.cos(math.radians(max_deg))
