"""Plots of shape priors, drawn with OpenCV (matplotlib is not a dependency).

:func:`plot_class_ellipses` draws, on two chosen shape components, each class's samples and the
1- and 2-sigma ellipses of its Gaussian's marginal on those components (for mixtures: of every
component), with axes, ticks and a legend.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from bodymodels.atomic import atomic_write
from priors.io import PriorRecord

__all__ = ["plot_class_ellipses", "CLASS_COLOURS"]

# BGR, colour-blind friendly (Okabe-Ito)
CLASS_COLOURS = [
    (178, 114, 0), (0, 159, 230), (115, 158, 0), (167, 121, 204), (0, 94, 213),
    (66, 228, 240), (233, 180, 86), (0, 0, 0),
]  # fmt: skip


def _ellipse_points(mean: np.ndarray, cov: np.ndarray, k: float, n: int = 120) -> np.ndarray:
    w, v = np.linalg.eigh(cov)
    t = np.linspace(0, 2 * np.pi, n)
    circle = np.stack([np.cos(t), np.sin(t)], 1)
    return mean + k * circle * np.sqrt(np.maximum(w, 0)) @ v.T


def _nice_ticks(lo: float, hi: float, n: int = 6) -> np.ndarray:
    step = (hi - lo) / max(n, 1)
    mag = 10 ** np.floor(np.log10(step)) if step > 0 else 1.0
    step = min((s * mag for s in (1, 2, 2.5, 5, 10) if s * mag >= step), default=mag)
    return np.arange(np.ceil(lo / step) * step, hi + 1e-9, step)


def plot_class_ellipses(
    rec: PriorRecord,
    path: str | Path,
    samples: tuple[np.ndarray, np.ndarray] | None = None,
    dims: tuple[int, int] = (0, 1),
    size: tuple[int, int] = (900, 700),
    title: str = "",
) -> None:
    """Write a PNG of per-class 1/2-sigma ellipses on two shape components.

    Args:
        rec: a shape prior record.
        path: output ``.png``.
        samples: optional (betas (N,S), labels (N,)) drawn as dots.
        dims: the two components plotted (x, y).
        size: (width, height) pixels.
        title: text at the top.
    """
    if rec.prior_type != "shape":
        raise ValueError("plot_class_ellipses needs a shape prior record")
    a, b = dims
    if max(a, b) >= rec.dim:
        raise ValueError(f"components {dims} out of range for a {rec.dim}-D prior")
    width, height = size
    ml, mr, mt, mb = 80, 170, 50, 60  # margins: left, right (legend), top, bottom
    curves, pts = [], []
    for ci in range(rec.num_classes):
        for k in range(rec.means.shape[1]):
            if rec.weights[ci, k] <= 0:
                continue
            m = rec.means[ci, k, [a, b]]
            c = rec.covs[ci, k][np.ix_([a, b], [a, b])]
            curves.append((ci, _ellipse_points(m, c, 1.0), _ellipse_points(m, c, 2.0), m))
    allxy = [e2 for _, _, e2, _ in curves]
    if samples is not None:
        betas, labels = samples
        pts = [
            (int(lab), row[[a, b]])
            for row, lab in zip(np.asarray(betas), np.asarray(labels), strict=True)
        ]
        allxy.append(np.array([p for _, p in pts]).reshape(-1, 2))
    xy = np.concatenate(allxy)
    lo, hi = xy.min(0), xy.max(0)
    pad = 0.05 * np.maximum(hi - lo, 1e-6)
    lo, hi = lo - pad, hi + pad

    def px(p: np.ndarray) -> np.ndarray:
        u = ml + (p[..., 0] - lo[0]) / (hi[0] - lo[0]) * (width - ml - mr)
        v = height - mb - (p[..., 1] - lo[1]) / (hi[1] - lo[1]) * (height - mt - mb)
        return np.stack([u, v], -1)

    img = np.full((height, width, 3), 255, np.uint8)
    font = cv2.FONT_HERSHEY_SIMPLEX
    grey = (200, 200, 200)
    for t in _nice_ticks(lo[0], hi[0]):
        u = int(round(px(np.array([t, lo[1]]))[0]))
        cv2.line(img, (u, mt), (u, height - mb), grey, 1)
        cv2.putText(
            img, f"{t:g}", (u - 12, height - mb + 20), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA
        )
    for t in _nice_ticks(lo[1], hi[1]):
        v = int(round(px(np.array([lo[0], t]))[1]))
        cv2.line(img, (ml, v), (width - mr, v), grey, 1)
        cv2.putText(img, f"{t:g}", (ml - 45, v + 5), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.rectangle(img, (ml, mt), (width - mr, height - mb), (0, 0, 0), 1)
    for lab, p in pts:
        u, v = px(p).round().astype(int)
        cv2.circle(img, (u, v), 2, CLASS_COLOURS[lab % len(CLASS_COLOURS)], -1, cv2.LINE_AA)
    for ci, e1, e2, m in curves:
        col = CLASS_COLOURS[ci % len(CLASS_COLOURS)]
        cv2.polylines(img, [px(e1).round().astype(np.int32)], True, col, 2, cv2.LINE_AA)
        cv2.polylines(img, [px(e2).round().astype(np.int32)], True, col, 1, cv2.LINE_AA)
        u, v = px(m).round().astype(int)
        cv2.drawMarker(img, (u, v), col, cv2.MARKER_CROSS, 12, 2, cv2.LINE_AA)
    for ci, name in enumerate(rec.class_names):
        col = CLASS_COLOURS[ci % len(CLASS_COLOURS)]
        y = mt + 20 + 24 * ci
        cv2.line(img, (width - mr + 15, y - 4), (width - mr + 40, y - 4), col, 3, cv2.LINE_AA)
        n = "" if rec.counts is None or rec.counts[ci] == 0 else f" (n={rec.counts[ci]})"
        cv2.putText(img, f"{name}{n}", (width - mr + 46, y), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    y = mt + 20 + 24 * rec.num_classes + 10
    for line in ("thick: 1 sigma", "thin: 2 sigma", "+: mean"):
        cv2.putText(img, line, (width - mr + 15, y), font, 0.4, (80, 80, 80), 1, cv2.LINE_AA)
        y += 18
    cv2.putText(img, f"beta_{a}", ((ml + width - mr) // 2 - 20, height - 15), font, 0.55,
                (0, 0, 0), 1, cv2.LINE_AA)  # fmt: skip
    cv2.putText(img, f"beta_{b}", (10, mt - 15), font, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    if title:
        cv2.putText(img, title, (ml + 60, 28), font, 0.6, (0, 0, 0), 1, cv2.LINE_AA)

    def write(p: Path) -> None:
        if not cv2.imwrite(str(p), img):
            raise OSError(f"could not write {p}")

    atomic_write(path, write, suffix=".png")
