"""Objective terms of the fitter, as pure functions returning one value per sample (B,)."""

from __future__ import annotations

import torch

__all__ = ["gmof", "keypoint_term", "pose_l2", "sequence_triples", "temporal_term", "torso_weights"]


def gmof(sq_residual: torch.Tensor, sigma: float) -> torch.Tensor:
    """Geman–McClure robust penalty ``σ² r² / (σ² + r²)`` of squared residuals ``r²``."""
    s2 = sigma * sigma
    return s2 * sq_residual / (s2 + sq_residual)


def keypoint_term(
    pred_px: torch.Tensor,
    target_px: torch.Tensor,
    confidence: torch.Tensor,
    scale_px: torch.Tensor,
    sigma: float,
) -> torch.Tensor:
    """Confidence-weighted robust reprojection error.

    Args:
        pred_px: (B,K,2) projected model keypoints, pixels.
        target_px: (B,K,2) observed keypoints, pixels (any value where confidence is 0).
        confidence: (B,K) in [0,1]; 0 drops the keypoint.
        scale_px: (B,) normaliser in pixels (the bbox size): residuals are divided by it.
        sigma: Geman–McClure scale in normalised units.

    Returns:
        (B,) ``Σ_k c_k ρ(|r_k|²) / σ² / Σ_k c_k`` (≈ mean squared normalised error / σ² for
        small errors); 0 for a sample without confident keypoints.
    """
    target = torch.where(confidence[..., None] > 0, target_px, pred_px.detach())
    r = (pred_px - target) / scale_px[:, None, None]
    rho = gmof((r * r).sum(-1), sigma) / (sigma * sigma)
    return (confidence * rho).sum(-1) / confidence.sum(-1).clamp_min(1e-9)


def pose_l2(pose_aa: torch.Tensor, joint_weights: torch.Tensor | None = None) -> torch.Tensor:
    """Squared norm of local axis-angle rotations (B,J,3) -> (B,), optionally per-joint weighted."""
    sq = (pose_aa * pose_aa).sum(-1)
    if joint_weights is not None:
        sq = sq * joint_weights
    return sq.sum(-1)


def sequence_triples(sequence_ids: torch.Tensor) -> torch.Tensor:
    """(T,3) row indices ``(a, b, c)`` of every three consecutive rows of one sequence.

    Args:
        sequence_ids: (N,) long, the sequence of each row; rows of a sequence are its frames
            in temporal order (rows of different sequences may interleave).
    """
    out = []
    for sid in torch.unique(sequence_ids).tolist():
        rows = torch.nonzero(sequence_ids == sid).flatten()
        if len(rows) >= 3:
            out.append(torch.stack([rows[:-2], rows[1:-1], rows[2:]], -1))
    if not out:
        return torch.zeros(0, 3, dtype=torch.long, device=sequence_ids.device)
    return torch.cat(out)


def temporal_term(points: torch.Tensor, triples: torch.Tensor) -> torch.Tensor:
    """Squared acceleration of 3D points over consecutive frames, assigned to the middle frame.

    Args:
        points: (N,K,3) e.g. joints, camera frame, metres.
        triples: (T,3) rows ``(a, b, c)`` of consecutive frames (:func:`sequence_triples`).

    Returns:
        (N,) per row ``mean_k |p_a - 2 p_b + p_c|²`` (m²) for the triples centred on it, 0
        elsewhere. A second difference, so steady motion costs nothing (a first difference
        would pull a walking subject back).
    """
    out = points.new_zeros(points.shape[0])
    if triples.numel() == 0:
        return out
    a, b, c = triples.unbind(-1)
    acc = points[a] - 2 * points[b] + points[c]
    return out.index_add(0, b, (acc * acc).sum(-1).mean(-1))


_TORSO = {
    "left_shoulder", "right_shoulder", "left_hip", "right_hip", "neck", "pelvis", "thorax",
    "mid_hip", "spine", "upper_neck", "neck_base", "left_front_top", "right_front_top",
    "left_rear_top", "right_rear_top", "withers", "tail_start", "throat", "left_ear_base",
    "right_ear_base", "left_eye", "right_eye", "nose", "left_ear", "right_ear", "head_top",
    "head", "chin",
}  # fmt: skip


def torso_weights(names: tuple[str, ...] | list[str]) -> torch.Tensor:
    """(K,) 1 for keypoints that move rigidly with the trunk and head, 0 for limb ends.

    The rigid stage fits orientation and translation to these only.
    """
    return torch.tensor([1.0 if n in _TORSO else 0.0 for n in names])
