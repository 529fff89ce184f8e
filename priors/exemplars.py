"""Pose exemplars: a spread of real poses from motion capture, the starts of 2D→3D search.

A keypoint fit started from the rest pose has to find each limb's depth by gradient descent,
and in most poses it ends in a local minimum: on the held-out motion-capture bench the true
pose scores a lower objective than the fit in 9 of 10 cases. Exemplars are real poses the
fitter can start from instead (:mod:`fitting.exemplar_starts` picks, per image, those whose
projections match the keypoints best).

An exemplar is a whole-body pose: the root's lean (its orientation with the heading about the
vertical removed, world frame +Y up) and every other joint's local rotation. They are chosen
from a retargeted motion-capture dataset (``build_priors.py human-mocap``; its train clips
only) by farthest-point sampling on the root-relative joint positions at the mean shape, so
rare poses are as likely to be kept as common ones.

Files are npz without pickles, in DeMR's body frame (``joint_frames = "body"``, as the
motion-capture pose priors): :func:`load_exemplars_for_model` rotates them into a model's
joint frames.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from bodymodels.atomic import atomic_savez
from bodymodels.rotations import axis_angle_to_matrix, matrix_to_axis_angle
from priors.io import BODY_FRAME, JOINT_FRAMES_KEY
from priors.joint_limits import model_frame_rotation
from priors.shape import PriorModelMismatchError

__all__ = [
    "ExemplarConfig",
    "PoseExemplars",
    "build_exemplars",
    "load_exemplars",
    "load_exemplars_for_model",
    "mirror_poses",
    "remove_heading",
    "save_exemplars",
    "select_exemplars",
]

_FORMAT = "demr-pose-exemplars-1"


@dataclass
class ExemplarConfig:
    """How exemplars are chosen from a retargeted motion-capture dataset."""

    count: int = field(
        default=2000,
        metadata={
            "help": "exemplars kept (the held-out mocap bench: 2000 and 4000 the same; the "
            "search costs count x 72 viewpoints x keypoints per image)"
        },
    )
    seed: int = field(default=0, metadata={"help": "first pick of the farthest-point sampling"})
    mirror: bool = field(
        default=True,
        metadata={
            "help": "sample from the train frames and their left-right mirror images (held-out "
            "bench COCO-17 69.2 -> 67.9 mm)"
        },
    )


@dataclass(frozen=True)
class PoseExemplars:
    """Whole-body poses of one kinematic tree.

    Attributes:
        root: (N,3) axis-angle radians, the root's orientation in the world frame (+Y up)
            with its heading removed (:func:`remove_heading`).
        body: (N,J-1,3) axis-angle radians, local rotations of joints 1..J-1.
        joint_names: the tree's J joint names.
        source: where they came from (free text).
    """

    root: np.ndarray
    body: np.ndarray
    joint_names: tuple[str, ...]
    source: str = ""

    def __len__(self) -> int:
        return len(self.root)


def remove_heading(root_aa: np.ndarray) -> np.ndarray:
    """Root orientations (N,3) axis-angle (world frame, +Y up) turned about the vertical so
    that the body's forward axis (its local +Z) points into the +Z half of the vertical
    plane through it: what is left is the lean (bending over, lying), not the heading."""
    r = axis_angle_to_matrix(torch.as_tensor(root_aa, dtype=torch.float64))
    fwd = r[:, :, 2]
    psi = torch.atan2(fwd[:, 0], fwd[:, 2])
    z = torch.zeros_like(psi)
    turn = axis_angle_to_matrix(torch.stack([z, -psi, z], -1))  # about +Y by -psi
    return matrix_to_axis_angle(turn @ r).numpy()


def select_exemplars(points: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    """Farthest-point sampling: ``n`` row indices of ``points`` (T,K,3) (root-relative joint
    positions, heading removed), each the farthest (mean joint distance) from those already
    taken; the first drawn at random with ``seed``."""
    t = len(points)
    if n >= t:
        return np.arange(t)
    flat = torch.as_tensor(points.reshape(t, -1, 3), dtype=torch.float32)
    first = int(np.random.default_rng(seed).integers(t))
    taken = [first]
    dist = (flat - flat[first]).norm(dim=-1).mean(-1)
    for _ in range(n - 1):
        k = int(dist.argmax())
        taken.append(k)
        dist = torch.minimum(dist, (flat - flat[k]).norm(dim=-1).mean(-1))
    return np.asarray(taken)


def save_exemplars(path: str | Path, ex: PoseExemplars) -> None:
    """Write ``ex`` (npz, atomically; body frame)."""
    atomic_savez(
        path,
        {
            "format": np.array(_FORMAT),
            "root": ex.root.astype(np.float32),
            "body": ex.body.astype(np.float32),
            "joint_names": np.array(ex.joint_names),
            "source": np.array(ex.source),
            JOINT_FRAMES_KEY: np.array(BODY_FRAME),
        },
    )


def load_exemplars(path: str | Path) -> PoseExemplars:
    """Read an exemplar file (body frame), with a clear error when it is not one."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            if "format" not in z or str(z["format"]) != _FORMAT:
                raise ValueError(f"{path}: not a DeMR pose-exemplar file (no {_FORMAT!r})")
            root, body = z["root"].astype(np.float64), z["body"].astype(np.float64)
            names = tuple(str(s) for s in z["joint_names"])
            source = str(z["source"])
    except (OSError, KeyError) as e:
        raise ValueError(f"{path}: cannot read pose exemplars ({e})") from e
    if root.ndim != 2 or body.ndim != 3 or body.shape[:2] != (len(root), len(names) - 1):
        raise ValueError(
            f"{path}: root {root.shape} and body {body.shape} do not fit {len(names)} joints"
        )
    return PoseExemplars(root, body, names, source)


