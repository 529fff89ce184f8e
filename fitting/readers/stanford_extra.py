"""StanfordExtra (dogs): a JSON list of records, one per image.

Record fields: ``img_path`` (relative to the images folder), ``img_width``, ``img_height``,
``joints`` (24 rows ``[x, y, visible]``, pixel indices; rows 20-23 are Animal-Pose-only and
zero), ``img_bbox`` (x, y, w, h), ``seg`` (COCO compressed RLE string of the image size),
``is_multiple_dogs``. Layout ``stanford_extra24``; class dog.
"""

from __future__ import annotations

from pathlib import PurePosixPath
from typing import Any

import numpy as np

from fitting.readers._parse import (
    ReadContext,
    finish_keypoints,
    parse_bbox,
    parse_image_size,
    parse_rows,
)
from fitting.readers.errors import AnnotationError, Source
from fitting.readers.masks import rle_mask
from fitting.readers.records import (
    PIXEL_INDEX_OFFSET,
    Instance,
    bbox_from_keypoints,
    mark_out_of_image,
)

__all__ = ["looks_like_stanford_extra", "parse_stanford_extra"]

LAYOUT = "stanford_extra24"


def looks_like_stanford_extra(data: Any) -> bool:
    """True for a list whose first record has ``img_path`` and ``joints``."""
    return (
        isinstance(data, list)
        and bool(data)
        and isinstance(data[0], dict)
        and "img_path" in data[0]
        and "joints" in data[0]
    )


def parse_stanford_extra(data: list, ctx: ReadContext) -> list[Instance]:
    """Instances of a parsed StanfordExtra JSON list (bad records per ``ctx.policy``)."""
    layout = ctx.fixed_layout(LAYOUT)
    out: list[Instance] = []
    per_image: dict[str, int] = {}
    for i, rec in enumerate(data):
        name = rec.get("img_path") if isinstance(rec, dict) else None
        src = Source(ctx.path, i, None, f"img_path {name}" if isinstance(name, str) else None)
        with ctx.policy.guard(src):
            if not isinstance(rec, dict):
                raise AnnotationError(f"record must be an object, got {type(rec).__name__}")
            for key in ("img_path", "joints"):
                if key not in rec:
                    raise AnnotationError(f"missing required field {key!r}")
            image_path = ctx.image_path(rec["img_path"])
            size = None
            if "img_height" in rec or "img_width" in rec:
                size = parse_image_size(
                    rec.get("img_height"), rec.get("img_width"), "img_height/img_width"
                )
            rows = parse_rows(rec["joints"], layout, (3,), flat=False, field="joints")
            flags = rows[:, 2]
            if np.any(~np.isfinite(flags) | (flags < 0)):
                k = int(np.flatnonzero(~np.isfinite(flags) | (flags < 0))[0])
                raise AnnotationError(
                    f"keypoint {k} ({layout.names[k]}): visible flag {flags[k]:g} is not 0 or 1"
                )
            conf = (flags > 0).astype(np.float64)
            kp, conf = finish_keypoints(rows[:, :2], conf, layout, PIXEL_INDEX_OFFSET)
            conf, notes = mark_out_of_image(kp, conf, size, layout.names)
            mask = None
            if rec.get("seg") not in (None, ""):
                if size is None:
                    raise AnnotationError("'seg' needs img_height and img_width")
                mask = rle_mask(rec["seg"], size, src)
            if rec.get("img_bbox") is not None:
                bbox, bbox_source = parse_bbox(rec["img_bbox"], "img_bbox"), "annotation"
            elif mask is not None:
                bbox, bbox_source = mask.bbox(), "mask"
            else:
                bbox, bbox_source = bbox_from_keypoints(kp, conf), "keypoints"
            label = ctx.label(["dog"], layout)
            stem = image_path.stem
            n = per_image.get(stem, 0)
            per_image[stem] = n + 1
            folder = PurePosixPath(str(rec["img_path"]).replace("\\", "/")).parent.name
            meta = {
                "bbox_source": bbox_source,
                "is_multiple_dogs": bool(rec.get("is_multiple_dogs", False)),
            }
            if "-" in folder:  # "n02087394-Rhodesian_ridgeback"
                meta["breed"] = folder.split("-", 1)[1]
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
                    image_size=size,
                    bbox=bbox,
                    mask=mask,
                    notes=tuple(notes),
                    meta=meta,
                )
            )
    return out
