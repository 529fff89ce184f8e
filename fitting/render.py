"""Silhouette rendering for the fitter: differentiable soft silhouette and hard rasteriser.

Everything works on vertices already projected to pixels (the camera lives in
``fitting.camera``). Pixel convention: x right, y down, origin at the top-left corner of the
image, pixel ``(row i, column j)`` spans ``[j, j+1) x [i, i+1)`` and is sampled at its centre
``(j + 0.5, i + 0.5)``. Depth is camera-frame Z in metres (+Z forward).

- :func:`soft_silhouette` -- (B, H, W) soft silhouette, gradients w.r.t. the 2D vertices, cost
  proportional to the outline length (see :mod:`fitting.render_soft`).
- :func:`silhouette_iou_loss` -- the paper's negative-IoU silhouette loss, per sample.
- :func:`coverage_mask` -- hard silhouette from the contour (winding numbers, fast);
  :func:`coverage_mask_triangles` -- the same by per-triangle scan conversion;
  :func:`rasterize_hard` -- z-buffer: visible face index and depth per pixel (no gradient).
- :func:`shade_overlay` -- Lambert-shaded mesh drawn over an image, for visualisation.
"""

from .render_hard import DEFAULT_MAX_PAIRS, coverage_mask_triangles, rasterize_hard, shade_overlay
from .render_soft import (
    EdgeTopology,
    build_edge_topology,
    coverage_mask,
    silhouette_iou_loss,
    soft_silhouette,
)

__all__ = [
    "DEFAULT_MAX_PAIRS",
    "EdgeTopology",
    "build_edge_topology",
    "coverage_mask",
    "coverage_mask_triangles",
    "rasterize_hard",
    "shade_overlay",
    "silhouette_iou_loss",
    "soft_silhouette",
]
