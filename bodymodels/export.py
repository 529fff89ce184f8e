"""Mesh export through trimesh (``.obj``, ``.ply``, ``.glb``), written atomically."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

from bodymodels.atomic import atomic_write_bytes

__all__ = ["save_mesh", "MESH_FORMATS"]

MESH_FORMATS = ("obj", "ply", "glb")


def save_mesh(
    path: str | Path,
    vertices: np.ndarray,
    faces: np.ndarray,
    color: tuple[int, int, int] | None = None,
) -> Path:
    """Write a triangle mesh; the format follows the file extension.

    Args:
        path: destination ending in ``.obj``, ``.ply`` or ``.glb``.
        vertices: (V,3) metres (any frame; written as given).
        faces: (F,3) vertex indices.
        color: optional RGB vertex colour.
    """
    path = Path(path)
    fmt = path.suffix.lstrip(".").lower()
    if fmt not in MESH_FORMATS:
        raise ValueError(f"unsupported mesh format {fmt!r}; use one of {MESH_FORMATS}")
    mesh = trimesh.Trimesh(np.asarray(vertices, dtype=np.float64), np.asarray(faces), process=False)
    if color is not None:
        mesh.visual.vertex_colors = np.array([*color, 255], dtype=np.uint8)
    data = mesh.export(file_type=fmt)
    atomic_write_bytes(path, data if isinstance(data, bytes) else data.encode())
    return path
