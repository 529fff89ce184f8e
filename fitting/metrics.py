"""Evaluation metrics: 2D keypoint PCK and pixel error, silhouette IoU, (PA-)MPJPE / (PA-)MPVPE.

Every function is pure, batched over a leading dimension ``B`` and returns one value per sample
(shape ``(B,)``) so that callers can aggregate over a data set as they like; the usual data-set
number is ``torch.nanmean`` over all samples (what WLDO's evaluation does with ``np.nanmean``),
which skips the samples for which a metric is undefined (``NaN``).

Conventions
-----------
- 2D keypoints are in pixels, ``(x, y)`` with x right and y down (the convention of
  :mod:`fitting.render`); any consistent pixel frame works since only distances are used.
- 3D joints and vertices are in metres (any unit works; the errors come back in the input unit).
- ``visible`` masks are ``(B, K)`` and may be bool or numeric (``> 0`` means visible). A keypoint
  whose ground truth is not finite is treated as invisible, so invisible slots may hold ``NaN``
  or garbage without affecting anything. A visible keypoint with a non-finite *prediction*
  counts as a miss for PCK and makes the distance-based errors ``NaN`` (a broken prediction
  should not be hidden).
- Integer inputs are computed in float32; float32/float64 inputs keep their dtype, except that
  the Procrustes solve always runs in float64 (cheap: it is a 3x3 problem) and is cast back.

PCK (percentage of correct keypoints)
-------------------------------------
A visible keypoint is correct when its distance to the ground truth is *strictly below*
``threshold * norm`` (WLDO's test is ``dist / sqrt(area) < thresh``). Two normalisations:

- :func:`pck_norm_mask_area`: ``sqrt(ground-truth mask area in pixels)``; WLDO's
  StanfordExtra / Animal Pose PCK@0.15 is ``pck(..., threshold=0.15, norm=sqrt(area))``.
- :func:`pck_norm_bbox`: ``max(w, h)`` of the ground-truth box (the default, as in mmpose's
  bbox-normalised PCK) or, with ``kind="diagonal"``, its diagonal ``sqrt(w^2 + h^2)``.

Per-part breakdowns use :func:`pck_by_group` with index groups; :func:`keypoint_groups`
resolves WLDO's named groups (legs, tail, ears, face: :data:`WLDO_KEYPOINT_GROUPS`) in any
registered keypoint layout.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Literal

import torch

from bodymodels.layouts import get_layout

__all__ = [
    "WLDO_KEYPOINT_GROUPS",
    "keypoint_error_px",
    "keypoint_groups",
    "mask_iou",
    "mpjpe",
    "mpvpe",
    "pa_mpjpe",
    "pa_mpvpe",
    "pck",
    "pck_by_group",
    "pck_norm_bbox",
    "pck_norm_mask_area",
    "procrustes_align",
    "procrustes_transform",
]

#: WLDO's per-part PCK groups (``KEYPOINT_GROUPS`` in its ``global_utils/config.py``), written
#: with DeMR keypoint names so they resolve in any layout. On ``stanford_extra24`` they are
#: legs ``0-11``, tail ``12, 13``, ears ``14, 15, 18, 19``, face ``16, 17`` -- WLDO's indices.
#: Eyes, withers and throat are in no group (StanfordExtra does not label them).
WLDO_KEYPOINT_GROUPS: dict[str, tuple[str, ...]] = {
    "legs": (
        "left_front_paw", "left_front_knee", "left_front_top",
        "left_rear_paw", "left_rear_knee", "left_rear_top",
        "right_front_paw", "right_front_knee", "right_front_top",
        "right_rear_paw", "right_rear_knee", "right_rear_top",
    ),
    "tail": ("tail_start", "tail_end"),
    "ears": ("left_ear_base", "right_ear_base", "left_ear_tip", "right_ear_tip"),
    "face": ("nose", "chin"),
}  # fmt: skip


# --------------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------------
def _as_float(x: torch.Tensor) -> torch.Tensor:
    x = torch.as_tensor(x)
    return x if x.is_floating_point() else x.to(torch.float32)


def _common_float(*xs: torch.Tensor) -> list[torch.Tensor]:
    xs = [_as_float(x) for x in xs]
    dtype = xs[0].dtype
    for x in xs[1:]:
        dtype = torch.promote_types(dtype, x.dtype)
    return [x.to(dtype) for x in xs]


def _check_points(pred: torch.Tensor, gt: torch.Tensor, dims: tuple[int, ...], what: str) -> None:
    if pred.ndim != 3 or gt.ndim != 3 or pred.shape != gt.shape or pred.shape[-1] not in dims:
        want = " or ".join(f"(B, N, {d})" for d in dims)
        raise ValueError(
            f"{what}: pred and gt must both be {want} with equal shapes; "
            f"got {tuple(pred.shape)} and {tuple(gt.shape)}"
        )


def _valid_mask(visible: torch.Tensor | None, gt: torch.Tensor, what: str) -> torch.Tensor:
    """(B, N) bool: visible and ground truth finite."""
    finite = torch.isfinite(gt).all(dim=-1)
    if visible is None:
        return finite
    visible = torch.as_tensor(visible, device=gt.device)
    if visible.shape != gt.shape[:2]:
        raise ValueError(
            f"{what}: visible must be (B, N) = {tuple(gt.shape[:2])}; got {tuple(visible.shape)}"
        )
    vis = visible if visible.dtype == torch.bool else visible > 0
    return vis & finite


def _distances(pred: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """(B, N) Euclidean distances, 0 where not valid (NaN-free and gradient-safe there)."""
    diff = torch.where(valid[..., None], pred - torch.where(valid[..., None], gt, 0.0), 0.0)
    return torch.linalg.vector_norm(diff, dim=-1)


def _masked_mean_distance(
    pred: torch.Tensor, gt: torch.Tensor, visible: torch.Tensor | None, what: str
) -> torch.Tensor:
    valid = _valid_mask(visible, gt, what)
    dist = _distances(pred, gt, valid)
    n = valid.sum(dim=-1)
    total = dist.sum(dim=-1)
    return torch.where(n > 0, total / n.clamp(min=1).to(total.dtype), math.nan)


# --------------------------------------------------------------------------------------------
# 2D keypoints
# --------------------------------------------------------------------------------------------
def _pck_hits(
    pred: torch.Tensor,
    gt: torch.Tensor,
    visible: torch.Tensor,
    threshold: float,
    norm: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.dtype]:
    """(hits (B,K) bool, valid (B,K) bool, norm_ok (B,) bool, float dtype of the inputs)."""
    pred, gt, norm = _common_float(pred, gt, norm)
    _check_points(pred, gt, (2,), "pck")
    if norm.shape != pred.shape[:1]:
        raise ValueError(f"pck: norm must be (B,) = ({pred.shape[0]},); got {tuple(norm.shape)}")
    try:
        thr = float(threshold)
    except (TypeError, ValueError):
        thr = math.nan
    if not (math.isfinite(thr) and thr > 0):
        raise ValueError(f"pck: threshold must be a positive finite number; got {threshold!r}")
    valid = _valid_mask(visible, gt, "pck")
    dist = torch.linalg.vector_norm(pred - gt, dim=-1)  # NaN pred -> NaN -> comparison False
    norm_ok = torch.isfinite(norm) & (norm > 0)
    hits = valid & (dist < thr * norm[:, None])
    return hits, valid, norm_ok, pred.dtype


def pck(
    pred: torch.Tensor,
    gt: torch.Tensor,
    visible: torch.Tensor,
    threshold: float,
    norm: torch.Tensor,
) -> torch.Tensor:
    """Fraction of visible keypoints predicted within ``threshold * norm`` pixels, per sample.

    Args:
        pred: ``(B, K, 2)`` predicted keypoints, pixels.
        gt: ``(B, K, 2)`` ground-truth keypoints, pixels (non-finite entries count as invisible).
        visible: ``(B, K)`` bool (or numeric, ``> 0`` = visible) ground-truth visibility.
        threshold: relative threshold, e.g. ``0.15`` for PCK@0.15.
        norm: ``(B,)`` per-sample normalising length in pixels, e.g. from
            :func:`pck_norm_mask_area` or :func:`pck_norm_bbox`.

    Returns:
        ``(B,)`` PCK in ``[0, 1]``: hits / visible, where a hit is ``dist < threshold * norm``
        (strict). ``NaN`` for a sample with no visible keypoint or whose ``norm`` is not a
        positive finite number (e.g. an empty mask).
    """
    hits, valid, norm_ok, dtype = _pck_hits(pred, gt, visible, threshold, norm)
    n = valid.sum(dim=-1)
    frac = hits.sum(dim=-1).to(dtype) / n.clamp(min=1).to(dtype)
    return torch.where((n > 0) & norm_ok, frac, math.nan)


def pck_by_group(
    pred: torch.Tensor,
    gt: torch.Tensor,
    visible: torch.Tensor,
    threshold: float,
    norm: torch.Tensor,
    groups: Mapping[str, Sequence[int]],
) -> dict[str, torch.Tensor]:
    """PCK restricted to each named group of keypoint indices.

    Args:
        pred, gt, visible, threshold, norm: as in :func:`pck` (``(B,K,2)`` px, ``(B,K,2)`` px,
            ``(B,K)``, float, ``(B,)`` px).
        groups: name -> 0-based keypoint indices into ``K``, e.g. from :func:`keypoint_groups`.

    Returns:
        name -> ``(B,)`` PCK over that group's visible keypoints (``NaN`` where a sample has no
        visible keypoint in the group, as WLDO's per-part numbers, which it ``nanmean``-s).
    """
    pred, gt, visible = torch.as_tensor(pred), torch.as_tensor(gt), torch.as_tensor(visible)
    if gt.ndim != 3:
        raise ValueError(f"pck_by_group: gt must be (B, K, 2); got {tuple(gt.shape)}")
    if visible.shape != gt.shape[:2]:
        raise ValueError(
            f"pck_by_group: visible must be {tuple(gt.shape[:2])}; got {tuple(visible.shape)}"
        )
    num_k = gt.shape[1]
    out: dict[str, torch.Tensor] = {}
    for name, idx in groups.items():
        idx = [int(i) for i in idx]
        if not idx:
            raise ValueError(f"pck_by_group: group {name!r} is empty")
        bad = [i for i in idx if not 0 <= i < num_k]
        if bad:
            raise ValueError(f"pck_by_group: group {name!r} has indices {bad} outside [0, {num_k})")
        sel = torch.tensor(idx, dtype=torch.long, device=gt.device)
        out[name] = pck(pred[:, sel], gt[:, sel], visible[:, sel], threshold, norm)
    return out


def keypoint_groups(
    layout: str,
    groups: Mapping[str, Sequence[str]] = WLDO_KEYPOINT_GROUPS,
) -> dict[str, list[int]]:
    """Resolve named keypoint groups to indices of a registered layout.

    Args:
        layout: layout name from :mod:`bodymodels.layouts`, e.g. ``"stanford_extra24"``.
        groups: group name -> keypoint names; defaults to WLDO's legs / tail / ears / face.

    Returns:
        group name -> 0-based indices in the layout (in the order the names are listed). Names
        the layout lacks are skipped (e.g. ``animal_pose20`` has no ``tail_end`` or ear tips);
        a group none of whose names exist is left out.
    """
    lay = get_layout(layout)
    out: dict[str, list[int]] = {}
    for name, members in groups.items():
        idx = [lay.names.index(m) for m in members if m in lay.names]
        if idx:
            out[name] = idx
    return out


def pck_norm_mask_area(mask_or_areas: torch.Tensor) -> torch.Tensor:
    """WLDO's PCK normalisation: the square root of the ground-truth mask area.

    Args:
        mask_or_areas: either ``(B, H, W)`` ground-truth masks (bool, or numeric: the area is
            the sum of the values, i.e. the pixel count for a 0/1 mask), or ``(B,)`` areas in
            square pixels.

    Returns:
        ``(B,)`` ``sqrt(area)`` in pixels (0 for an empty mask, which makes :func:`pck` NaN).
    """
    x = torch.as_tensor(mask_or_areas)
    if x.ndim == 3:
        area = x.flatten(1).to(torch.float64 if x.dtype == torch.float64 else torch.float32)
        area = area.sum(dim=-1)
    elif x.ndim == 1:
        area = _as_float(x)
    else:
        raise ValueError(
            f"pck_norm_mask_area: expected (B, H, W) masks or (B,) areas; got {tuple(x.shape)}"
        )
    if (area < 0).any():
        raise ValueError("pck_norm_mask_area: areas must be non-negative")
    return area.sqrt()


def pck_norm_bbox(
    bbox: torch.Tensor, kind: Literal["max_side", "diagonal"] = "max_side"
) -> torch.Tensor:
    """PCK normalisation from ground-truth boxes.

    Args:
        bbox: ``(B, 4)`` boxes ``(x, y, w, h)`` in pixels (COCO ``xywh``; only ``w, h`` are used).
        kind: ``"max_side"`` (default) -> ``max(w, h)``; ``"diagonal"`` -> ``sqrt(w^2 + h^2)``.

    Returns:
        ``(B,)`` normalising length in pixels.
    """
    b = _as_float(torch.as_tensor(bbox))
    if b.ndim != 2 or b.shape[-1] != 4:
        raise ValueError(f"pck_norm_bbox: bbox must be (B, 4) xywh; got {tuple(b.shape)}")
    w, h = b[:, 2], b[:, 3]
    if kind == "max_side":
        return torch.maximum(w, h)
    if kind == "diagonal":
        return torch.hypot(w, h)
    raise ValueError(f"pck_norm_bbox: kind must be 'max_side' or 'diagonal'; got {kind!r}")


def keypoint_error_px(
    pred: torch.Tensor, gt: torch.Tensor, visible: torch.Tensor | None = None
) -> torch.Tensor:
    """Mean Euclidean pixel error over the visible keypoints, per sample.

    Args:
        pred: ``(B, K, 2)`` predicted keypoints, pixels.
        gt: ``(B, K, 2)`` ground-truth keypoints, pixels (non-finite entries count as invisible).
        visible: optional ``(B, K)`` visibility (bool or ``> 0``); ``None`` = all finite gt.

    Returns:
        ``(B,)`` mean error in pixels; ``NaN`` for a sample with no visible keypoint.
    """
    pred, gt = _common_float(pred, gt)
    _check_points(pred, gt, (2,), "keypoint_error_px")
    return _masked_mean_distance(pred, gt, visible, "keypoint_error_px")


# --------------------------------------------------------------------------------------------
# silhouettes
# --------------------------------------------------------------------------------------------
def mask_iou(
    pred: torch.Tensor,
    gt: torch.Tensor,
    threshold: float = 0.5,
    valid: torch.Tensor | None = None,
) -> torch.Tensor:
    """Intersection over union of binary masks, per sample.

    Args:
        pred: ``(B, H, W)`` predicted mask: bool, or probabilities / soft silhouette, binarised
            as ``pred >= threshold`` (NaN -> background).
        gt: ``(B, H, W)`` ground-truth mask: bool, or numeric binarised as ``gt >= 0.5``.
        threshold: binarisation threshold for a non-bool ``pred``.
        valid: optional ``(B, H, W)`` bool; pixels where it is False are ignored (e.g. outside
            the original image after padding, where the ground truth is unknown -- WLDO's
            image-border mask does the same).

    Returns:
        ``(B,)`` IoU in ``[0, 1]``. When prediction and ground truth are both empty (over the
        valid pixels) the IoU is defined as ``1.0``: the prediction is exactly right.
    """
    p, g = torch.as_tensor(pred), torch.as_tensor(gt)
    if p.ndim != 3 or p.shape != g.shape:
        raise ValueError(
            f"mask_iou: pred and gt must both be (B, H, W); got {tuple(p.shape)}, {tuple(g.shape)}"
        )
    pb = p if p.dtype == torch.bool else p >= threshold
    gb = g if g.dtype == torch.bool else g >= 0.5
    if valid is not None:
        v = torch.as_tensor(valid, device=p.device)
        if v.shape != p.shape:
            raise ValueError(f"mask_iou: valid must be {tuple(p.shape)}; got {tuple(v.shape)}")
        v = v if v.dtype == torch.bool else v > 0
        pb, gb = pb & v, gb & v
    inter = (pb & gb).flatten(1).sum(dim=-1)
    union = (pb | gb).flatten(1).sum(dim=-1)
    dtype = p.dtype if p.dtype in (torch.float32, torch.float64) else torch.float32
    iou = inter.to(dtype) / union.clamp(min=1).to(dtype)
    return torch.where(union > 0, iou, torch.ones_like(iou))


# --------------------------------------------------------------------------------------------
# 3D joints / vertices
# --------------------------------------------------------------------------------------------
def mpjpe(
    pred: torch.Tensor, gt: torch.Tensor, visible: torch.Tensor | None = None
) -> torch.Tensor:
    """Mean per-joint position error, per sample (no alignment is applied).

    Args:
        pred: ``(B, J, 3)`` predicted joints, metres, in the same frame as ``gt`` (root-centre
            both first if the protocol asks for it).
        gt: ``(B, J, 3)`` ground-truth joints, metres (non-finite entries count as invisible).
        visible: optional ``(B, J)`` mask (bool or ``> 0``) of joints to average over.

    Returns:
        ``(B,)`` mean Euclidean distance in metres; ``NaN`` where no joint is valid.
    """
    pred, gt = _common_float(pred, gt)
    _check_points(pred, gt, (3,), "mpjpe")
    return _masked_mean_distance(pred, gt, visible, "mpjpe")


def mpvpe(
    pred: torch.Tensor, gt: torch.Tensor, visible: torch.Tensor | None = None
) -> torch.Tensor:
    """Mean per-vertex position error: :func:`mpjpe` on ``(B, V, 3)`` vertices, metres."""
    pred, gt = _common_float(pred, gt)
    _check_points(pred, gt, (3,), "mpvpe")
    return _masked_mean_distance(pred, gt, visible, "mpvpe")


def procrustes_transform(
    pred: torch.Tensor, gt: torch.Tensor, visible: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Least-squares similarity transform taking ``pred`` onto ``gt`` (Umeyama, proper rotation).

    Minimises ``sum_i ||s R p_i + t - g_i||^2`` over the valid points with ``R`` in SO(3)
    (``det R = +1``: a mirror-image prediction is *not* reflected back), ``s >= 0`` and ``t``.

    Args:
        pred: ``(B, N, 3)`` points to align, metres.
        gt: ``(B, N, 3)`` target points, metres (non-finite entries count as invisible).
        visible: optional ``(B, N)`` mask of the points that define the fit.

    Returns:
        ``(scale (B,), rotation (B, 3, 3), translation (B, 3))`` in the input float dtype, such
        that the aligned points are ``scale * pred @ rotation.T + translation``. A sample with no
        valid point gets ``NaN`` everywhere; a sample whose valid predictions coincide (zero
        spread) gets scale 0, i.e. every point maps to the ground-truth centroid.
    """
    pred, gt = _common_float(pred, gt)
    _check_points(pred, gt, (3,), "procrustes_transform")
    out_dtype = pred.dtype
    valid = _valid_mask(visible, gt, "procrustes_transform")
    w = valid.to(torch.float64)[..., None]  # (B, N, 1)
    x = torch.where(valid[..., None], pred, 0.0).to(torch.float64)
    y = torch.where(valid[..., None], gt, 0.0).to(torch.float64)
    n = w.sum(dim=1)  # (B, 1)
    n_safe = n.clamp(min=1.0)
    mu_x = (w * x).sum(dim=1) / n_safe  # (B, 3)
    mu_y = (w * y).sum(dim=1) / n_safe
    xc = (x - mu_x[:, None]) * w
    yc = (y - mu_y[:, None]) * w
    cov = yc.transpose(1, 2) @ xc  # (B, 3, 3) = sum_i y_i x_i^T
    u, sv, vh = torch.linalg.svd(cov)
    sign = torch.sign(torch.linalg.det(u @ vh))
    sign = torch.where(sign == 0, torch.ones_like(sign), sign)
    d = torch.ones_like(sv)
    d[:, 2] = sign
    rot = u @ torch.diag_embed(d) @ vh
    var_x = (xc * xc).sum(dim=(1, 2))
    scale = torch.where(var_x > 0, (sv * d).sum(dim=-1) / var_x.clamp(min=1e-300), 0.0)
    trans = mu_y - scale[:, None] * (rot @ mu_x[..., None])[..., 0]
    empty = n[:, 0] == 0
    scale = torch.where(empty, math.nan, scale)
    rot = torch.where(empty[:, None, None], math.nan, rot)
    trans = torch.where(empty[:, None], math.nan, trans)
    return scale.to(out_dtype), rot.to(out_dtype), trans.to(out_dtype)


