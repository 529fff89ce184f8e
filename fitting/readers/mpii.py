"""MPII Human Pose in the JSON form mmpose and HRNet ship (a list, one record per person).

Record fields: ``image`` (file name), ``joints`` (16 rows ``[x, y]``, MATLAB 1-based pixel
indices, ``[-1, -1]`` when unlabelled), ``joints_vis`` (16 flags, 1 = labelled), ``center``
(1-based) and ``scale`` (person height / 200 px). Layout ``mpii16``; class human. MPII gives
no image size and no person box: ``image_size`` is None and ``bbox`` is the tight box of the
labelled joints (``meta["bbox_source"] == "keypoints"``); ``center`` (image frame) and
``scale`` are kept in ``meta``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from fitting.readers._parse import ReadContext, finish_keypoints, parse_rows
from fitting.readers.errors import AnnotationError, Source
from fitting.readers.records import PIXEL_INDEX_OFFSET, Instance, bbox_from_keypoints

__all__ = ["MPII_OFFSET", "looks_like_mpii", "parse_mpii"]

LAYOUT = "mpii16"
MPII_OFFSET = PIXEL_INDEX_OFFSET - 1.0
"""Added to MPII's 1-based pixel indices to get the image frame (-0.5)."""


def looks_like_mpii(data: Any) -> bool:
    """True for a list whose first record has ``image`` and ``joints``/``joints_vis``."""
    return (
        isinstance(data, list)
        and bool(data)
        and isinstance(data[0], dict)
        and "image" in data[0]
        and ("joints" in data[0] or "joints_vis" in data[0])
    )


def parse_mpii(data: list, ctx: ReadContext) -> list[Instance]:
    """Instances of a parsed MPII JSON list (bad records per ``ctx.policy``)."""
    layout = ctx.fixed_layout(LAYOUT)
    out: list[Instance] = []
    per_image: dict[str, int] = {}
    for i, rec in enumerate(data):
        name = rec.get("image") if isinstance(rec, dict) else None
        src = Source(ctx.path, i, None, f"image {name}" if isinstance(name, str) else None)
        with ctx.policy.guard(src):
            if not isinstance(rec, dict):
                raise AnnotationError(f"record must be an object, got {type(rec).__name__}")
            if "image" not in rec:
                raise AnnotationError("missing required field 'image'")
            if "joints" not in rec:
                raise AnnotationError(
                    "missing required field 'joints' (MPII test-split records carry no joints)"
                )
            image_path = ctx.image_path(rec["image"])
            rows = parse_rows(rec["joints"], layout, (2,), flat=False, field="joints")
            if "joints_vis" in rec:
                vis = parse_rows(
                    [[v] for v in rec["joints_vis"]]
                    if isinstance(rec["joints_vis"], list)
                    else rec["joints_vis"],
                    layout,
                    (1,),
                    flat=False,
                    field="joints_vis",
                )[:, 0]
                if np.any(~np.isin(vis, (0.0, 1.0))):
                    k = int(np.flatnonzero(~np.isin(vis, (0.0, 1.0)))[0])
                    raise AnnotationError(
                        f"keypoint {k} ({layout.names[k]}): joints_vis {vis[k]:g} is not 0 or 1"
                    )
            else:  # no flags: labelled where the joint is not MPII's [-1, -1] placeholder
                vis = (np.isfinite(rows).all(1) & (rows > 0).any(1)).astype(np.float64)
            kp, conf = finish_keypoints(rows, vis.astype(np.float64), layout, MPII_OFFSET)
            meta: dict[str, Any] = {"bbox_source": "keypoints"}
            center = rec.get("center")
            if (
                isinstance(center, list)
                and len(center) == 2
                and all(isinstance(v, int | float) for v in center)
            ):
                meta["center"] = (float(center[0]) + MPII_OFFSET, float(center[1]) + MPII_OFFSET)
            if isinstance(rec.get("scale"), int | float):
                meta["scale"] = float(rec["scale"])
            label = ctx.label(["person"], layout)
            stem = image_path.stem
            n = per_image.get(stem, 0)
            per_image[stem] = n + 1
            out.append(
                Instance(
                    id=f"{stem}_{n}",
                    image_path=image_path,
                    layout=layout.name,
                    keypoints=kp,
                    confidence=conf,
                    body_class=label.body_class,
                    family=label.family,
                    family_assumed=label.assumed,
                    source=src,
                    image_size=None,
                    bbox=bbox_from_keypoints(kp, conf),
                    meta=meta,
                )
            )
    return out
