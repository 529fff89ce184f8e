"""Training loop of the DeMR regressor (library; ``scripts/train_regressor.py`` is the CLI).

Mixed heterogeneous batches are drawn uniformly from the synthetic pool and any real datasets.
Checkpoints (``out_dir/checkpoint.pt``, written atomically) hold the resolved config, model,
optimizer, step and RNG states; :func:`train` resumes from one when present. Progress goes to
``out_dir/losses.csv`` and ``out_dir/losses.png``.
"""

from __future__ import annotations

import csv
import dataclasses
import logging
import math
import random
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import ConcatDataset, DataLoader, Subset, default_collate

from bodymodels.atomic import atomic_write, atomic_write_bytes
from bodymodels.config import _from_dict
from bodymodels.model import BodyModel
from bodymodels.resolve import load_model
from regressor.backbone import load_backbone_weights
from regressor.data import DataConfig, RealCropDataset, SyntheticPool, render_synthetic_pool
from regressor.losses import DeMRLoss, LossConfig
from regressor.model import DeMRNet, ModelConfig, count_parameters

__all__ = [
    "TrainConfig",
    "ABLATIONS",
    "apply_ablation",
    "build_models",
    "build_loss",
    "train",
    "save_checkpoint",
    "load_checkpoint",
    "load_regressor",
    "export_compact",
]

log = logging.getLogger(__name__)

#: ablation name -> (sub-keypoint setting or None to keep, CSBN)
ABLATIONS = {"naive": (0, False), "sub": (None, False), "full": (None, True)}


@dataclass
class TrainConfig:
    """Regressor training run."""

    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    data: DataConfig = field(default_factory=DataConfig)
    out_dir: str = field(default="runs/regressor", metadata={"help": "output folder"})
    ablation: str = field(
        default="full",
        metadata={
            "help": "naive (no sub-keypoints, no CSBN), sub (+sub-keypoints), full (+sub+CSBN)"
        },
    )
    steps: int = field(default=20000, metadata={"help": "optimisation steps"})
    batch_size: int = field(default=64, metadata={"help": "samples per batch"})
    lr: float = field(default=5e-5, metadata={"help": "AdamW learning rate"})
    weight_decay: float = field(default=1e-4, metadata={"help": "AdamW weight decay"})
    seed: int = field(default=0, metadata={"help": "random seed"})
    threads: int = field(default=2, metadata={"help": "torch CPU threads"})
    log_every: int = field(default=10, metadata={"help": "steps between CSV rows"})
    checkpoint_every: int = field(default=100, metadata={"help": "steps between checkpoints"})
    time_limit_min: float = field(
        default=0.0,
        metadata={
            "help": "stop (with a checkpoint) after this many minutes of training; 0: no limit"
        },
    )
    backbone_weights: str | None = field(
        default=None,
        metadata={"help": "torchvision-style ResNet state dict to initialise the backbone"},
    )
    device: str = field(default="cpu", metadata={"help": "torch device"})


def apply_ablation(cfg: TrainConfig) -> TrainConfig:
    """``cfg`` with the ablation switch applied to the sub-keypoint setting and CSBN."""
    if cfg.ablation not in ABLATIONS:
        raise ValueError(f"ablation must be one of {sorted(ABLATIONS)}, got {cfg.ablation!r}")
    sub, csbn = ABLATIONS[cfg.ablation]
    loss = cfg.loss if sub is None else dataclasses.replace(cfg.loss, subkeypoints=sub)
    if cfg.ablation != "naive" and loss.subkeypoints == 0:
        loss = dataclasses.replace(loss, subkeypoints=10)
    return dataclasses.replace(cfg, loss=loss, model=dataclasses.replace(cfg.model, csbn=csbn))


def build_models(mcfg: ModelConfig) -> tuple[BodyModel, BodyModel]:
    """(human, quadruped) body models named by the config."""
    return (BodyModel(load_model(mcfg.human_model)), BodyModel(load_model(mcfg.quadruped_model)))