def procrustes_align(
    pred: torch.Tensor, gt: torch.Tensor, visible: torch.Tensor | None = None
) -> torch.Tensor:
    """``pred`` moved by the best similarity onto ``gt`` (see :func:`procrustes_transform`).

    Args:
        pred: ``(B, N, 3)`` points, metres.
        gt: ``(B, N, 3)`` target points, metres.
        visible: optional ``(B, N)`` mask of the points that define the fit; *all* points of
            ``pred`` are transformed and returned.

    Returns:
        ``(B, N, 3)`` aligned prediction in the frame of ``gt`` (float64 solve, input dtype out).
    """
    pred, gt = _common_float(pred, gt)
    scale, rot, trans = procrustes_transform(pred, gt, visible)
    s, r, t = scale.to(torch.float64), rot.to(torch.float64), trans.to(torch.float64)
    aligned = s[:, None, None] * (pred.to(torch.float64) @ r.transpose(1, 2)) + t[:, None]
    return aligned.to(pred.dtype)


def pa_mpjpe(
    pred: torch.Tensor, gt: torch.Tensor, visible: torch.Tensor | None = None
) -> torch.Tensor:
    """Procrustes-aligned MPJPE: :func:`mpjpe` after :func:`procrustes_align` on the valid joints.

    Args:
        pred: ``(B, J, 3)`` predicted joints, metres.
        gt: ``(B, J, 3)`` ground-truth joints, metres.
        visible: optional ``(B, J)`` mask; used both for the alignment and for the average.

    Returns:
        ``(B,)`` metres; invariant to any rotation, uniform scaling and translation of ``pred``.
    """
    return mpjpe(procrustes_align(pred, gt, visible), gt, visible)


def pa_mpvpe(
    pred: torch.Tensor, gt: torch.Tensor, visible: torch.Tensor | None = None
) -> torch.Tensor:
    """Procrustes-aligned MPVPE on ``(B, V, 3)`` vertices (metres), aligned on the vertices."""
    return mpvpe(procrustes_align(pred, gt, visible), gt, visible)
