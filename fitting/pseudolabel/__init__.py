"""Large-scale pseudo-labelling: fit SMPL/SMAL bodies to many annotated images, keep the good
fits as 3D labels (``scripts/pseudo_label.py``, ``docs/pseudo_labelling.md``).

:func:`pseudo_label` reads annotations (any :mod:`fitting.readers` format), fits them in
batches with an engine (in-process, local worker processes, or Ray actors), decides
accept/reject per label by :class:`QualityThresholds`, and streams the rows into crash-safe
shards plus ``manifest.jsonl`` (:mod:`fitting.pseudolabel.shards`); a restart continues where a
killed run stopped. :func:`load_accepted_labels` loads the accepted labels as arrays and
:func:`export_for_priors` writes the table ``scripts/build_priors.py table`` reads.
"""

from __future__ import annotations

import dataclasses
import logging
from collections import defaultdict
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from bodymodels.config import save_config
from fitting.pseudolabel.config import ENGINES, PseudoLabelConfig, QualityThresholds
from fitting.pseudolabel.engine_local import InitFn, LocalEngine
from fitting.pseudolabel.quality import QUALITY_FIELDS, decide
from fitting.pseudolabel.shards import (
    MANIFEST,
    ShardStore,
    export_for_priors,
    load_accepted_labels,
    load_labels,
    read_manifest,
)
from fitting.readers import Instance, read_annotations

__all__ = [
    "ENGINES",
    "MANIFEST",
    "QUALITY_FIELDS",
    "InitFn",
    "PseudoLabelConfig",
    "PseudoLabelSummary",
    "QualityThresholds",
    "export_for_priors",
    "load_accepted_labels",
    "load_labels",
    "make_engine",
    "pseudo_label",
    "read_manifest",
]

log = logging.getLogger(__name__)


@dataclass
class PseudoLabelSummary:
    """Outcome of :func:`pseudo_label`.

    Attributes:
        instances: instances read from the annotations (unique ids).
        fitted: instances fitted by this call (the rest were finished earlier).
        accepted / rejected / failed: counts over the whole manifest.
        unreadable: annotation records the reader could not use (listed in the report).
        report: the report written (``report.json`` content), or None.
    """

    instances: int
    fitted: int
    accepted: int
    rejected: int
    failed: int
    unreadable: int
    report: dict | None


def make_engine(cfg: PseudoLabelConfig, classes: set[str], init_fn: InitFn | None = None):
    """The engine ``cfg.engine`` asks for (:class:`LocalEngine` or ``RayEngine``)."""
    if cfg.engine == "ray":
        from fitting.pseudolabel.engine_ray import RayEngine

        return RayEngine(cfg, classes, init_fn, cfg.workers, cfg.address)
    return LocalEngine(cfg, classes, init_fn, cfg.workers)


def _batches(todo: list[Instance], size: int) -> Iterator[list[Instance]]:
    groups: dict[tuple[str, str], list[Instance]] = defaultdict(list)
    for inst in todo:
        groups[(inst.body_class, inst.layout)].append(inst)
    for group in groups.values():
        for s in range(0, len(group), size):
            yield group[s : s + size]


def pseudo_label(
    annotations: str | Path,
    out_dir: str | Path,
    images_dir: str | Path | None = None,
    cfg: PseudoLabelConfig | None = None,
    init_fn: InitFn | None = None,
    progress: bool = True,
    report: bool = True,
) -> PseudoLabelSummary:
    """Pseudo-label every instance of an annotation file (or folder) into ``out_dir``.

    Args:
        annotations: StanfordExtra / COCO / MPII / OpenPose / DeMR simple JSON, or a folder.
        out_dir: output folder; finished instances of an earlier (possibly killed) run in it
            are kept and not refitted.
        images_dir: image folder (default: resolved relative to the annotation file).
        cfg: run options.
        init_fn: optional initializer ``init_fn(instances) -> [BodyParams | None, ...]`` (e.g.
            the regressor); None starts every fit from the fitter's yaw hypotheses. With
            workers or Ray it must be picklable.
        progress: show a progress bar (rate and ETA over all workers).
        report: write ``report.json``, ``histograms.png`` and ``contact_sheet.png``.

    Returns:
        :class:`PseudoLabelSummary`.
    """
    cfg = cfg or PseudoLabelConfig()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    save_config(out / "config.json", cfg)
    insts, failures = read_annotations(
        annotations,
        images_dir,
        layout=cfg.layout,
        class_override=cfg.class_override,
        errors="collect",
        default_family=cfg.default_family,
    )
    unique: dict[str, Instance] = {}
    for inst in insts:
        if inst.id in unique:
            log.warning("duplicate instance id %s (%s); keeping the first", inst.id, inst.source)
            continue
        unique[inst.id] = inst if cfg.use_masks else dataclasses.replace(inst, mask=None)
    for f in failures:
        log.warning("skipping record: %s", f)
    store = ShardStore(out)
    done = store.open()
    if cfg.retry_failed:
        retry = {i for i, r in done.items() if r.get("status") != "ok" and i in unique}
        if retry:
            store.forget(retry)
            done = store.records
    todo = [inst for iid, inst in unique.items() if iid not in done]
    log.info(
        "%d instances (%d finished earlier, %d unreadable records), %d to fit",
        len(unique),
        len(unique) - len(todo),
        len(failures),
        len(todo),
    )
    engine = None
    bar = None
    try:
        if todo:
            engine = make_engine(cfg, {i.body_class for i in todo}, init_fn)
            if progress:
                from tqdm import tqdm

                bar = tqdm(
                    total=len(todo),
                    unit="img",
                    desc="pseudo-labelling",
                    dynamic_ncols=True,
                    smoothing=0.1,
                )
            _stream(engine.map(_batches(todo, cfg.batch_size)), store, cfg, bar)
    finally:
        if bar is not None:
            bar.close()
        if engine is not None:
            engine.close()
        store.close()
    recs = list(store.records.values())
    rep = None
    if report:
        from fitting.pseudolabel.report import write_report

        rep = write_report(out, cfg, [str(f) for f in failures])
    ok = [r for r in recs if r.get("status") == "ok"]
    acc = sum(1 for r in ok if r.get("accepted"))
    return PseudoLabelSummary(
        len(unique), len(todo), acc, len(ok) - acc, len(recs) - len(ok), len(failures), rep
    )


def _stream(results, store: ShardStore, cfg: PseudoLabelConfig, bar) -> None:
    buffers: dict[tuple[str, str], list[dict]] = defaultdict(list)
    failed: list[dict] = []
    n_acc = n_done = 0
    for rows in results:
        for row in rows:
            rec = row["record"]
            nb = int(row["arrays"]["betas"].shape[-1]) if row["arrays"] is not None else 0
            acc, why = decide(rec["status"], rec.get("reason", ""), rec, nb, cfg.quality)
            rec["accepted"], rec["reason"] = acc, why
            n_acc += acc
            if row["arrays"] is None:
                failed.append(rec)
            else:
                buffers[(rec["model_name"], rec["layout"])].append(row)
        for buf in buffers.values():
            while len(buf) >= cfg.shard_size:
                store.commit(buf[: cfg.shard_size], failed)
                del buf[: cfg.shard_size]
                failed = []
        if len(failed) >= cfg.shard_size:
            store.commit([], failed)
            failed = []
        n_done += len(rows)
        if bar is not None:
            bar.update(len(rows))
            bar.set_postfix(accepted=f"{n_acc}/{n_done}", refresh=False)
    for buf in buffers.values():
        if buf:
            store.commit(buf, failed)
            failed = []
    if failed:
        store.commit([], failed)