def _shape_prior(animal: BodyModel):
    from priors.io import default_shape_prior

    try:
        return default_shape_prior(animal.name)
    except (ValueError, KeyError, FileNotFoundError) as err:
        log.warning("no quadruped shape prior (%s); L_sh^a falls back to L2", err)
        return None


def build_loss(cfg: TrainConfig, human: BodyModel, animal: BodyModel) -> DeMRLoss:
    """The configured :class:`DeMRLoss` with the shipped priors of the two models."""
    from priors.joint_limits import joint_limits_for_model

    return DeMRLoss(
        cfg.loss,
        human,
        animal,
        cfg.model.class_names,
        _shape_prior(animal),
        joint_limits_for_model(human),
        joint_limits_for_model(animal),
    )


# ----------------------------------------------------------------------------- checkpoints
def save_checkpoint(path: str | Path, obj: dict) -> None:
    """``torch.save`` atomically."""
    atomic_write(path, lambda p: torch.save(obj, p), suffix=".pt")


def load_checkpoint(path: str | Path) -> dict:
    """Read a checkpoint written by :func:`save_checkpoint` (tensors, numbers, strings)."""
    return torch.load(Path(path), map_location="cpu", weights_only=False)


def load_regressor(
    path: str | Path, device: str = "cpu"
) -> tuple[DeMRNet, ModelConfig, BodyModel, BodyModel]:
    """Build the network stored in a checkpoint (full or compact) in eval mode, float32."""
    ck = load_checkpoint(path)
    cfg_dict = ck["config"]["model"] if "model" in ck["config"] else ck["config"]
    mcfg = _from_dict(ModelConfig, cfg_dict, str(path))
    human, animal = build_models(mcfg)
    net = DeMRNet(mcfg, human, animal)
    sd = {k: (v.float() if v.is_floating_point() else v) for k, v in ck["model"].items()}
    net.load_state_dict(sd)
    net.to(device).eval()
    return net, mcfg, human, animal


def export_compact(
    src: str | Path, dst: str | Path, fp16: bool = True, extra: dict | None = None
) -> None:
    """Write a small inference checkpoint: resolved config + (fp16) weights (+ ``extra``)."""
    ck = load_checkpoint(src)
    sd = {k: (v.half() if fp16 and v.is_floating_point() else v) for k, v in ck["model"].items()}
    obj = {"config": ck["config"], "model": sd, "step": ck["step"], "format": "demr-regressor-1"}
    if extra:
        obj.update(extra)
    save_checkpoint(dst, obj)


# ----------------------------------------------------------------------------- data
def build_datasets(cfg: TrainConfig, human: BodyModel, animal: BodyModel, out_dir: Path):
    """The training dataset (synthetic pool, cached in ``out_dir``, + real crops)."""
    parts = []
    if cfg.data.synthetic_size > 0:
        cache = out_dir / f"synthetic_pool_{cfg.data.synthetic_size}_{cfg.model.input_size}.pt"
        if cache.is_file():
            pool = torch.load(cache, weights_only=True)
        else:
            from priors.joint_limits import joint_limits_for_model

            t0 = time.time()
            pool = render_synthetic_pool(
                {"human": human, "quadruped": animal},
                cfg.model.class_names,
                cfg.data.synthetic_size,
                cfg.model.input_size,
                cfg.data.mask_size,
                cfg.data.synthetic_seed,
                cfg.data.synthetic_human_fraction,
                _shape_prior(animal),
                {
                    "human": joint_limits_for_model(human),
                    "quadruped": joint_limits_for_model(animal),
                },
            )
            log.info(
                "rendered %d synthetic samples in %.0f s", cfg.data.synthetic_size, time.time() - t0
            )
            atomic_write(cache, lambda p: torch.save(pool, p), suffix=".pt")
        parts.append(SyntheticPool(pool, cfg.data.colour_jitter))
    if cfg.data.annotations:
        from fitting.readers import read_annotations

        insts = []
        for a in cfg.data.annotations:
            insts += read_annotations(Path(a), images_dir=cfg.data.images_dir)
        real = RealCropDataset(
            insts,
            cfg.model.class_names,
            cfg.model.input_size,
            cfg.data.mask_size,
            cfg.data.crop_scale,
        )
        log.info("%d real training crops", len(real))
        if len(real):
            parts.append(real)
    if not parts:
        raise ValueError("no training data: set --data-synthetic-size > 0 or --data-annotations")
    return parts[0] if len(parts) == 1 else ConcatDataset(parts)


