"""Bundled example images made from the built-in models (``examples/``), so the pipeline runs
out of the box: a person, a dog, a horse and a cow rendered in random poses with their
keypoints and silhouettes written as DeMR simple-JSON annotations.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import torch
from pycocotools import mask as mask_utils

from bodymodels.atomic import atomic_write_bytes, atomic_write_text
from bodymodels.model import BodyModel
from fitting.camera import project_perspective
from fitting.render import coverage_mask, shade_overlay
from fitting.synthetic import make_synthetic

__all__ = ["EXAMPLES", "make_examples"]

#: (name, body class, family, layout)
EXAMPLES = (
    ("person", "human", None, "coco17"),
    ("dog", "quadruped", "dog", "stanford_extra24"),
    ("horse", "quadruped", "horse", "animal_pose20"),
    ("cow", "quadruped", "cow", "animal_pose20"),
)

_COLOURS = {
    "human": (0.85, 0.65, 0.55),
    "dog": (0.55, 0.4, 0.25),
    "horse": (0.45, 0.3, 0.2),
    "cow": (0.9, 0.9, 0.85),
}


def _background(h: int, w: int, rng: np.random.Generator) -> np.ndarray:
    """A sky-to-grass gradient with noise (uint8 RGB)."""
    t = np.linspace(0, 1, h)[:, None, None]
    sky, grass = rng.uniform(0.5, 0.9, 3), np.array([0.25, 0.45, 0.2]) * rng.uniform(0.7, 1.2)
    img = np.where(t < 0.55, sky * (1 - 0.3 * t), grass * (0.8 + 0.4 * t))
    img = np.broadcast_to(img, (h, w, 3)) + rng.normal(0, 0.02, (h, w, 3))
    return (np.clip(img, 0, 1) * 255).astype(np.uint8)


def make_examples(
    out_dir: str | Path,
    models: dict[str, BodyModel],
    shape_priors: dict,
    joint_limits: dict | None = None,
    seed: int = 0,
    image_size: tuple[int, int] = (240, 320),
    names: tuple[str, ...] | None = None,
) -> Path:
    """Render the examples into ``out_dir`` and write ``out_dir/annotations.json``.

    Args:
        out_dir: destination folder.
        models: ``{"human": ..., "quadruped": ...}`` body models.
        shape_priors: per class a ``ClassShapePrior`` (quadruped families) or None.
        joint_limits: per class a joint-limit prior; sampled poses stay inside its ranges.
        seed: random seed.
        image_size: (H, W).
        names: subset of :data:`EXAMPLES` names to make (default all).

    Returns:
        Path of the annotation file.
    """
    out = Path(out_dir)
    rng = np.random.default_rng(seed)
    h, w = image_size
    records = []
    for k, (name, cls, family, layout) in enumerate(EXAMPLES):
        if names is not None and name not in names:
            continue
        model = models[cls]
        betas = None
        prior = shape_priors.get(cls)
        if prior is not None and family is not None:
            c = prior.class_index(family)
            draw = prior.sample(c, 1, rng)[0]
            mean = prior.class_means()[c].double().numpy()
            # half the class variance about its mean: typical rather than extreme shapes
            betas = torch.as_tensor(mean + math.sqrt(0.5) * (draw - mean))[None]
        elif cls == "human":
            betas = torch.as_tensor(rng.normal(0, 0.7, model.num_betas), dtype=torch.float64)[None]
        yaw = None
        if cls == "quadruped":  # side-on views read best for animals
            yaw = torch.tensor([math.radians(rng.choice([70, 110, 250, 290]) + rng.normal(0, 10))])
        syn = make_synthetic(
            model,
            layout,
            1,
            seed=seed * 100 + k,
            image_size=(h, w),
            pose_scale=0.2 if cls == "human" else 0.1,
            noise_px=0.0,
            fill=0.65,
            masks=True,
            betas=betas,
            max_pitch_deg=10.0,
            yaw=yaw,
            limits=(joint_limits or {}).get(cls),
        )
        v = syn.vertices[0]
        principal = torch.tensor([[w / 2, h / 2]], dtype=torch.float64)
        vpx, depth = project_perspective(v[None], syn.obs.focal, principal)
        img = shade_overlay(
            _background(h, w, rng),
            vpx[0].numpy(),
            depth[0].numpy(),
            model.faces.numpy(),
            v.numpy(),
            color=_COLOURS[family or cls],
            alpha=1.0,
        )
        fname = f"{name}.png"
        ok, png = cv2.imencode(".png", cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2BGR))
        atomic_write_bytes(out / fname, png.tobytes())
        mask = coverage_mask(vpx, model.faces, (h, w))[0].numpy()
        rle = mask_utils.encode(np.asfortranarray(mask.astype(np.uint8)))
        kp = syn.obs.keypoints[0].numpy()
        conf = syn.obs.confidence[0].numpy()
        inside = (kp[:, 0] >= 0) & (kp[:, 0] < w) & (kp[:, 1] >= 0) & (kp[:, 1] < h) & (conf > 0)
        records.append(
            {
                "image": fname,
                "width": w,
                "height": h,
                "coordinates": "image_frame",
                "instances": [
                    {
                        "id": name,
                        "layout": layout,
                        "class": family or "person",
                        "keypoints": [
                            [float(x), float(y), float(c)]
                            for (x, y), c in zip(kp, inside.astype(float), strict=True)
                        ],
                        "bbox": [float(x) for x in syn.obs.bbox[0]],
                        "mask": {"size": [h, w], "counts": rle["counts"].decode("ascii")},
                    }
                ],
            }
        )
    ann = out / "annotations.json"
    atomic_write_text(ann, json.dumps(records, indent=1) + "\n")
    return ann
