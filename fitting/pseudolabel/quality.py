"""Accept/reject decision of one pseudo-label from its quality record.

A label is accepted when its fit succeeded and every threshold of
:class:`~fitting.pseudolabel.config.QualityThresholds` holds; the reason of a rejection lists
every failed test (``"; "``-separated), e.g. ``"kp_err_norm 0.081 > 0.05; iou 0.41 < 0.6"``.
"""

from __future__ import annotations

import math
from functools import lru_cache

from fitting.pseudolabel.config import QualityThresholds

__all__ = ["QUALITY_FIELDS", "decide", "shape_energy_limit"]

#: Per-label quality fields (floats; NaN where unknown) stored in shards and the manifest.
QUALITY_FIELDS = (
    "kp_err_px",
    "kp_err_norm",
    "iou",
    "shape_energy",
    "shape_mahalanobis",
    "pose_energy",
    "limit_energy",
    "loss",
    "disagreement",
    "visible_keypoints",
    "iterations",
    "hypothesis",
    "converged",
    "has_mask",
    "limit_violations",
    "limit_worst_deg",
    "spine_lateral_deg",
    "spine_torsion_deg",
    "paw_plane_pct",
    "ground_elevation_deg",
)


#: Postures whose paws are not on the ground (the ground-elevation tests skip them).
LYING_ON_SIDE = ("lie_lateral",)


@lru_cache(maxsize=64)
def shape_energy_limit(num_betas: int, quantile: float = 0.999) -> float:
    """Chi-square ``quantile`` with ``num_betas`` degrees of freedom (default energy limit)."""
    from scipy.stats import chi2

    return float(chi2.ppf(quantile, max(1, int(num_betas))))


def _finite(v) -> bool:
    return v is not None and isinstance(v, int | float) and math.isfinite(v)


def decide(
    status: str, fit_reason: str, quality: dict, num_betas: int, th: QualityThresholds
) -> tuple[bool, str]:
    """(accepted, reason) of one label.

    Args:
        status: ``"ok"`` or ``"failed"`` (the fitter's status).
        fit_reason: the fitter's reason for a failure.
        quality: the label's quality fields (:data:`QUALITY_FIELDS`).
        num_betas: ``S`` of the label's model (for the default shape-energy limit).
        th: thresholds.
    """
    if status != "ok":
        return False, f"fit failed: {fit_reason}" if fit_reason else "fit failed"
    why = []
    nvis = quality.get("visible_keypoints")
    if _finite(nvis) and nvis < th.min_visible_keypoints:
        why.append(f"visible keypoints {int(nvis)} < {th.min_visible_keypoints}")
    err = quality.get("kp_err_norm")
    if not _finite(err):
        why.append("keypoint error unknown")
    elif err > th.max_kp_err_norm:
        why.append(f"kp_err_norm {err:.3g} > {th.max_kp_err_norm:g}")
    if quality.get("has_mask"):
        iou = quality.get("iou")
        if not _finite(iou) or iou < th.min_iou:
            why.append(f"iou {iou if _finite(iou) else float('nan'):.3g} < {th.min_iou:g}")
    limit = (
        th.max_shape_energy if th.max_shape_energy is not None else shape_energy_limit(num_betas)
    )
    # the distance from the class as a whole (chi-square for its members, also with a mixture
    # prior); records without it (a shape prior-less fit, older shards) fall back to the energy
    name, e = "shape_mahalanobis", quality.get("shape_mahalanobis")
    if not _finite(e):
        name, e = "shape_energy", quality.get("shape_energy")
    if _finite(e) and e > limit:
        why.append(f"{name} {e:.3g} > {limit:.3g}")
    d = quality.get("disagreement")
    if th.max_disagreement is not None and _finite(d) and d > th.max_disagreement:
        why.append(f"disagreement {d:.3g} > {th.max_disagreement:g}")
    why += _plausibility(quality, th)
    return (not why), "; ".join(why)


def _plausibility(quality: dict, th: QualityThresholds) -> list[str]:
    """Failed plausibility tests of a label of one of ``th.plausibility_classes``."""
    classes = {c.strip() for c in th.plausibility_classes.split(",") if c.strip()}
    if quality.get("body_class") not in classes:
        return []
    tests = [
        ("limit_worst_deg", th.max_limit_violation_deg),
        ("spine_lateral_deg", th.max_spine_lateral_deg),
        ("spine_torsion_deg", th.max_spine_torsion_deg),
    ]
    if quality.get("posture", "") in ("", "stand"):
        tests.append(("paw_plane_pct", th.max_paw_plane_pct))
    lows = []
    if quality.get("posture", "") not in LYING_ON_SIDE:
        tests.append(("ground_elevation_deg", th.max_ground_elevation_deg))
        lows.append(("ground_elevation_deg", th.min_ground_elevation_deg))
    why = []
    for name, limit in tests:
        v = quality.get(name)
        if limit is not None and _finite(v) and v > limit:
            why.append(f"{name} {v:.3g} > {limit:g}")
    for name, limit in lows:
        v = quality.get(name)
        if limit is not None and _finite(v) and v < limit:
            why.append(f"{name} {v:.3g} < {limit:g}")
    return why