# ----------------------------------------------------------------------------- logging
def _plot(rows: list[dict], path: Path) -> None:
    """Loss curves (log scale) as a PNG drawn with cv2."""
    if len(rows) < 2:
        return
    keys = [k for k in rows[0] if k not in ("step", "time_s", "lr")]
    w, h, pad = 900, 500, 50
    img = np.full((h, w, 3), 255, np.uint8)
    steps = np.array([r["step"] for r in rows], float)
    vals = {k: np.log10(np.maximum([float(r[k]) for r in rows], 1e-8)) for k in keys}
    lo = min(v.min() for v in vals.values())
    hi = max(v.max() for v in vals.values())
    hi = hi if hi > lo else lo + 1
    sx = (w - 2 * pad - 150) / max(steps.max() - steps.min(), 1)
    cv2.rectangle(img, (pad, pad), (w - pad - 150, h - pad), (0, 0, 0), 1)
    rng = np.random.default_rng(3)
    for i, k in enumerate(keys):
        col = (0, 0, 0) if k == "total" else tuple(int(c) for c in rng.integers(0, 200, 3))
        xs = pad + (steps - steps.min()) * sx
        ys = h - pad - (vals[k] - lo) / (hi - lo) * (h - 2 * pad)
        pts = np.stack([xs, ys], 1).astype(np.int32)
        cv2.polylines(img, [pts], False, col, 2 if k == "total" else 1, cv2.LINE_AA)
        cv2.putText(
            img,
            k,
            (w - pad - 140, pad + 16 * i + 10),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.45,
            col,
            1,
            cv2.LINE_AA,
        )
    cv2.putText(
        img,
        f"log10 loss: {lo:.1f} .. {hi:.1f}; steps {int(steps.min())}..{int(steps.max())}",
        (pad, pad - 15),
        cv2.FONT_HERSHEY_SIMPLEX,
        0.5,
        (0, 0, 0),
        1,
        cv2.LINE_AA,
    )
    ok, png = cv2.imencode(".png", img)
    if ok:
        atomic_write_bytes(path, png.tobytes())


def _write_csv(rows: list[dict], path: Path) -> None:
    if not rows:
        return
    keys = list(rows[0].keys())
    for r in rows:
        keys += [k for k in r if k not in keys]

    def writer(p: Path) -> None:
        with open(p, "w", newline="") as fh:
            wr = csv.DictWriter(fh, fieldnames=keys)
            wr.writeheader()
            wr.writerows(rows)

    atomic_write(path, writer, suffix=".csv")


# ----------------------------------------------------------------------------- training
def _batch_indices(n: int, bsz: int, seed: int, step: int) -> list[int]:
    g = torch.Generator().manual_seed(seed * 1_000_003 + step)
    return torch.randint(0, n, (bsz,), generator=g).tolist()


