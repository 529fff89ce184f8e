"""Fitting batches of instances into label rows, in this process or in worker processes.

:class:`LabelJob` reuses the fitting job of ``scripts/fit.py`` (:class:`fitting.run.FitJob`:
models, priors, :class:`~fitting.pipeline.DeMRFitter`, observations) but writes nothing: it
returns one *row* per instance, ``{"record": {...}, "arrays": {...} | None}``, which the parent
streams into shards (:mod:`fitting.pseudolabel.shards`). :class:`LocalEngine` runs it in
process (``workers <= 1``) or in ``workers`` spawned processes, each with
``torch.set_num_threads(1)`` and its own models; results come back in submission order.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import math
import multiprocessing as mp
import os
import threading
import time
import zlib
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path

import numpy as np
import torch

from fitting.camera import project_perspective
from fitting.problem import BodyParams, FitQuality, Initialisation
from fitting.pseudolabel.config import PseudoLabelConfig
from fitting.pseudolabel.quality import QUALITY_FIELDS
from fitting.readers import AnnotationError, Instance
from fitting.run import FitJob, RunConfig
from fitting.transfer import start_params

__all__ = ["InitFn", "LabelJob", "LocalEngine"]

log = logging.getLogger(__name__)

#: ``init_fn(instances) -> list[BodyParams | Initialisation | None]``: per instance a batch-1
#: (or unbatched) :class:`~fitting.problem.BodyParams` in the fitter's camera frame, optionally
#: wrapped in a one-row :class:`~fitting.problem.Initialisation` with the predicted family, or
#: None (no start).
InitFn = Callable[[list[Instance]], list["BodyParams | Initialisation | None"]]


#: The quality fields a label copies from the fit's record (the rest are the label's own).
_FIT_QUALITY_FIELDS = tuple(
    f for f in QUALITY_FIELDS if f in FitQuality.__dataclass_fields__ and f != "converged"
)


def _start(init, model) -> BodyParams:
    """One instance's start parameters as a batch of 1 for ``model`` (carried over when the
    initialiser made them for another model)."""
    if isinstance(init, Initialisation):
        init = dataclasses.replace(init, params=_as_batch1(init.params))
    else:
        init = _as_batch1(init)
    return start_params(init, model)


def _family(init) -> str | None:
    return init.families[0] if isinstance(init, Initialisation) else None


def _run_config(cfg: PseudoLabelConfig) -> RunConfig:
    return RunConfig(
        human_model=cfg.human_model,
        quadruped_model=cfg.quadruped_model,
        human_shape_prior=cfg.human_shape_prior,
        human_pose_prior=cfg.human_pose_prior,
        quadruped_shape_prior=cfg.quadruped_shape_prior,
        quadruped_pose_prior=cfg.quadruped_pose_prior,
        layout=cfg.layout,
        class_override=cfg.class_override,
        default_family=cfg.default_family,
        batch_size=cfg.batch_size,
        threads=cfg.threads,
        dtype=cfg.dtype,
        mesh_formats=(),
        overlays=False,
        mimic=False,
        fit=cfg.fit,
    )


def _as_batch1(p: BodyParams) -> BodyParams:
    def b(t, dims):
        t = torch.as_tensor(t, dtype=torch.float64)
        return t[None] if t.dim() == dims else t

    return BodyParams(
        b(p.betas, 1),
        b(p.pose, 2),
        b(p.transl, 1),
        torch.as_tensor(p.focal, dtype=torch.float64).reshape(1),
    )


class LabelJob(FitJob):
    """Models, priors and fitter of one process; :meth:`label_batch` fits without writing.

    Args:
        cfg: run options.
        classes: body classes to load models for (``"human"``, ``"quadruped"``).
        init_fn: optional initializer (see :data:`InitFn`).
    """

    def __init__(
        self, cfg: PseudoLabelConfig, classes: set[str], init_fn: InitFn | None = None
    ) -> None:
        super().__init__(_run_config(cfg), Path("."), set(classes))
        self.label_cfg = cfg
        self.init_fn = init_fn

    def model_name(self, body_class: str) -> str:
        return self.models[body_class].name

    def label_batch(self, insts: list[Instance]) -> list[dict]:
        """One row per instance (same order); all of one body class and layout."""
        torch.manual_seed(
            (self.label_cfg.fit.seed * 1_000_003 + zlib.crc32(insts[0].id.encode())) % (2**63)
        )
        cls = insts[0].body_class
        rows: list[dict | None] = [None] * len(insts)
        keep, masks = [], {}
        for i, inst in enumerate(insts):
            try:
                hw = inst.check_image()
                m = (
                    inst.mask.load()
                    if (self.label_cfg.use_masks and inst.mask is not None)
                    else None
                )
                if m is not None and m.shape != tuple(hw):
                    raise AnnotationError(f"mask {m.shape} does not match image {hw}", inst.source)
                masks[i] = m
                keep.append((i, tuple(int(v) for v in hw)))
            except (AnnotationError, OSError, ValueError) as exc:
                rows[i] = self._row_failed(inst, str(exc))
        inits: list = [None] * len(keep)
        if self.init_fn is not None and keep:
            inits = list(self.init_fn([insts[i] for i, _ in keep]))
            if len(inits) != len(keep):
                raise ValueError(
                    f"initializer returned {len(inits)} results for {len(keep)} instances"
                )
        for with_init in (False, True):
            sel = [k for k in range(len(keep)) if (inits[k] is not None) == with_init]
            if not sel:
                continue
            sub = [keep[k] for k in sel]
            sub_insts = [insts[i] for i, _ in sub]
            fams = [_family(inits[k]) for k in sel]
            obs = self.observations(
                sub_insts, [hw for _, hw in sub], [masks[i] for i, _ in sub], fams
            )
            init = None
            if with_init:
                ps = [_start(inits[k], self.models[cls]) for k in sel]
                init = BodyParams(
                    *(
                        torch.cat([getattr(p, f) for p in ps])
                        for f in ("betas", "pose", "transl", "focal")
                    )
                )
            res = self.fitter.fit(obs, cls, init=init, mimic=False)
            init_px = self._project(cls, obs, init) if init is not None else None
            for j, (i, _) in enumerate(sub):
                rows[i] = self._row(insts[i], j, obs, res.primary, init_px)
        return rows  # type: ignore[return-value]

    # ---------------------------------------------------------------- rows
    def _project(self, cls: str, obs, init: BodyParams) -> torch.Tensor:
        model = self.models[cls]
        with torch.no_grad():
            body = model(init.betas.float(), init.pose.float(), init.transl.float())
            kp = body.keypoints(obs.layout).double()
        hw = obs.image_size.double()
        principal = obs.principal_points().double()
        focal = init.focal.double()
        default = self.cfg.fit.focal_factor * hw.max(-1).values
        focal = torch.where(torch.isfinite(focal) & (focal > 0), focal, default)
        return project_perspective(kp, focal, principal)[0]

    def _base(self, inst: Instance, status: str, reason: str) -> dict:
        return {
            "id": inst.id,
            "status": status,
            "accepted": False,
            "reason": reason,
            "body_class": inst.body_class,
            "family": inst.family,
            "model_name": self.model_name(inst.body_class),
            "layout": inst.layout,
            "image": str(inst.image_path),
        }

    def _row_failed(self, inst: Instance, reason: str) -> dict:
        rec = self._base(inst, "failed", reason)
        rec.update(
            has_mask=inst.mask is not None and self.label_cfg.use_masks,
            visible_keypoints=int((inst.confidence > 0).sum()),
            disagreement=math.nan,
        )
        return {"record": rec, "arrays": None}

    def _row(self, inst: Instance, k: int, obs, out, init_px) -> dict:
        q = out.quality[k]
        rec = self._base(inst, q.status, q.reason)
        defined = self.models[inst.body_class].keypoint_defined(obs.layout).bool()
        vis = (obs.confidence[k] > 0) & defined
        quality = {f: getattr(q, f) for f in _FIT_QUALITY_FIELDS}
        quality["converged"] = float(bool(q.converged))
        quality["posture"] = q.posture  # manifest only (shards keep numeric fields)
        # a mask the fitter did not fit (people: ClassSettings.use_masks) is not judged by IoU
        fitted_masks = self.label_cfg.fit.class_settings(inst.body_class).use_masks
        quality["has_mask"] = obs.masks[k] is not None and fitted_masks
        quality["visible_keypoints"] = int(vis.sum())
        disagreement = math.nan
        kp2d = out.keypoints_2d[k].double()
        ipx = np.full(tuple(kp2d.shape), np.nan)
        if init_px is not None:
            ipx = init_px[k].numpy()
            scale = float(obs.bbox[k, 2:].max())
            if vis.any() and scale > 0:
                d = (init_px[k] - kp2d).norm(dim=-1)[vis]
                disagreement = float(d.mean()) / scale
        quality["disagreement"] = disagreement
        rec.update(quality)
        if q.status != "ok":
            return {"record": rec, "arrays": None}
        p = out.params
        arrays = {
            "betas": p.betas[k].numpy(),
            "pose": p.pose[k].numpy(),
            "transl": p.transl[k].numpy(),
            "focal": np.array(float(p.focal[k])),
            "principal": obs.principal_points()[k].numpy(),
            "keypoints_2d": kp2d.numpy(),
            "keypoints": np.asarray(inst.keypoints),
            "confidence": np.asarray(inst.confidence),
            "image_size": obs.image_size[k].numpy(),
            "bbox": obs.bbox[k].numpy(),
            "init_keypoints_2d": ipx,
        }
        return {"record": rec, "arrays": arrays}


# ---------------------------------------------------------------------- worker processes
_WORKER: LabelJob | None = None


def _watch_parent(ppid: int) -> None:
    while True:
        time.sleep(0.5)
        if os.getppid() != ppid:  # the parent died (e.g. SIGKILL): do not linger
            os._exit(1)


def _worker_init(
    cfg: PseudoLabelConfig, classes: set[str], init_fn: InitFn | None, ppid: int
) -> None:
    global _WORKER
    torch.set_num_threads(1)
    threading.Thread(target=_watch_parent, args=(ppid,), daemon=True).start()
    cfg = dataclasses.replace(cfg, threads=0)
    _WORKER = LabelJob(cfg, classes, init_fn)


def _worker_run(batch: list[Instance]) -> list[dict]:
    if _WORKER is None:
        raise RuntimeError("worker not initialised")
    return _WORKER.label_batch(batch)


class LocalEngine:
    """Runs :meth:`LabelJob.label_batch` in process or in ``workers`` spawned processes.

    Args:
        cfg: run options.
        classes: body classes needed.
        init_fn: optional initializer; with ``workers > 1`` it must be picklable (a
            module-level function or a picklable callable object), and runs in the workers.
        workers: processes (``<= 1``: this process).
    """

    def __init__(
        self,
        cfg: PseudoLabelConfig,
        classes: set[str],
        init_fn: InitFn | None = None,
        workers: int = 1,
    ) -> None:
        self.workers = max(1, int(workers))
        self._pool = None
        self._job = None
        if self.workers == 1:
            self._job = LabelJob(cfg, classes, init_fn)
        else:
            ctx = mp.get_context("spawn")
            self._pool = ctx.Pool(
                self.workers,
                initializer=_worker_init,
                initargs=(cfg, set(classes), init_fn, os.getpid()),
            )

    def map(self, batches: Iterable[list[Instance]]) -> Iterator[list[dict]]:
        """Rows of each batch, in the order of ``batches`` (at most 2 batches per worker
        in flight)."""
        if self._job is not None:
            for b in batches:
                yield self._job.label_batch(b)
            return
        pending: collections.deque = collections.deque()
        for b in batches:
            pending.append(self._pool.apply_async(_worker_run, (b,)))
            if len(pending) >= 2 * self.workers:
                yield pending.popleft().get()
        while pending:
            yield pending.popleft().get()

    def close(self) -> None:
        if self._pool is not None:
            self._pool.terminate()
            self._pool.join()
            self._pool = None
