"""Lazily decoded instance masks: COCO RLE (compressed or counts list), polygons, PNG files.

A reader checks a mask's structure when it reads the record (cheap: an RLE's run lengths must
add up to ``H * W``, a polygon needs at least three finite points) so corrupt masks are reported
against their record, but decodes the bitmap only when :meth:`LazyMask.load` is called. Large
collections therefore cost no mask memory until a mask is used.

Mask convention: ``mask[i, j]`` is pixel row ``i``, column ``j``, which covers
``[j, j+1) x [i, i+1)`` of the image frame (:mod:`fitting.camera`); polygons are in that
continuous frame, as in COCO, and pycocotools rasterises them with the same convention.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pycocotools import mask as mask_utils

from fitting.readers.errors import AnnotationError, Source

__all__ = [
    "LazyMask",
    "parse_segmentation",
    "png_mask",
    "polygon_mask",
    "rle_counts_from_string",
    "rle_mask",
]

MaskKind = Literal["rle", "polygon", "png"]


def rle_counts_from_string(counts: str | bytes) -> np.ndarray:
    """Run lengths (R,) int64 of a COCO compressed RLE string (pycocotools' encoding).

    Each run length is stored as 5-bit groups, least significant first, in characters
    ``chr(48 + group)``; bit 0x20 of a group marks that another group follows, bit 0x10 of the
    last group is the sign. From the fourth run on, the stored value is the difference to the
    run two places earlier.

    Raises:
        AnnotationError: a character outside the alphabet, a truncated value, or a negative
            run length.
    """
    raw = counts.encode("ascii", "replace") if isinstance(counts, str) else bytes(counts)
    g = np.frombuffer(raw, dtype=np.uint8).astype(np.int64) - 48
    if g.size == 0:
        return np.zeros(0, dtype=np.int64)
    bad = (g < 0) | (g > 63)
    if np.any(bad):
        pos = int(np.flatnonzero(bad)[0])
        raise AnnotationError(
            f"corrupt RLE: character {chr(raw[pos])!r} at offset {pos} is not a COCO RLE character"
        )
    more = (g & 0x20) != 0
    if more[-1]:
        raise AnnotationError("corrupt RLE: string ends inside a run length")
    ends = np.flatnonzero(~more)
    starts = np.concatenate([[0], ends[:-1] + 1])
    ngroups = ends - starts + 1
    if ngroups.max() > 11:
        raise AnnotationError("corrupt RLE: run length of more than 55 bits")
    shift = 5 * (np.arange(g.size) - np.repeat(starts, ngroups))
    values = np.add.reduceat((g & 0x1F) << shift, starts)
    negative = (g[ends] & 0x10) != 0
    values = np.where(negative, values - (np.int64(1) << (5 * ngroups)), values)
    runs = values.copy()
    runs[1::2] = np.cumsum(values[1::2])  # run 3 = stored + run 1, run 5 = stored + run 3, ...
    runs[2::2] = np.cumsum(values[2::2])  # run 4 = stored + run 2, ...
    if np.any(runs < 0):
        r = int(np.flatnonzero(runs < 0)[0])
        raise AnnotationError(f"corrupt RLE: run {r} has negative length {int(runs[r])}")
    return runs


def _check_size(size: Any, what: str) -> tuple[int, int]:
    if not isinstance(size, list | tuple) or len(size) != 2:
        raise AnnotationError(f"{what} must be [height, width], got {size!r}")
    try:
        h, w = (int(v) for v in size)
    except (TypeError, ValueError):
        raise AnnotationError(f"{what} must be two integers, got {size!r}") from None
    if h <= 0 or w <= 0 or h != size[0] or w != size[1]:
        raise AnnotationError(f"{what} must be two positive integers, got {size!r}")
    return h, w


@dataclass(frozen=True, eq=False)
class LazyMask:
    """An instance mask decoded on demand; call :meth:`load` (or the object itself).

    Attributes:
        kind: ``"rle"``, ``"polygon"`` or ``"png"``.
        data: ``"rle"``: pycocotools compressed RLE dict ``{"size": [H, W], "counts": bytes}``;
            ``"polygon"``: tuple of (2N,) float64 arrays ``x0, y0, x1, y1, ...`` (image frame);
            ``"png"``: the PNG's Path.
        size: (H, W) of the mask when known (RLE always; polygons and PNGs when the image size
            is in the annotation).
        source: the record, for error messages.
        image_path: image whose size a polygon without ``size`` is rasterised at.
    """

    kind: MaskKind
    data: Any
    size: tuple[int, int] | None = None
    source: Source | None = None
    image_path: Path | None = None

    def __call__(self) -> np.ndarray:
        return self.load()

    def load(self) -> np.ndarray:
        """Decode the mask: (H, W) bool, True on the instance.

        Raises:
            AnnotationError: the PNG is missing or unreadable, its size disagrees with ``size``,
                or a polygon's image size cannot be found.
        """
        try:
            with warnings.catch_warnings():  # pycocotools' numpy-2 copy= deprecation notice
                warnings.filterwarnings("ignore", category=DeprecationWarning, module="pycocotools")
                return self._decode()
        except AnnotationError as err:
            if self.source is not None:
                raise err.located(self.source) from None
            raise

    def _decode(self) -> np.ndarray:
        if self.kind == "rle":
            return np.ascontiguousarray(mask_utils.decode(self.data).astype(bool))
        if self.kind == "polygon":
            h, w = self.size if self.size is not None else self._image_size()
            rle = mask_utils.merge(mask_utils.frPyObjects([p.tolist() for p in self.data], h, w))
            return np.ascontiguousarray(mask_utils.decode(rle).astype(bool))
        return self._load_png()

    def area(self) -> float | None:
        """Foreground area in pixels without decoding the bitmap (None for PNG masks)."""
        if self.kind == "rle":
            return float(mask_utils.area(self.data))
        if self.kind == "polygon":
            total = 0.0
            for p in self.data:  # shoelace; the rasterised area differs by the boundary pixels
                x, y = p[0::2], p[1::2]
                total += 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))
            return total
        return None

    def bbox(self) -> tuple[float, float, float, float] | None:
        """(x, y, w, h) of the foreground in the image frame, without decoding (None for PNG).

        For an RLE the box of the foreground pixels (pixel columns ``x .. x+w-1``); for polygons
        the extent of their vertices, as COCO defines its boxes.
        """
        if self.kind == "rle":
            x, y, w, h = (float(v) for v in mask_utils.toBbox(self.data))
            return x, y, w, h
        if self.kind == "polygon":
            xs = np.concatenate([p[0::2] for p in self.data])
            ys = np.concatenate([p[1::2] for p in self.data])
            x0, y0 = float(xs.min()), float(ys.min())
            return x0, y0, float(xs.max()) - x0, float(ys.max()) - y0
        return None

    def _image_size(self) -> tuple[int, int]:
        from fitting.readers.images import read_image_size

        if self.image_path is None:
            raise AnnotationError("polygon mask has no image size and no image to take it from")
        return read_image_size(self.image_path)

    def _load_png(self) -> np.ndarray:
        import cv2

        path = Path(self.data)
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED) if path.is_file() else None
        if img is None:
            state = "cannot be decoded" if path.is_file() else "not found"
            raise AnnotationError(f"mask image {path} {state}")
        if img.ndim == 3:  # colour PNG: foreground where any colour channel is nonzero
            img = img[..., :3].max(axis=2)
        mask = np.ascontiguousarray(img > 0)
        if self.size is not None and mask.shape != tuple(self.size):
            raise AnnotationError(
                f"mask image {path} is {mask.shape[0]}x{mask.shape[1]} (HxW) but the image is "
                f"{self.size[0]}x{self.size[1]}"
            )
        return mask


def rle_mask(
    rle: Any, size: tuple[int, int] | None = None, source: Source | None = None
) -> LazyMask:
    """Check and wrap a COCO RLE.

    Args:
        rle: ``{"size": [H, W], "counts": str | list[int]}``, or a bare compressed ``counts``
            string (then ``size`` is required; StanfordExtra's ``seg``).
        size: (H, W) of the image when known; the RLE's size must equal it.
        source: the record, for messages.

    Raises:
        AnnotationError: corrupt counts, counts not adding up to ``H * W``, a size mismatch.
    """
    if isinstance(rle, str | bytes):
        if size is None:
            raise AnnotationError("RLE string without an image size")
        rle = {"size": list(size), "counts": rle}
    if not isinstance(rle, dict) or "counts" not in rle or "size" not in rle:
        raise AnnotationError(f"RLE must be a dict with 'size' and 'counts', got {_short(rle)}")
    h, w = _check_size(rle["size"], "RLE size")
    if size is not None and (h, w) != tuple(size):
        raise AnnotationError(
            f"RLE size {h}x{w} (HxW) differs from the image size {size[0]}x{size[1]}"
        )
    counts = rle["counts"]
    if isinstance(counts, str | bytes):
        runs = rle_counts_from_string(counts)
        compressed = counts.encode("ascii") if isinstance(counts, str) else bytes(counts)
    elif isinstance(counts, list):
        if not all(isinstance(c, int) and not isinstance(c, bool) and c >= 0 for c in counts):
            raise AnnotationError("corrupt RLE: counts list must hold non-negative integers")
        runs = np.asarray(counts, dtype=np.int64)
        compressed = None
    else:
        raise AnnotationError(
            f"corrupt RLE: counts must be a string or a list, got {_short(counts)}"
        )
    total = int(runs.sum())
    if total != h * w:
        raise AnnotationError(
            f"corrupt RLE: run lengths add up to {total} pixels, the {h}x{w} mask has {h * w}"
        )
    if compressed is None:
        compressed = mask_utils.frPyObjects({"size": [h, w], "counts": counts}, h, w)["counts"]
    return LazyMask("rle", {"size": [h, w], "counts": compressed}, (h, w), source)


def polygon_mask(
    polygons: Any,
    size: tuple[int, int] | None = None,
    source: Source | None = None,
    image_path: Path | None = None,
) -> LazyMask:
    """Check and wrap COCO polygons ``[[x0, y0, x1, y1, ...], ...]`` (image frame, pixels).

    Raises:
        AnnotationError: a polygon that is not a flat list of an even number (>= 6) of finite
            numbers.
    """
    if not isinstance(polygons, list) or not polygons:
        raise AnnotationError(
            f"polygon mask must be a non-empty list of polygons, got {_short(polygons)}"
        )
    arrays = []
    for i, poly in enumerate(polygons):
        if not isinstance(poly, list) or not all(_is_number(v) for v in poly):
            raise AnnotationError(f"corrupt polygon {i}: must be a flat list of numbers")
        arr = np.asarray(poly, dtype=np.float64)
        if arr.size < 6 or arr.size % 2:
            raise AnnotationError(
                f"corrupt polygon {i}: {arr.size} coordinates (needs an even number, at least 6)"
            )
        if not np.all(np.isfinite(arr)):
            raise AnnotationError(f"corrupt polygon {i}: non-finite coordinate")
        arrays.append(arr)
    return LazyMask("polygon", tuple(arrays), size, source, image_path)


def png_mask(
    path: Path, size: tuple[int, int] | None = None, source: Source | None = None
) -> LazyMask:
    """Wrap a mask PNG (nonzero = foreground); the file is read only by :meth:`LazyMask.load`."""
    return LazyMask("png", Path(path), size, source)


def parse_segmentation(
    seg: Any,
    size: tuple[int, int] | None,
    source: Source | None = None,
    *,
    image_path: Path | None = None,
    base_dir: Path | None = None,
) -> LazyMask | None:
    """A mask from a COCO ``segmentation`` value or a simple-JSON ``mask`` value.

    Accepts: ``None`` / ``[]`` / ``{}`` (no mask), a list of polygons, an RLE dict (compressed
    string or counts list), and -- when ``base_dir`` is given -- a PNG path string, relative to
    ``base_dir``.
    """
    if seg is None or (isinstance(seg, list | dict) and not seg):
        return None
    if isinstance(seg, dict):
        return rle_mask(seg, size, source)
    if isinstance(seg, list):
        if all(isinstance(p, list) for p in seg):
            return polygon_mask(seg, size, source, image_path)
        raise AnnotationError("segmentation list must hold polygons (lists of numbers)")
    if isinstance(seg, str) and base_dir is not None:
        path = Path(seg)
        return png_mask(path if path.is_absolute() else base_dir / path, size, source)
    raise AnnotationError(f"unsupported segmentation/mask value {_short(seg)}")


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."
