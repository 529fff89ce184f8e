"""OpenPose JSON output: one file per image, ``people[*].pose_keypoints_2d``.

``pose_keypoints_2d`` (``pose_keypoints`` in OpenPose < 1.2) is flat ``[x, y, c] * 25`` in
BODY_25 order, pixel indices, ``c`` the detection score (0 with ``x = y = 0`` when not
detected; scores above 1 are clipped to 1). The image is the file whose stem is the JSON's stem
without OpenPose's ``_keypoints`` suffix, searched in ``images_dir`` or beside the JSON with
the usual image extensions. OpenPose states no image size (``image_size`` None) and no box
(``bbox`` from the detected keypoints). Layout ``body25`` unless ``layout=`` names another
layout of the same count.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from fitting.readers._parse import ReadContext, finish_keypoints, parse_rows
from fitting.readers.errors import AnnotationError, Source
from fitting.readers.images import find_image_by_stem
from fitting.readers.records import PIXEL_INDEX_OFFSET, Instance, bbox_from_keypoints

__all__ = ["looks_like_openpose", "parse_openpose"]

LAYOUT = "body25"
_KEYS = ("pose_keypoints_2d", "pose_keypoints")


def looks_like_openpose(data: Any) -> bool:
    """True for an object with a ``people`` list."""
    return isinstance(data, dict) and isinstance(data.get("people"), list)


def parse_openpose(data: dict, ctx: ReadContext) -> list[Instance]:
    """Instances of one parsed OpenPose JSON (bad people per ``ctx.policy``)."""
    from bodymodels.layouts import get_layout

    layout = ctx.layout or get_layout(LAYOUT)
    if layout.body_class != "human":
        raise AnnotationError(
            f"OpenPose files hold people; layout {layout.name!r} is {layout.body_class}",
            Source(ctx.path),
        )
    stem = ctx.path.stem
    if stem.endswith("_keypoints"):
        stem = stem[: -len("_keypoints")]
    folder = ctx.images_dir if ctx.images_dir is not None else ctx.path.parent
    found = find_image_by_stem(stem, folder)
    image_path = found if found is not None else folder / f"{stem}.jpg"
    out: list[Instance] = []
    for i, person in enumerate(data["people"]):
        src = Source(ctx.path, i, "people")
        with ctx.policy.guard(src):
            if not isinstance(person, dict):
                raise AnnotationError(f"person must be an object, got {type(person).__name__}")
            key = next((k for k in _KEYS if k in person), None)
            if key is None:
                raise AnnotationError("missing required field 'pose_keypoints_2d'")
            if not person[key]:
                raise AnnotationError(f"{key} is empty (OpenPose ran without the body model?)")
            rows = parse_rows(person[key], layout, (3,), flat=True, field=key)
            score = rows[:, 2]
            if np.any(~np.isfinite(score) | (score < 0)):
                k = int(np.flatnonzero(~np.isfinite(score) | (score < 0))[0])
                raise AnnotationError(
                    f"keypoint {k} ({layout.names[k]}): score {score[k]:g} is not in [0, 1]"
                )
            conf = np.minimum(score, 1.0)
            kp, conf = finish_keypoints(rows[:, :2], conf, layout, PIXEL_INDEX_OFFSET)
            label = ctx.label(["person"], layout)
            notes = (
                ()
                if found is not None
                else (f"no image named {stem}.* found in {folder}; assumed {image_path.name}",)
            )
            meta = {"bbox_source": "keypoints", "person_id": person.get("person_id")}
            out.append(
                Instance(
                    id=f"{stem}_{i}",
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
                    notes=notes,
                    meta=meta,
                )
            )
    return out