def load_exemplars_for_model(path: str | Path, model) -> PoseExemplars:
    """:func:`load_exemplars`, checked against ``model``'s joints and rotated into its joint
    frames (``r_model = F^T r_body``, :func:`priors.joint_limits.model_frame_rotation`; the
    root stays: the model composes its frame into the root)."""
    ex = load_exemplars(path)
    names = tuple(getattr(model, "joint_names", ()))
    if names and names != ex.joint_names:
        raise PriorModelMismatchError(
            f"{path}: exemplars for joints {ex.joint_names[:4]}... ({len(ex.joint_names)}); "
            f"model {getattr(model, 'name', '')!r} has {names[:4]}... ({len(names)})"
        )
    rot = model_frame_rotation(model).T
    if np.allclose(rot, np.eye(3)):
        return ex
    return PoseExemplars(ex.root, ex.body @ rot.T, ex.joint_names, ex.source)


def mirror_poses(poses: np.ndarray, joint_names: tuple[str, ...]) -> np.ndarray:
    """The mirror images (T,J,3) of poses (T,J,3) axis-angle across the body's sagittal
    plane (x -> -x in the body frame, +X the subject's left): left and right joints
    (``left_*`` / ``right_*``) swap, and each rotation ``(x, y, z)`` becomes ``(x, -y, -z)``.
    Exact for a model whose rest pose is left-right symmetric."""
    names = list(joint_names)
    perm = []
    for n in names:
        twin = n.replace("left_", "right_") if n.startswith("left_") else n
        twin = n.replace("right_", "left_") if n.startswith("right_") else twin
        perm.append(names.index(twin) if twin in names else names.index(n))
    out = poses[:, perm].copy()
    out[..., 1:] *= -1.0
    return out


def build_exemplars(dataset, model, config: ExemplarConfig | None = None) -> PoseExemplars:
    """Exemplars from the train frames of a retargeted dataset.

    Args:
        dataset: a :class:`priors.build_mocap.MocapPoses` (``read_mocap_dataset``), retargeted
            onto ``model``'s tree.
        model: the :class:`bodymodels.BodyModel` whose joints at the mean shape the spread is
            measured on.
        config: count, seed, mirroring (:func:`mirror_poses`: a left-handed throw is as
            likely as the right-handed one recorded); all train frames when there are fewer.
    """
    config = config or ExemplarConfig()
    names = tuple(model.joint_names)
    if dataset.joint_names and tuple(dataset.joint_names) != names:
        raise PriorModelMismatchError(
            f"{dataset.path}: poses of joints {dataset.joint_names[:4]}...; model "
            f"{model.name!r} has {names[:4]}..."
        )
    rows = dataset.frames("train")
    if len(rows) == 0:
        raise ValueError(f"{dataset.path}: no train frames")
    poses = dataset.poses[rows].copy()
    if config.mirror:
        poses = np.concatenate([poses, mirror_poses(poses, names)])
    poses[:, 0] = remove_heading(poses[:, 0])
    dt = model.v_template.dtype
    none = torch.zeros(0, dtype=torch.long)
    joints = []
    with torch.no_grad():
        for s in range(0, len(poses), 4096):
            p = torch.as_tensor(poses[s : s + 4096], dtype=dt)
            j = model(pose=p, vertex_ids=none).joints
            joints.append((j - j[:, :1]).double().numpy())
    keep = select_exemplars(np.concatenate(joints), config.count, config.seed)
    what = "train frames and their mirror images" if config.mirror else "train frames"
    source = f"{len(keep)} of {len(poses)} {what} of {Path(dataset.path).name}"
    return PoseExemplars(poses[keep, 0], poses[keep, 1:], names, source)
