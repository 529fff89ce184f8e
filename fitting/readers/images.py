"""Image files of annotations: locating them and reading their size or pixels.

Annotation coordinates refer to the stored pixel grid, so images are read ignoring any EXIF
orientation tag (``cv2.IMREAD_IGNORE_ORIENTATION``); a viewer that honours the tag shows a
rotated image whose pixels the annotations do not describe.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fitting.readers.errors import ImageCheckError

__all__ = [
    "IMAGE_EXTENSIONS",
    "find_image_by_stem",
    "load_image_rgb",
    "read_image_size",
    "resolve_image_path",
]

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".bmp", ".webp", ".tif", ".tiff")


def resolve_image_path(name: str, annotation_file: Path, images_dir: Path | None) -> Path:
    """Where the image an annotation names lies.

    ``name`` (backslashes read as ``/``) is taken as is when absolute; else relative to
    ``images_dir`` when given; else relative to the annotation file's folder, or to its
    ``images/`` subfolder when only that holds the file (StanfordExtra's layout). The file is
    not required to exist (see :meth:`Instance.check_image`).
    """
    rel = Path(str(name).replace("\\", "/"))
    if rel.is_absolute():
        return rel
    if images_dir is not None:
        return Path(images_dir) / rel
    base = annotation_file.parent
    for candidate in (base / rel, base / "images" / rel):
        if candidate.exists():
            return candidate
    return base / rel


def find_image_by_stem(stem: str, folder: Path) -> Path | None:
    """The image in ``folder`` named ``stem`` + an image extension (any case), if any."""
    for ext in IMAGE_EXTENSIONS:
        for cand in (folder / f"{stem}{ext}", folder / f"{stem}{ext.upper()}"):
            if cand.is_file():
                return cand
    return None


def _imread(path: Path, flags: int) -> np.ndarray:
    import cv2

    path = Path(path)
    if not path.is_file():
        raise ImageCheckError(f"image file {path} not found")
    img = cv2.imread(str(path), flags | cv2.IMREAD_IGNORE_ORIENTATION)
    if img is None:
        raise ImageCheckError(f"image file {path} cannot be decoded")
    return img


def read_image_size(path: Path) -> tuple[int, int]:
    """(H, W) of an image file; :class:`ImageCheckError` when missing or undecodable."""
    import cv2

    img = _imread(path, cv2.IMREAD_UNCHANGED)
    return int(img.shape[0]), int(img.shape[1])


def load_image_rgb(path: Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB pixels of an image file (stored orientation)."""
    import cv2

    img = _imread(path, cv2.IMREAD_COLOR)
    return np.ascontiguousarray(img[..., ::-1])
