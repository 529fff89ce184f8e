"""Training/evaluation samples for the regressor: synthetic renders of the built-in models and
crops of real annotated images (``fitting.readers.read_annotations``).

Every sample is a dict of tensors (collated by the default ``DataLoader`` collate):

- ``image``: (3,S,S) float RGB in [0, 1], the square crop fed to the network;
- ``class_index``: () long, index into the configured class names;
- ``is_human``: () bool;
- ``layout_id``: () long, index into :data:`LAYOUT_NAMES` (the annotation's layout);
- ``keypoints``: (K_MAX,2) keypoints in the normalised crop frame ``[-1, 1]^2``
  (x right, y down; first ``K`` rows used), ``kp_vis``: (K_MAX,) visibility weights;
- ``mask``: (M,M) float crop silhouette at ``mask_size`` px, ``has_mask``: () bool;
- ``has_3d``: () bool (synthetic only), ``gt_pose``: (J_MAX,3) axis-angle (root in the camera
  frame), ``gt_betas``: (S_MAX,), ``gt_joints``: (J_MAX,3) camera-frame joints, metres.

Crops: a square of side ``crop_scale * max(bbox w, h)`` centred on the box, resized to ``S``;
a pixel ``p`` of the image maps to ``(p - centre) / (side / 2)`` in the normalised frame.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from bodymodels.layouts import LAYOUTS, get_layout
from bodymodels.model import BodyModel
from fitting.camera import project_perspective
from fitting.synthetic import make_synthetic
from regressor.model import is_human_class

__all__ = [
    "DataConfig",
    "LAYOUT_NAMES",
    "K_MAX",
    "J_MAX",
    "S_MAX",
    "SyntheticPool",
    "render_synthetic_pool",
    "paint_mesh",
    "RealCropDataset",
    "crop_geometry",
    "crop_image",
]

log = logging.getLogger(__name__)

#: layouts a sample's ``layout_id`` indexes.
LAYOUT_NAMES: tuple[str, ...] = tuple(sorted(LAYOUTS))
K_MAX = max(lay.num_keypoints for lay in LAYOUTS.values())
J_MAX = 40
S_MAX = 32

#: layout used for each body class's synthetic annotations
SYNTH_LAYOUTS = {
    "human": "coco17",
    "dog": "stanford_extra24",
    "horse": "animal_pose20",
    "cow": "animal_pose20",
    "cat": "animal_pose20",
}
_COLOURS = {
    "human": [(0.85, 0.65, 0.55), (0.55, 0.4, 0.3), (0.3, 0.4, 0.7), (0.8, 0.3, 0.3)],
    "dog": [(0.55, 0.4, 0.25), (0.9, 0.85, 0.7), (0.2, 0.2, 0.2)],
    "horse": [(0.45, 0.3, 0.2), (0.2, 0.15, 0.1), (0.85, 0.85, 0.8)],
    "cow": [(0.9, 0.9, 0.85), (0.3, 0.2, 0.15), (0.1, 0.1, 0.1)],
    "cat": [(0.6, 0.5, 0.4), (0.3, 0.3, 0.3)],
}


@dataclass
class DataConfig:
    """Training data."""

    synthetic_size: int = field(
        default=2048,
        metadata={"help": "synthetic renders kept in the pool (rendered once; CPU cost bounded)"},
    )
    synthetic_seed: int = field(default=0, metadata={"help": "seed of the synthetic pool"})
    synthetic_human_fraction: float = field(
        default=0.5,
        metadata={
            "help": "fraction of synthetic samples that are humans (the rest split evenly over "
            "the animal classes)"
        },
    )
    annotations: tuple[str, ...] = field(
        default=(),
        metadata={
            "help": "real annotation files/folders (fitting.readers formats), comma-separated"
        },
    )
    images_dir: str | None = field(default=None, metadata={"help": "image folder for real data"})
    crop_scale: float = field(default=1.2, metadata={"help": "crop side / bbox longer side"})
    mask_size: int = field(default=64, metadata={"help": "silhouette resolution, pixels"})
    colour_jitter: float = field(
        default=0.15, metadata={"help": "per-channel brightness jitter applied to training crops"}
    )


def _empty_sample(size: int, mask_size: int) -> dict[str, torch.Tensor]:
    return {
        "image": torch.zeros(3, size, size),
        "class_index": torch.tensor(0),
        "is_human": torch.tensor(False),
        "layout_id": torch.tensor(0),
        "keypoints": torch.zeros(K_MAX, 2),
        "kp_vis": torch.zeros(K_MAX),
        "mask": torch.zeros(mask_size, mask_size),
        "has_mask": torch.tensor(False),
        "has_3d": torch.tensor(False),
        "gt_pose": torch.zeros(J_MAX, 3),
        "gt_betas": torch.zeros(S_MAX),
        "gt_joints": torch.zeros(J_MAX, 3),
    }


def _background(size: int, rng: np.random.Generator) -> np.ndarray:
    """Random background: sky/ground gradient, a random tint, blobs and noise (uint8 RGB)."""
    t = np.linspace(0, 1, size)[:, None, None]
    horizon = rng.uniform(0.3, 0.8)
    top, bottom = rng.uniform(0.2, 0.95, 3), rng.uniform(0.1, 0.7, 3)
    img = np.where(t < horizon, top * (1 - 0.3 * t), bottom * (0.8 + 0.4 * t))
    img = np.broadcast_to(img, (size, size, 3)).copy()
    for _ in range(rng.integers(0, 5)):
        c = rng.uniform(0, size, 2)
        r = rng.uniform(0.05, 0.3) * size
        yy, xx = np.mgrid[:size, :size]
        img[(yy - c[1]) ** 2 + (xx - c[0]) ** 2 < r * r] = rng.uniform(0, 1, 3)
    img = img + rng.normal(0, rng.uniform(0.0, 0.05), img.shape)
    return (np.clip(img, 0, 1) * 255).astype(np.uint8)


def render_synthetic_pool(
    models: dict[str, BodyModel],
    class_names: Sequence[str],
    n: int,
    size: int,
    mask_size: int = 64,
    seed: int = 0,
    human_fraction: float = 0.5,
    shape_prior=None,
    limits: dict | None = None,
    chunk: int = 32,
) -> dict[str, torch.Tensor]:
    """Render ``n`` random crops of the built-in bodies (random pose, shape, view, colours,
    lighting, background), stacked into tensors (sample keys, with a leading ``n``).

    Args:
        models: ``{"human": BodyModel, "quadruped": BodyModel}``.
        class_names: the network's classes; the sample's ``class_index`` indexes them.
        n: number of samples.
        size: crop side ``S`` (the whole render is the crop).
        mask_size: silhouette resolution.
        seed: random seed (deterministic pool).
        human_fraction: share of humans.
        shape_prior: quadruped ``ClassShapePrior``: animal shapes are drawn from its class
            Gaussian (N(0, I) when None or the class is missing).
        limits: optional ``{"human": JointLimitPrior, "quadruped": ...}`` clamping poses.
        chunk: bodies rendered per :func:`fitting.synthetic.make_synthetic` call.
    """
    rng = np.random.default_rng(seed)
    animals = [c for c in class_names if not is_human_class(c)]
    humans = [c for c in class_names if is_human_class(c)]
    cls_seq = []
    for _ in range(n):
        if humans and (not animals or rng.random() < human_fraction):
            cls_seq.append(humans[0])
        else:
            cls_seq.append(animals[int(rng.integers(len(animals)))])
    out = {
        k: torch.zeros((n, *v.shape), dtype=v.dtype)
        for k, v in _empty_sample(size, mask_size).items()
    }
    order = np.argsort([c for c in cls_seq], kind="stable")
    # render in chunks of one class
    i = 0
    while i < n:
        cname = cls_seq[order[i]]
        j = i
        while j < n and j - i < chunk and cls_seq[order[j]] == cname:
            j += 1
        idx = order[i:j]
        _render_chunk(
            out,
            idx,
            cname,
            models,
            list(class_names),
            size,
            mask_size,
            rng,
            shape_prior,
            limits or {},
        )
        i = j
    return out


def _render_chunk(
    out, idx, cname, models, class_names, size, mask_size, rng, shape_prior, limits
) -> None:
    human = is_human_class(cname)
    body = "human" if human else "quadruped"
    model = models[body]
    b = len(idx)
    layout = SYNTH_LAYOUTS.get(cname.lower(), "coco17" if human else "animal_pose20")
    if human:
        betas = torch.as_tensor(rng.normal(0, 1.0, (b, model.num_betas)))
    elif shape_prior is not None and cname.lower() in [c.lower() for c in shape_prior.class_names]:
        betas = torch.as_tensor(shape_prior.sample(cname.lower(), b, rng))
    else:
        betas = torch.as_tensor(rng.normal(0, 1.0, (b, model.num_betas)))
    yaw = torch.as_tensor(rng.uniform(0, 2 * math.pi, b))
    syn = make_synthetic(
        model,
        layout,
        b,
        seed=int(rng.integers(2**31)),
        image_size=(size, size),
        pose_scale=float(rng.uniform(0.15, 0.35)),
        noise_px=0.0,
        fill=float(rng.uniform(0.55, 0.85)),
        masks=True,
        betas=betas,
        max_pitch_deg=25.0,
        yaw=yaw,
        limits=limits.get(body),
    )
    focal = syn.obs.focal
    principal = torch.tensor([[size / 2, size / 2]], dtype=torch.float64).expand(b, 2)
    vpx, depth = project_perspective(syn.vertices, focal, principal)
    faces = model.faces.numpy()
    lay = get_layout(layout)
    k = lay.num_keypoints
    nj, ns = model.num_joints, model.num_betas
    colours = _COLOURS.get(cname.lower(), _COLOURS["dog"])
    for t, i in enumerate(idx):
        bg = _background(size, rng)
        col = np.clip(
            np.asarray(colours[int(rng.integers(len(colours)))]) * rng.uniform(0.8, 1.2, 3), 0, 1
        )
        img = paint_mesh(
            bg,
            vpx[t].numpy(),
            depth[t].numpy(),
            faces,
            syn.vertices[t].numpy(),
            color=tuple(col),
            ambient=float(rng.uniform(0.2, 0.6)),
        )
        out["image"][i] = torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1) / 255.0
        mask = syn.obs.masks[t].astype(np.float32)
        out["mask"][i] = torch.from_numpy(
            cv2.resize(mask, (mask_size, mask_size), interpolation=cv2.INTER_AREA)
        )
        kp = syn.obs.keypoints[t].float() / (size / 2) - 1.0
        vis = syn.obs.confidence[t].float()
        inside = (kp.abs() <= 1.0).all(-1)
        out["keypoints"][i, :k] = kp
        out["kp_vis"][i, :k] = vis * inside
        out["class_index"][i] = class_names.index(cname)
        out["is_human"][i] = human
        out["layout_id"][i] = LAYOUT_NAMES.index(layout)
        out["has_mask"][i] = True
        out["has_3d"][i] = True
        out["gt_pose"][i, :nj] = syn.truth.pose[t].float()
        out["gt_betas"][i, :ns] = syn.truth.betas[t].float()
        out["gt_joints"][i, :nj] = syn.joints[t].float()


def paint_mesh(
    image: np.ndarray,
    verts_px: np.ndarray,
    depth: np.ndarray,
    faces: np.ndarray,
    verts_cam: np.ndarray,
    color: Sequence[float],
    ambient: float = 0.35,
    subpixel_bits: int = 2,
) -> np.ndarray:
    """Lambert-shaded mesh painted over ``image`` (painter's algorithm with anti-aliased
    ``cv2.fillConvexPoly``; ~10x faster than :func:`fitting.render.shade_overlay`'s z-buffer,
    with the same headlight shading ``ambient + (1 - ambient) |n . l|``).

    Args:
        image: (H,W,3) uint8.
        verts_px: (V,2) pixels (pixel centres at ``index + 0.5``).
        depth: (V,) camera-frame depth, metres.
        faces: (F,3) vertex indices.
        verts_cam: (V,3) camera-frame vertices (for the normals).
        color: three floats in [0, 1], applied channel-wise.
        ambient: ambient term.
        subpixel_bits: fractional bits of the polygon coordinates.

    Returns:
        (H,W,3) uint8 copy with the mesh drawn; faces behind the camera are skipped.
    """
    v = verts_cam[faces]
    n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-12
    c = v.mean(1)
    light = -c / (np.linalg.norm(c, axis=1, keepdims=True) + 1e-12)
    shade = ambient + (1 - ambient) * np.abs((n * light).sum(1))
    cols = shade[:, None] * np.asarray(color, dtype=np.float64)[None] * 255.0
    fd = depth[faces]
    ok = (fd > 1e-3).all(1) & np.isfinite(verts_px[faces]).all((1, 2))
    ss = 1 << subpixel_bits
    pts = np.round((verts_px[faces] - 0.5) * ss).astype(np.int32)
    out = np.ascontiguousarray(image.copy())
    for i in np.argsort(-fd.mean(1)):
        if ok[i]:
            cv2.fillConvexPoly(
                out, pts[i], cols[i].tolist(), lineType=cv2.LINE_AA, shift=subpixel_bits
            )
    return out


class SyntheticPool(Dataset):
    """A dataset over a rendered pool (:func:`render_synthetic_pool`), with optional colour
    jitter drawn per access."""

    def __init__(self, pool: dict[str, torch.Tensor], colour_jitter: float = 0.0) -> None:
        self.pool = pool
        self.colour_jitter = colour_jitter

    def __len__(self) -> int:
        return int(self.pool["image"].shape[0])

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        s = {k: v[i] for k, v in self.pool.items()}
        if self.colour_jitter > 0:
            gain = 1.0 + (torch.rand(3, 1, 1) * 2 - 1) * self.colour_jitter
            s["image"] = (s["image"] * gain).clamp(0, 1)
        return s


def crop_geometry(bbox: Sequence[float], crop_scale: float) -> tuple[float, float, float]:
    """(centre x, centre y, side) in pixels of the square crop around ``bbox`` (x, y, w, h)."""
    x, y, w, h = (float(v) for v in bbox)
    side = max(w, h, 1.0) * crop_scale
    return x + w / 2, y + h / 2, side


def crop_image(
    image: np.ndarray,
    cx: float,
    cy: float,
    side: float,
    size: int,
    interpolation: int = cv2.INTER_LINEAR,
) -> np.ndarray:
    """Square crop of ``side`` px centred at (cx, cy) resized to ``size`` px (zero padding)."""
    a = size / side
    m = np.array([[a, 0, size / 2 - a * cx], [0, a, size / 2 - a * cy]], dtype=np.float64)
    return cv2.warpAffine(
        image, m, (size, size), flags=interpolation, borderMode=cv2.BORDER_CONSTANT, borderValue=0
    )


class RealCropDataset(Dataset):
    """Crops of annotated instances (``fitting.readers.Instance``) around their boxes.

    Instances whose class is not among ``class_names`` or that have no box are skipped (with a
    log message). Keypoints and masks are transformed to the crop.
    """

    def __init__(
        self,
        instances: Sequence,
        class_names: Sequence[str],
        size: int,
        mask_size: int = 64,
        crop_scale: float = 1.2,
    ) -> None:
        self.class_names = [c.lower() for c in class_names]
        self.size, self.mask_size, self.crop_scale = size, mask_size, crop_scale
        self.items = []
        for inst in instances:
            name = "human" if inst.body_class == "human" else (inst.family or "")
            if name not in self.class_names and not (
                name == "human" and "person" in self.class_names
            ):
                log.info("skipping %s: class %r not in %s", inst.id, name, self.class_names)
                continue
            if inst.bbox is None:
                log.info("skipping %s: no bounding box", inst.id)
                continue
            self.items.append(inst)

    def __len__(self) -> int:
        return len(self.items)

    def class_index_of(self, inst) -> int:
        """Index of the instance's class in ``class_names``."""
        if inst.body_class == "human":
            return self.class_names.index("human" if "human" in self.class_names else "person")
        return self.class_names.index(inst.family)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        inst = self.items[i]
        s = _empty_sample(self.size, self.mask_size)
        cx, cy, side = crop_geometry(inst.bbox, self.crop_scale)
        img = crop_image(inst.load_image(), cx, cy, side, self.size)
        s["image"] = torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1).float() / 255
        k = inst.num_keypoints
        kp = (
            torch.tensor(np.array(inst.keypoints), dtype=torch.float32)
            - torch.tensor([cx, cy], dtype=torch.float32)
        ) / (side / 2)
        vis = torch.tensor(np.array(inst.confidence), dtype=torch.float32)
        vis = vis * (kp.abs() <= 1.0).all(-1)
        s["keypoints"][:k] = kp
        s["kp_vis"][:k] = vis
        s["class_index"] = torch.tensor(self.class_index_of(inst))
        s["is_human"] = torch.tensor(inst.body_class == "human")
        s["layout_id"] = torch.tensor(LAYOUT_NAMES.index(inst.layout))
        mask = inst.load_mask()
        if mask is not None:
            m = crop_image(
                mask.astype(np.float32), cx, cy, side, self.mask_size, interpolation=cv2.INTER_AREA
            )
            s["mask"] = torch.from_numpy(m)
            s["has_mask"] = torch.tensor(True)
        return s
