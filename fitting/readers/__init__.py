"""Annotation readers: dataset files -> typed :class:`Instance` records for fitting and training.

``read_annotations(path)`` recognises StanfordExtra, COCO-format keypoint files (COCO person,
Animal Pose, AP-10K, H36M exports, ...), MPII (mmpose/HRNet JSON), OpenPose output and DeMR's
simple per-image JSON. Coordinates are in :mod:`fitting.camera`'s image frame (pixel centres at
``index + 0.5``); masks decode lazily. Bad input raises :class:`AnnotationError` naming the
file and record, or with ``errors="collect"`` is returned as :class:`Failure` entries.
Formats and conventions: ``docs/annotation_formats.md``.
"""

from fitting.readers._parse import recognise_layout
from fitting.readers.classes import (
    BODY_CLASSES,
    DEFAULT_FAMILY,
    FAMILIES,
    SPECIES_FAMILY,
    ClassLabel,
    ClassResolver,
)
from fitting.readers.dispatch import FORMATS, detect_format, read_annotations
from fitting.readers.errors import AnnotationError, Failure, ImageCheckError, Source
from fitting.readers.masks import LazyMask, rle_counts_from_string
from fitting.readers.mpii import MPII_OFFSET
from fitting.readers.records import (
    OUT_OF_IMAGE_TOLERANCE_PX,
    PIXEL_INDEX_OFFSET,
    Instance,
    bbox_from_keypoints,
    mark_out_of_image,
)
from fitting.readers.simple_json import FORMAT_TAG

__all__ = [
    "BODY_CLASSES",
    "DEFAULT_FAMILY",
    "FAMILIES",
    "FORMATS",
    "FORMAT_TAG",
    "MPII_OFFSET",
    "OUT_OF_IMAGE_TOLERANCE_PX",
    "PIXEL_INDEX_OFFSET",
    "SPECIES_FAMILY",
    "AnnotationError",
    "ClassLabel",
    "ClassResolver",
    "Failure",
    "ImageCheckError",
    "Instance",
    "LazyMask",
    "Source",
    "bbox_from_keypoints",
    "detect_format",
    "mark_out_of_image",
    "read_annotations",
    "recognise_layout",
    "rle_counts_from_string",
]
