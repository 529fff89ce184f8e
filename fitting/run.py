"""The offline recovery job behind ``scripts/fit.py``: annotations in, fits and a report out.

Per instance it writes into ``OUT/instances/``: ``<id>.npz`` (parameters), ``<id>.json`` (the
record: class, camera, parameters, quality, metrics, fitted 2D/3D keypoints, 3D joints, file
names), meshes (``<id>.obj`` / ``.ply`` / ``.glb``, camera frame, metres), the mimic mesh
(``<id>_mimic.*``), ``<id>_overlay.png``, the multi-view picture ``<id>_views.png``
(:mod:`fitting.views`) and the page viewer's copy of the GLB (``<id>.glb.js``). For the run:
``summary.json``, ``summary.csv`` and ``index.html``. Every file is written atomically and the
JSON record last, so an instance is finished exactly when its record exists: a re-run skips
those (unless ``overwrite``).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import re
from collections import defaultdict
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch

from bodymodels import BodyModel, load_model
from bodymodels.atomic import (
    atomic_savez,
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_text,
)
from bodymodels.export import save_mesh
from bodymodels.layouts import get_layout
from fitting.camera import project_perspective
from fitting.config import FitConfig
from fitting.defaults import model_priors
from fitting.metrics import pck
from fitting.overlay import draw_overlay
from fitting.pipeline import DeMRFitter, PipelineOutput
from fitting.problem import BodyParams, Initialisation, Observations
from fitting.readers import AnnotationError, Instance, read_annotations
from fitting.render import coverage_mask
from fitting.report import glb_script, write_reports
from fitting.transfer import start_params
from fitting.views import draw_views

__all__ = ["FitJob", "RunConfig", "RunSummary", "resolve_holdout", "run_fit"]

log = logging.getLogger(__name__)

INSTANCE_DIR = "instances"


@dataclass
class RunConfig:
    """Options of a fitting run (``scripts/fit.py``)."""

    human_model: str = field(
        default="human",
        metadata={
            "help": "human model: a file path, 'smpl' (official, required), 'human' (official if "
            "registered, else built-in) or 'builtin_human'"
        },
    )
    quadruped_model: str = field(
        default="quadruped",
        metadata={
            "help": "quadruped model: a file path, 'smal', 'quadruped' or 'builtin_quadruped'"
        },
    )
    human_shape_prior: str | None = field(
        default=None,
        metadata={
            "help": "shape prior file for the human model (scripts/build_priors.py); unset: "
            "the shipped default (standard normal for humans)"
        },
    )
    human_pose_prior: str | None = field(
        default=None,
        metadata={
            "help": "pose prior file for the human model (scripts/build_priors.py "
            "human-pose-prior, part-pose, pose-fits or smplify-gmm) for the joints it covers; "
            "unset: the shipped prior learned from CMU motion capture "
            "(priors/data/demr_human_pose_prior.npz); 'none': the L2 pose prior on every joint",
            "parse": str,  # 'none' stays the word (unset is the shipped prior)
        },
    )
    quadruped_shape_prior: str | None = field(
        default=None,
        metadata={
            "help": "shape prior file for the quadruped model (scripts/build_priors.py); "
            "unset: the prior shipped for the model"
        },
    )
    quadruped_pose_prior: str | None = field(
        default=None,
        metadata={
            "help": "pose prior of the quadruped model: unset (or 'default') the shipped "
            "posture prior (priors/data/demr_quadruped_posture_prior.npz times the tail-"
            "carriage factor demr_quadruped_tail_prior.npz, scripts/build_priors.py "
            "quadruped-postures); a file (scripts/build_priors.py part-pose, "
            "pose-fits or smal-official --pose) for the joints it covers, the posture prior "
            "staying on the others; 'none': the L2 pose prior on every joint",
            "parse": str,  # 'none' stays the word (unset is the shipped prior)
        },
    )
    layout: str | None = field(
        default=None,
        metadata={"help": "keypoint layout of the annotations when it cannot be recognised"},
    )
    class_override: str | None = field(
        default=None,
        metadata={"help": "class of every instance (person, dog, horse, cow, cat, ...)"},
    )
    default_family: str = field(
        default="dog", metadata={"help": "family for animals of unknown species"}
    )
    focal_px: float | None = field(
        default=None,
        metadata={
            "help": "camera focal length in pixels for every image (overrides the annotation's "
            "'camera' / 'cam_param'); unset: the annotation's, else --fit-focal-factor times "
            "the longer image side"
        },
    )
    principal: tuple[float, ...] = field(
        default=(),
        metadata={
            "help": "camera principal point 'X,Y' in pixels, image frame (pixel centres at "
            "index + 0.5), for every image (overrides the annotation's); unset: the "
            "annotation's, else the image centre"
        },
    )
    holdout: tuple[str, ...] = field(
        default=(),
        metadata={
            "help": "keypoints (names or 0-based indices of the input layout) left out of the "
            "objective and only evaluated"
        },
    )
    batch_size: int = field(default=16, metadata={"help": "instances fitted together"})
    sequence: bool = field(
        default=False,
        metadata={
            "help": "the instances are the frames of a video of one subject, in the order of "
            "their image paths (one instance per image, per class and layout): they are "
            "fitted together as one batch with one shape and temporal smoothness "
            "(--fit-sequence-iterations, --fit-weights-temporal); resuming refits a sequence "
            "unless all its frames are finished"
        },
    )
    threads: int = field(
        default=1,
        metadata={
            "help": "torch CPU threads (0: torch's default); fitting's many small tensor "
            "operations run fastest on one thread"
        },
    )
    device: str = field(
        default="cpu", metadata={"help": "torch device for fitting: cpu, cuda, cuda:1, mps, ..."}
    )
    dtype: str = field(
        default="float32",
        metadata={
            "help": "precision of the models and the fit: float32 or float64. In float32 an "
            "image's fit depends on the images batched with it (--batch-size, a resumed run): "
            "rounding differences of batched products grow through the fit to ~0.01-0.1 rad of "
            "pose and can flip a near-tie between postures or ear carriages; float64 fits are "
            "the same alone or batched (to ~1e-10 rad) for ~7% more CPU time (one-image "
            "quadruped keypoint+mask fits)"
        },
    )
    overwrite: bool = field(default=False, metadata={"help": "refit finished instances"})
    mesh_formats: tuple[str, ...] = field(
        default=("obj", "glb"), metadata={"help": "mesh files per instance (obj, ply, glb)"}
    )
    overlays: bool = field(default=True, metadata={"help": "write overlay PNGs"})
    views: bool = field(
        default=True,
        metadata={
            "help": "write per instance the multi-view picture (<id>_views.png: the mesh from the "
            "camera, the side and above) and the page's 3D viewer data (<id>.glb.js, with a "
            "glb mesh); --no-views for large runs (bench/bench_views.py measures the cost)"
        },
    )
    mimic: bool = field(
        default=True, metadata={"help": "also fit the other class's body to the sub-keypoints"}
    )
    init: str = field(
        default="regressor",
        metadata={
            "help": "initialisation: 'regressor' (the learned DeMR regressor, when one is "
            "available) or 'keypoints' (yaw hypotheses with closed-form placement)"
        },
    )
    regressor: str | None = field(
        default=None,
        metadata={
            "help": "regressor checkpoint for --init regressor (scripts/train_regressor.py, full "
            "or --export; e.g. one trained for official SMPL/SMAL files); unset: the shipped one"
        },
    )
    fit: FitConfig = field(default_factory=FitConfig)


@dataclass
class RunSummary:
    """Outcome of :func:`run_fit`: per-instance records and the aggregate metrics."""

    records: list[dict]
    aggregate: dict


def resolve_holdout(names: Iterable[str], layout: str) -> np.ndarray:
    """(K,) bool mask of held-out keypoints given names or 0-based indices of ``layout``."""
    lay = get_layout(layout)
    mask = np.zeros(lay.num_keypoints, bool)
    for n in names:
        n = str(n).strip()
        if not n:
            continue
        if n.isdigit():
            k = int(n)
            if k >= lay.num_keypoints:
                raise ValueError(
                    f"holdout index {k} out of range for {layout} ({lay.num_keypoints} keypoints)"
                )
            mask[k] = True
        else:
            mask[lay.index(n)] = True
    return mask


def natural_key(text: str) -> list:
    """Sort key that orders embedded numbers by value (``frame_2`` before ``frame_10``)."""
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", text)]


def _sequences(
    groups: dict[tuple[str, str], list[Instance]], finished: dict[str, dict]
) -> dict[tuple[str, str], list[Instance]]:
    """The frames of each (class, layout) sequence in image-path order; a sequence whose
    frames are all finished is dropped (its records stay), any other is refitted whole (its
    finished records are dropped). One instance per image, else a ValueError names them."""
    out: dict[tuple[str, str], list[Instance]] = {}
    for key, group in groups.items():
        frames = sorted(group, key=lambda x: natural_key(str(x.image_path)))
        seen: dict[str, str] = {}
        for x in frames:
            other = seen.setdefault(str(x.image_path), x.id)
            if other != x.id:
                raise ValueError(
                    f"--sequence needs one {key[0]} instance per image, but {x.image_path} "
                    f"has {other!r} and {x.id!r}"
                )
        if all(x.id in finished for x in frames):
            continue
        for x in frames:
            finished.pop(x.id, None)
        out[key] = frames
    return out


def camera_intrinsics(inst: Instance, size, cfg: RunConfig) -> dict:
    """The camera of one instance's fit and where each part came from.

    Args:
        inst: the instance (its annotated ``camera``, if any).
        size: its image (H, W) in pixels.
        cfg: the run's options (``focal_px``, ``principal`` override the annotation).

    Returns:
        ``{"focal": px, "principal": [x, y] px image frame, "focal_source": ...,
        "principal_source": ...}``, sources one of ``"command line"``, the annotation field
        (e.g. ``"image 'cam_param'"``), or ``"default"``.
    """
    h, w = size
    cam = inst.camera
    if cfg.focal_px is not None:
        focal, f_src = float(cfg.focal_px), "command line"
    elif cam is not None and cam.focal is not None:
        focal, f_src = cam.focal, f"annotation {cam.source}"
    else:
        focal, f_src = cfg.fit.focal_factor * max(h, w), "default"
    if cfg.principal:
        principal, c_src = [float(v) for v in cfg.principal], "command line"
    elif cam is not None and cam.principal is not None:
        principal, c_src = list(cam.principal), f"annotation {cam.source}"
    else:
        principal, c_src = [w / 2, h / 2], "default"
    return {
        "focal": focal,
        "principal": principal,
        "focal_source": f_src,
        "principal_source": c_src,
    }


def _record_path(out: Path, iid: str) -> Path:
    return out / INSTANCE_DIR / f"{iid}.json"


def _failed(inst_id: str, image: str, cls: str | None, reason: str) -> dict:
    return {
        "id": inst_id,
        "image": image,
        "class": cls,
        "status": "failed",
        "reason": reason,
        "metrics": {},
        "files": {},
    }


#: ``init_fn(instances, body_class) -> BodyParams | Initialisation | None``: start parameters
#: (camera frame, one row per instance), optionally with predicted families
Initializer = Callable[[list[Instance], str], "BodyParams | Initialisation | None"]


def _takes_prediction(inst: Instance, predicted: str | None) -> bool:
    """Whether a predicted family replaces ``inst``'s: only where the annotation named no
    species (no family, or the reader's fallback)."""
    return bool(predicted) and (not inst.family or inst.family_assumed)


class FitJob:
    """Models, priors and fitter of a run; fits batches of instances of one class and layout.

    :meth:`fit_batch` fits and writes the per-instance outputs; :meth:`observations` builds
    the fitter's input from instances (reused by :mod:`fitting.pseudolabel`).
    """

    def __init__(
        self, cfg: RunConfig, out: Path, classes: set[str], initializer: Initializer | None = None
    ) -> None:
        self.cfg, self.out = cfg, out
        self.initializer = initializer if cfg.init == "regressor" else None
        if cfg.threads > 0:
            torch.set_num_threads(cfg.threads)
        torch.manual_seed(cfg.fit.seed)
        try:
            self.device = torch.device(cfg.device)
            torch.empty(1, device=self.device)
        except (RuntimeError, AssertionError) as exc:
            raise ValueError(f"device {cfg.device!r} is not usable here: {exc}") from None
        self.dtype = fit_dtype(cfg.dtype)
        self.models: dict[str, BodyModel] = {}
        self.priors: dict[str, tuple] = {}
        if cfg.mimic:
            classes = classes | {"human", "quadruped"}
        for cls, spec in (("human", cfg.human_model), ("quadruped", cfg.quadruped_model)):
            if cls not in classes:
                continue
            model = BodyModel(load_model(spec), self.dtype).to(self.device)
            self.models[cls] = model
            paths = {
                "human": (cfg.human_shape_prior, cfg.human_pose_prior),
                "quadruped": (cfg.quadruped_shape_prior, cfg.quadruped_pose_prior),
            }[cls]
            self.priors[cls] = tuple(
                None if p is None else p.to(self.device) for p in model_priors(model, *paths)
            )
            log.info("%s model: %s (%d vertices)", cls, model.name, model.num_vertices)
        self.fitter = DeMRFitter(
            self.models,
            cfg.fit,
            {c: p[0] for c, p in self.priors.items()},
            {c: p[1] for c, p in self.priors.items()},
            {c: p[2] for c, p in self.priors.items()},
        )

    # ---------------------------------------------------------------- one batch
    def fit_batch(self, insts: list[Instance]) -> list[dict]:
        cls = insts[0].body_class
        model = self.models[cls]
        records: dict[int, dict] = {}
        images, masks, keep = {}, {}, []
        for i, inst in enumerate(insts):
            try:
                hw = inst.check_image()
                images[i] = inst.load_image() if self.cfg.overlays else None
                masks[i] = inst.mask.load() if inst.mask is not None else None
                if masks[i] is not None and masks[i].shape != tuple(hw):
                    raise AnnotationError(
                        f"mask {masks[i].shape} does not match image {hw}", inst.source
                    )
                keep.append((i, hw))
            except (AnnotationError, OSError, ValueError) as exc:
                records[i] = _failed(inst.id, str(inst.image_path), inst.family or cls, str(exc))
        if keep:
            sub = [insts[i] for i, _ in keep]
            init = self.initializer(sub, cls) if self.initializer is not None else None
            families = init.families if isinstance(init, Initialisation) else None
            init = start_params(init, model)  # carried over when made for another model
            obs = self.observations(
                sub, [hw for _, hw in keep], [masks[i] for i, _ in keep], families
            )
            result = self.fitter.fit(obs, cls, init=init, mimic=self.cfg.mimic)
            for k, (i, _hw) in enumerate(keep):
                records[i] = self._write_instance(
                    insts[i], k, obs, result, images.get(i), masks[i], model
                )
                if families is not None and _takes_prediction(insts[i], families[k]):
                    records[i]["predicted_family"] = families[k]
        return [records[i] for i in range(len(insts))]

    def observations(
        self, insts: list[Instance], sizes, masks, predicted: list[str | None] | None = None
    ) -> Observations:
        """Fitter input for instances of one class and layout.

        Args:
            insts: the instances.
            sizes: their image sizes (H, W).
            masks: per instance an (H,W) bool mask or None.
            predicted: optional predicted family per instance (a learned initialiser's
                classifier), used where the annotation gives none; a family the shape prior
                does not know, like an unknown one, leaves the prior's best-fitting class.
        """
        layout = insts[0].layout
        hold = resolve_holdout(self.cfg.holdout, layout)
        kp = torch.tensor(np.stack([x.keypoints for x in insts]), dtype=torch.float64)
        ev = torch.tensor(np.stack([x.confidence for x in insts]), dtype=torch.float64)
        conf = ev.clone()
        conf[:, torch.as_tensor(hold)] = 0.0
        boxes = []
        for x, (h, w) in zip(insts, sizes, strict=True):
            if x.bbox is not None and x.bbox[2] > 0 and x.bbox[3] > 0:
                boxes.append(x.bbox)
            else:
                vis = x.confidence > 0
                if vis.sum() >= 2:
                    lo, hi = x.keypoints[vis].min(0), x.keypoints[vis].max(0)
                    boxes.append((*lo, *(hi - lo)))
                else:
                    boxes.append((0.0, 0.0, float(w), float(h)))
        cams = [camera_intrinsics(x, hw, self.cfg) for x, hw in zip(insts, sizes, strict=True)]
        cls_idx = None
        prior = self.priors[insts[0].body_class][0]
        if prior is not None:
            idx = []
            for k, x in enumerate(insts):
                fam = x.family
                if predicted is not None and _takes_prediction(x, predicted[k]):
                    fam = predicted[k]
                try:
                    idx.append(prior.class_index(fam) if fam else -1)
                except (KeyError, ValueError):
                    idx.append(-1)
            cls_idx = torch.tensor(idx)
        return Observations(
            layout=layout,
            keypoints=kp,
            confidence=conf,
            eval_confidence=ev,
            image_size=torch.tensor(sizes, dtype=torch.float64),
            bbox=torch.tensor(boxes, dtype=torch.float64),
            masks=list(masks),
            class_index=cls_idx,
            focal=torch.tensor([c["focal"] for c in cams], dtype=torch.float64),
            principal=torch.tensor([c["principal"] for c in cams], dtype=torch.float64),
            sequence_ids=torch.zeros(len(insts), dtype=torch.long) if self.cfg.sequence else None,
        )

    # ---------------------------------------------------------------- outputs
    def _write_instance(
        self,
        inst: Instance,
        k: int,
        obs: Observations,
        res: PipelineOutput,
        image: np.ndarray | None,
        mask: np.ndarray | None,
        model: BodyModel,
    ) -> dict:
        q = res.primary.quality[k]
        cls = inst.family or inst.body_class
        if q.status != "ok":
            return _failed(inst.id, str(inst.image_path), cls, q.reason)
        d = self.out / INSTANCE_DIR
        p = res.primary.params
        with torch.no_grad():
            body = model(
                p.betas[k : k + 1].float().to(self.device),
                p.pose[k : k + 1].float().to(self.device),
                p.transl[k : k + 1].float().to(self.device),
            )
        verts = body.vertices[0].double().cpu()
        h, w = (int(v) for v in obs.image_size[k])
        cam = camera_intrinsics(inst, (h, w), self.cfg)
        principal = obs.principal_points()[k : k + 1].double()
        vpx, depth = project_perspective(verts[None], p.focal[k : k + 1].double(), principal)
        files: dict[str, str] = {}
        for fmt in self.cfg.mesh_formats:
            files[f"mesh_{fmt}"] = save_mesh(
                d / f"{inst.id}.{fmt}", verts.numpy(), model.faces.cpu().numpy()
            ).name
        metrics = self._metrics(inst, k, obs, res, vpx, depth, mask, model)
        mimic, mimic_mesh = None, None
        arrays = {
            "betas": p.betas[k].numpy(),
            "pose": p.pose[k].numpy(),
            "transl": p.transl[k].numpy(),
            "focal": np.array(float(p.focal[k])),
            "vertices": verts.numpy().astype(np.float32),
        }
        if res.mimic is not None and res.mimic.quality[k].status == "ok":
            mp, mq = res.mimic.params, res.mimic.quality[k]
            other = "quadruped" if inst.body_class == "human" else "human"
            mm = self.models[other]
            with torch.no_grad():
                mb = mm(
                    mp.betas[k : k + 1].float().to(self.device),
                    mp.pose[k : k + 1].float().to(self.device),
                    mp.transl[k : k + 1].float().to(self.device),
                )
            for fmt in self.cfg.mesh_formats:
                files[f"mimic_mesh_{fmt}"] = save_mesh(
                    d / f"{inst.id}_mimic.{fmt}",
                    mb.vertices[0].cpu().numpy(),
                    mm.faces.cpu().numpy(),
                    color=(120, 160, 255),
                ).name
            mimic_mesh = (mb.vertices[0].double().cpu().numpy(), mm.faces.cpu().numpy())
            mimic = {
                "model": mm.name,
                "layout": res.mimic_layout,
                "params": {"betas": mp.betas[k], "pose": mp.pose[k], "transl": mp.transl[k]},
                "quality": dataclasses.asdict(mq),
            }
            arrays.update(
                mimic_betas=mp.betas[k].numpy(),
                mimic_pose=mp.pose[k].numpy(),
                mimic_transl=mp.transl[k].numpy(),
            )
        atomic_savez(d / f"{inst.id}.npz", arrays)
        files["params"] = f"{inst.id}.npz"
        if image is not None:
            hold = resolve_holdout(self.cfg.holdout, inst.layout)
            pic = draw_overlay(
                image,
                vpx[0].numpy(),
                depth[0].numpy(),
                verts.numpy(),
                model.faces.cpu().numpy(),
                inst.layout,
                inst.keypoints,
                inst.confidence,
                res.primary.keypoints_2d[k].numpy(),
                hold,
                mask,
            )
            ok, png = cv2.imencode(".png", cv2.cvtColor(pic, cv2.COLOR_RGB2BGR))
            if ok:
                atomic_write_bytes(d / f"{inst.id}_overlay.png", png.tobytes())
                files["overlay"] = f"{inst.id}_overlay.png"
        if self.cfg.views:
            files.update(
                self._write_views(inst, k, obs, res, verts.numpy(), model, mimic_mesh, files)
            )
        quality = dataclasses.asdict(q)
        quality["score"] = _score(metrics)
        record = {
            "id": inst.id,
            "image": str(inst.image_path),
            "class": cls,
            "body_class": inst.body_class,
            "layout": inst.layout,
            "status": "ok",
            "reason": "",
            "source": str(inst.source),
            "model": model.name,
            "camera": {
                "focal": float(p.focal[k]),
                "principal": principal[0].tolist(),
                "focal_source": cam["focal_source"]
                + (" (then optimised)" if self.cfg.fit.optimise_focal else ""),
                "principal_source": cam["principal_source"],
                "image_size": [h, w],
                "frame": "camera: +X right, +Y down, +Z forward",
            },
            "params": {"betas": p.betas[k], "pose": p.pose[k], "transl": p.transl[k]},
            "quality": quality,
            "metrics": metrics,
            "keypoints_2d": res.primary.keypoints_2d[k],
            "keypoints_3d": res.primary.keypoints_3d[k],
            "joints_3d": res.primary.joints_3d[k],
            "mimic": mimic,
            "files": files,
        }
        record = _to_lists(record)
        atomic_write_json(_record_path(self.out, inst.id), record)
        return record

    def _write_views(self, inst, k, obs, res, verts, model, mimic_mesh, files) -> dict[str, str]:
        """Write ``<id>_views.png`` (fitting/views.py) and, for the instance's GLB meshes
        (``files["mesh_glb"]``, ``files["mimic_mesh_glb"]``), the page viewer's ``<id>.glb.js``
        and ``<id>_mimic.glb.js``; returns their ``files`` entries."""
        d = self.out / INSTANCE_DIR
        out = {}
        for mesh, key in (("mesh_glb", "viewer_glb_js"), ("mimic_mesh_glb", "viewer_mimic_glb_js")):
            if mesh in files:
                name = Path(files[mesh]).stem + ".glb.js"
                glb = (d / files[mesh]).read_bytes()
                atomic_write_text(d / name, glb_script(files[mesh], glb))
                out[key] = name
        try:
            pic = draw_views(
                verts,
                model.faces.cpu().numpy(),
                float(res.primary.params.focal[k]),
                obs.principal_points()[k].numpy(),
                inst.keypoints,
                obs.confidence[k].numpy(),
                res.primary.keypoints_3d[k].double().cpu().numpy(),
                mimic=mimic_mesh,
            )
        except ValueError as exc:  # e.g. a body behind the camera: no picture, the fit stays
            log.warning("%s: no views picture: %s", inst.id, exc)
            return out
        ok, png = cv2.imencode(".png", cv2.cvtColor(pic, cv2.COLOR_RGB2BGR))
        if not ok:
            log.warning("%s: the views picture could not be encoded", inst.id)
            return out
        atomic_write_bytes(d / f"{inst.id}_views.png", png.tobytes())
        return {"views": f"{inst.id}_views.png", **out}

    def _metrics(self, inst, k, obs, res, vpx, depth, mask, model) -> dict:
        gt = obs.keypoints[k : k + 1]
        pred = res.primary.keypoints_2d[k : k + 1].double()
        defined = torch.isfinite(pred).all(-1)  # keypoints the model defines (others are NaN)
        ev = (obs.eval_confidence[k : k + 1] > 0) & defined
        fitted = (obs.confidence[k : k + 1] > 0) & defined
        held = ev & ~fitted
        if mask is not None and mask.any():
            norm = torch.tensor([math.sqrt(float(mask.sum()))], dtype=torch.float64)
            cov = coverage_mask(vpx, model.faces.cpu(), mask.shape)[0].numpy()
            iou = float((cov & mask).sum() / max(1, (cov | mask).sum()))
        else:
            norm = obs.bbox[k : k + 1, 2:].max(-1).values
            iou = float("nan")
        err = (pred - gt).norm(dim=-1)[0]
        out = {
            "iou": iou,
            "pck@0.1": float(pck(pred, gt, ev, 0.1, norm)[0]),
            "pck@0.15": float(pck(pred, gt, ev, 0.15, norm)[0]),
            "kp_err_px": float(err[ev[0]].mean()) if ev.any() else float("nan"),
            "fitted_pck@0.15": float(pck(pred, gt, fitted, 0.15, norm)[0]),
            "pck_norm": "sqrt(mask area)" if mask is not None and mask.any() else "bbox max side",
        }
        if held.any():
            out["holdout_pck@0.15"] = float(pck(pred, gt, held, 0.15, norm)[0])
            out["holdout_pck@0.1"] = float(pck(pred, gt, held, 0.1, norm)[0])
        return out


def _score(metrics: dict) -> float:
    """Quality score in [0, 1] (higher is better): fitted-keypoint PCK@0.15 times IoU if known."""
    s = metrics.get("fitted_pck@0.15", float("nan"))
    iou = metrics.get("iou", float("nan"))
    if math.isfinite(iou):
        s = s * iou
    return float(s) if math.isfinite(s) else 0.0


def _to_lists(obj):
    if isinstance(obj, dict):
        return {k: _to_lists(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_to_lists(v) for v in obj]
    if torch.is_tensor(obj):
        return obj.detach().cpu().tolist()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    return obj


#: ``RunConfig.dtype`` names and their torch dtypes.
FIT_DTYPES = {"float32": torch.float32, "float64": torch.float64}


def fit_dtype(name: str) -> torch.dtype:
    """The torch dtype of a ``RunConfig.dtype`` name; ValueError for any other."""
    if name not in FIT_DTYPES:
        raise ValueError(f"dtype {name!r} is not one of {sorted(FIT_DTYPES)}")
    return FIT_DTYPES[name]


def run_fit(
    annotations: str | Path,
    out_dir: str | Path,
    images_dir: str | Path | None = None,
    cfg: RunConfig | None = None,
    progress: bool = True,
    initializer: Initializer | None = None,
) -> RunSummary:
    """Fit every instance of an annotation file (or folder) and write the results.

    Args:
        annotations: StanfordExtra / COCO / MPII / OpenPose / DeMR simple JSON, or a folder.
        out_dir: output folder (created; finished instances in it are skipped unless
            ``cfg.overwrite``).
        images_dir: image folder (default: resolved relative to the annotation file).
        cfg: run options.
        progress: show a progress bar.
        initializer: learned initialisation (e.g. the DeMR regressor's), used when
            ``cfg.init == "regressor"``; without one the keypoint initialisation is used.

    Returns:
        :class:`RunSummary` of all instances (including earlier runs' finished ones).
    """
    cfg = cfg or RunConfig()
    fit_dtype(cfg.dtype)  # a bad option fails before anything is read or written
    out = Path(out_dir)
    (out / INSTANCE_DIR).mkdir(parents=True, exist_ok=True)
    insts, failures = read_annotations(
        annotations,
        images_dir,
        layout=cfg.layout,
        class_override=cfg.class_override,
        errors="collect",
        default_family=cfg.default_family,
    )
    records: dict[str, dict] = {}
    for f in failures:
        iid = f"unreadable_{len(records)}"
        records[iid] = _failed(iid, "", None, str(f))
        log.warning("skipping record: %s", f)
    todo: dict[tuple[str, str], list[Instance]] = defaultdict(list)
    for inst in insts:
        rp = _record_path(out, inst.id)
        if rp.exists() and not cfg.overwrite:
            try:
                rec = json.loads(rp.read_text())
                if rec.get("status") == "ok":  # failed instances are retried
                    records[inst.id] = rec
                    if not cfg.sequence:
                        continue
            except (OSError, ValueError):
                log.warning("%s is unreadable; refitting %s", rp, inst.id)
        todo[(inst.body_class, inst.layout)].append(inst)
    if cfg.sequence:
        todo = _sequences(todo, records)
    n_todo = sum(len(v) for v in todo.values())
    log.info(
        "%d instances (%d finished earlier, %d unreadable records), %d to fit",
        len(insts),
        len(insts) - n_todo,
        len(failures),
        n_todo,
    )
    if cfg.init not in ("regressor", "keypoints"):
        raise ValueError(f"init must be 'regressor' or 'keypoints', got {cfg.init!r}")
    if cfg.principal and len(cfg.principal) != 2:
        raise ValueError(f"principal must be 'X,Y' (2 numbers), got {cfg.principal!r}")
    if cfg.focal_px is not None and not cfg.focal_px > 0:
        raise ValueError(f"focal_px must be a positive number of pixels, got {cfg.focal_px!r}")
    if cfg.init == "regressor" and initializer is None:
        log.info("no regressor available: using the keypoint initialisation")
    job = FitJob(cfg, out, {c for c, _ in todo}, initializer) if n_todo else None
    bar = None
    if progress and n_todo:
        from tqdm import tqdm

        bar = tqdm(total=n_todo, unit="inst", desc="fitting", dynamic_ncols=True)
    for group in todo.values():
        size = len(group) if cfg.sequence else cfg.batch_size  # a sequence is one batch
        for s in range(0, len(group), size):
            batch = group[s : s + size]
            for inst, rec in zip(batch, job.fit_batch(batch), strict=True):
                records[inst.id] = rec
                if rec["status"] != "ok":
                    log.warning("%s failed: %s", inst.id, rec["reason"])
                    atomic_write_json(_record_path(out, inst.id), rec)
            if bar is not None:
                bar.update(len(batch))
    if bar is not None:
        bar.close()
    ordered = [records[i.id] for i in insts if i.id in records]
    ordered += [r for k, r in records.items() if k.startswith("unreadable_")]
    aggregate = write_reports(out, ordered)
    return RunSummary(ordered, aggregate)