def train(cfg: TrainConfig, resume: bool = True) -> Path:
    """Train (or resume) a DeMR regressor; returns the checkpoint path.

    Args:
        cfg: the run's config (the ablation switch is applied here).
        resume: continue from ``out_dir/checkpoint.pt`` if it exists (its stored config is
            used for the model; a differing config is reported).
    """
    cfg = apply_ablation(cfg)
    torch.set_num_threads(max(1, cfg.threads))
    out_dir = Path(cfg.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    ck_path = out_dir / "checkpoint.pt"
    ck = load_checkpoint(ck_path) if (resume and ck_path.is_file()) else None
    if ck is not None:
        stored = _from_dict(TrainConfig, ck["config"], str(ck_path))
        if dataclasses.asdict(stored.model) != dataclasses.asdict(cfg.model):
            log.warning("resuming %s: using its stored model config", ck_path)
        cfg = dataclasses.replace(cfg, model=stored.model)
    torch.manual_seed(cfg.seed)
    random.seed(cfg.seed)
    np.random.seed(cfg.seed % 2**32)
    human, animal = build_models(cfg.model)
    net = DeMRNet(cfg.model, human, animal).to(cfg.device)
    if cfg.backbone_weights and ck is None:
        load_backbone_weights(net.backbone, cfg.backbone_weights)
    loss_fn = build_loss(cfg, human, animal).to(cfg.device)
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    step, rows, elapsed = 0, [], 0.0
    if ck is not None:
        net.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        step, rows, elapsed = int(ck["step"]), list(ck.get("history", [])), ck.get("elapsed", 0.0)
        torch.set_rng_state(ck["rng"]["torch"])
        np.random.set_state(ck["rng"]["numpy"])
        random.setstate(ck["rng"]["python"])
        log.info("resumed from %s at step %d", ck_path, step)
    log.info(
        "DeMR regressor: %s, %.2fM parameters", cfg.model.backbone, count_parameters(net) / 1e6
    )
    data = build_datasets(cfg, human, animal, out_dir)
    n = len(data)

    def checkpoint() -> None:
        save_checkpoint(
            ck_path,
            {
                "config": dataclasses.asdict(cfg),
                "model": net.state_dict(),
                "optimizer": opt.state_dict(),
                "step": step,
                "history": rows,
                "elapsed": elapsed,
                "rng": {
                    "torch": torch.get_rng_state(),
                    "numpy": np.random.get_state(),
                    "python": random.getstate(),
                },
            },
        )
        _write_csv(rows, out_dir / "losses.csv")
        _plot(rows, out_dir / "losses.png")

    net.train()
    t_start = time.time() - elapsed
    while step < cfg.steps:
        idx = _batch_indices(n, cfg.batch_size, cfg.seed, step)
        batch = default_collate([data[i] for i in idx])
        batch = {k: v.to(cfg.device) for k, v in batch.items()}
        pred = net(batch["image"], batch["is_human"])
        total, comp = loss_fn(pred, batch)
        if not math.isfinite(float(total.detach())):
            raise FloatingPointError(f"non-finite loss at step {step}: {comp}")
        opt.zero_grad(set_to_none=True)
        total.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), 10.0)
        opt.step()
        step += 1
        elapsed = time.time() - t_start
        if step % cfg.log_every == 0 or step == cfg.steps:
            rows.append(
                {
                    "step": step,
                    "time_s": round(elapsed, 1),
                    "lr": cfg.lr,
                    "total": float(total.detach()),
                    **comp,
                }
            )
            log.info("step %d  loss %.4f  (%.0f s)", step, float(total.detach()), elapsed)
        out_of_time = cfg.time_limit_min > 0 and elapsed > cfg.time_limit_min * 60
        if step % cfg.checkpoint_every == 0 or step == cfg.steps or out_of_time:
            checkpoint()
        if out_of_time:
            log.info("time limit reached at step %d", step)
            break
    if step == 0 or not ck_path.is_file():
        checkpoint()
    return ck_path


def held_out_loader(
    cfg: ModelConfig,
    dcfg: DataConfig,
    human: BodyModel,
    animal: BodyModel,
    n: int = 256,
    seed: int = 12345,
    batch_size: int = 32,
):
    """A loader over ``n`` fresh synthetic samples (a seed not used for training)."""
    from priors.joint_limits import joint_limits_for_model

    pool = render_synthetic_pool(
        {"human": human, "quadruped": animal},
        cfg.class_names,
        n,
        cfg.input_size,
        dcfg.mask_size,
        seed,
        dcfg.synthetic_human_fraction,
        _shape_prior(animal),
        {"human": joint_limits_for_model(human), "quadruped": joint_limits_for_model(animal)},
    )
    ds = SyntheticPool(pool)
    return DataLoader(Subset(ds, range(len(ds))), batch_size=batch_size, shuffle=False)
