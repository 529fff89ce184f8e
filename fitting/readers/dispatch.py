"""``read_annotations``: one entry point for every supported annotation format."""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, Literal, overload

from bodymodels.layouts import KeypointLayout
from fitting.readers._parse import ReadContext, load_json, parse_layout_arg
from fitting.readers.classes import DEFAULT_FAMILY, ClassResolver
from fitting.readers.coco import looks_like_coco, parse_coco
from fitting.readers.errors import AnnotationError, ErrorPolicy, Failure, Source
from fitting.readers.mpii import looks_like_mpii, parse_mpii
from fitting.readers.openpose import looks_like_openpose, parse_openpose
from fitting.readers.records import Instance
from fitting.readers.simple_json import looks_like_simple, parse_simple
from fitting.readers.stanford_extra import looks_like_stanford_extra, parse_stanford_extra

__all__ = ["FORMATS", "detect_format", "read_annotations"]

logger = logging.getLogger("fitting.readers")

_Parser = Callable[[Any, ReadContext], list[Instance]]
# Detection order matters only for odd files that would match two tests.
FORMATS: dict[str, tuple[Callable[[Any], bool], _Parser]] = {
    "openpose": (looks_like_openpose, parse_openpose),
    "coco": (looks_like_coco, parse_coco),
    "stanford_extra": (looks_like_stanford_extra, parse_stanford_extra),
    "mpii": (looks_like_mpii, parse_mpii),
    "simple": (looks_like_simple, parse_simple),
}
"""Format name -> (content test, parser)."""


def detect_format(data: Any) -> str | None:
    """The format name of parsed JSON ``data`` (see :data:`FORMATS`), None if unrecognised."""
    for name, (test, _) in FORMATS.items():
        if test(data):
            return name
    return None


@overload
def read_annotations(
    path: str | Path,
    images_dir: str | Path | None = ...,
    layout: str | KeypointLayout | None = ...,
    class_override: str | None = ...,
    *,
    errors: Literal["raise"] = ...,
    format: str | None = ...,
    family_map: Mapping[str, str] | None = ...,
    default_family: str | None = ...,
    min_labelled: int = ...,
) -> list[Instance]: ...


@overload
def read_annotations(
    path: str | Path,
    images_dir: str | Path | None = ...,
    layout: str | KeypointLayout | None = ...,
    class_override: str | None = ...,
    *,
    errors: Literal["collect"],
    format: str | None = ...,
    family_map: Mapping[str, str] | None = ...,
    default_family: str | None = ...,
    min_labelled: int = ...,
) -> tuple[list[Instance], list[Failure]]: ...


def read_annotations(
    path: str | Path,
    images_dir: str | Path | None = None,
    layout: str | KeypointLayout | None = None,
    class_override: str | None = None,
    *,
    errors: Literal["raise", "collect"] = "raise",
    format: str | None = None,
    family_map: Mapping[str, str] | None = None,
    default_family: str | None = DEFAULT_FAMILY,
    min_labelled: int = 0,
) -> list[Instance] | tuple[list[Instance], list[Failure]]:
    """Read annotation instances from a file, or from every ``*.json`` in a folder.

    The format is recognised from the content (see ``docs/annotation_formats.md``):
    StanfordExtra list, COCO keypoint file (any supported layout), MPII list (mmpose/HRNet),
    OpenPose per-image output, DeMR simple JSON.

    Args:
        path: annotation JSON file, or a folder whose ``*.json`` files are read in name order
            (e.g. OpenPose's per-image output).
        images_dir: folder image names are relative to; default the annotation file's folder
            (or its ``images/`` subfolder where the images are found there).
        layout: keypoint layout name for files that do not say (a COCO category whose names
            match no layout, simple-JSON records without ``layout``); where the file does say,
            it must agree.
        class_override: class of every instance (``"human"``, a family such as ``"dog"``, a
            species or taxonomic name); must agree with each record's layout.
        errors: ``"raise"``: the first bad record raises :class:`AnnotationError`;
            ``"collect"``: bad records (and unreadable files of a folder) are skipped and
            returned as :class:`Failure` ``(source, reason)`` entries.
        format: force a format (a key of :data:`FORMATS`) instead of recognising it.
        family_map: extra class-name -> family entries (e.g. ``{"giraffe": "horse"}``).
        default_family: family of quadruped class names nothing maps (a warning is logged);
            None makes them errors.
        min_labelled: drop instances with fewer labelled keypoints (after marking those
            outside the image); 0 keeps all.

    Returns:
        ``errors="raise"``: the instances. ``errors="collect"``: ``(instances, failures)``.

    Raises:
        AnnotationError: bad input (``errors="raise"``), duplicate instance ids, a missing
            ``path``, an unknown ``layout``/``format`` (always).
        ValueError: an invalid ``class_override``, ``family_map`` or ``default_family``.
    """
    path = Path(path)
    if not path.exists():
        raise AnnotationError("annotation file or folder not found", Source(path))
    lay = parse_layout_arg(layout, Source(path))
    if format is not None and format not in FORMATS:
        raise AnnotationError(
            f"unknown format {format!r}; formats: {sorted(FORMATS)}", Source(path)
        )
    classes = ClassResolver(family_map, default_family)
    override = classes.parse_override(class_override) if class_override is not None else None
    policy = ErrorPolicy(errors)
    files = sorted(path.glob("*.json")) if path.is_dir() else [path]
    images = Path(images_dir) if images_dir is not None else None

    instances: list[Instance] = []
    for file in files:
        ctx = ReadContext(file, images, lay, classes, override, policy)
        with policy.guard(Source(file)):
            instances.extend(_read_file(file, ctx, format))

    instances = _unique(instances, policy)
    if min_labelled > 0:
        kept = [inst for inst in instances if inst.num_labelled >= min_labelled]
        if len(kept) < len(instances):
            logger.info(
                "%s: dropped %d instances with fewer than %d labelled keypoints",
                path,
                len(instances) - len(kept),
                min_labelled,
            )
        instances = kept
    marked = sum(1 for inst in instances for n in inst.notes if "outside" in n)
    if marked:
        logger.info("%s: %d keypoints outside their images marked unlabelled", path, marked)
    if policy.failures:
        logger.warning(
            "%s: %d record(s) could not be read; first: %s",
            path,
            len(policy.failures),
            policy.failures[0],
        )
    if errors == "collect":
        return instances, list(policy.failures)
    return instances


def _read_file(file: Path, ctx: ReadContext, forced: str | None) -> list[Instance]:
    data = load_json(file)
    name = forced or detect_format(data)
    if name is None:
        if isinstance(data, list) and not data:
            return []
        top = type(data).__name__
        keys = f" with keys {sorted(data)[:8]}" if isinstance(data, dict) else ""
        raise AnnotationError(
            f"unrecognised annotation format (top level {top}{keys}); supported: "
            f"{sorted(FORMATS)} (see docs/annotation_formats.md)",
            Source(file),
        )
    return FORMATS[name][1](data, ctx)


def _unique(instances: list[Instance], policy: ErrorPolicy) -> list[Instance]:
    seen: dict[str, Instance] = {}
    out = []
    for inst in instances:
        first = seen.get(inst.id)
        if first is not None:
            policy.fail(
                AnnotationError(f"duplicate instance id {inst.id!r} (first at {first.source})"),
                inst.source,
            )
            continue
        seen[inst.id] = inst
        out.append(inst)
    return out
