"""Evaluation of a DeMR regressor: PCK (WLDO normalisation) for animals, MPJPE / PA-MPJPE for
samples with 3D ground truth (synthetic), classification accuracy, and a markdown table in the
paper's format (Table 1).
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Iterable

import numpy as np
import torch

from bodymodels.model import BodyModel
from fitting.metrics import mpjpe, pa_mpjpe, pck, pck_norm_mask_area
from regressor.data import LAYOUT_NAMES
from regressor.losses import project_branch
from regressor.model import DeMRNet, is_human_class

__all__ = ["evaluate", "format_table"]


@torch.no_grad()
def evaluate(
    net: DeMRNet,
    loader: Iterable[dict[str, torch.Tensor]],
    human: BodyModel,
    animal: BodyModel,
    pck_threshold: float = 0.15,
) -> dict[str, dict[str, float]]:
    """Metrics per class over ``loader`` (batches of :mod:`regressor.data` samples).

    The mesh of each sample is the branch of its *ground-truth* body class (keypoint metrics)
    so that class errors do not mix into the mesh metrics; the classifier is scored separately.

    Returns:
        ``{class_name: {"n", "pck" (%), "mpjpe" (mm), "pa_mpjpe" (mm), "accuracy" (%)}}`` plus
        ``"all"`` with the overall accuracy; NaN where a metric has no data.
    """
    net.eval()
    names = list(net.cfg.class_names)
    size = net.cfg.input_size
    acc: dict[str, dict[str, list]] = defaultdict(lambda: defaultdict(list))
    for batch in loader:
        out = net(batch["image"])
        pred_cls = out.logits.argmax(-1)
        is_h = batch["is_human"].bool()
        for _body, model, br, own in (
            ("human", human, out.human, is_h),
            ("quadruped", animal, out.animal, ~is_h),
        ):
            idx = torch.nonzero(own).squeeze(1)
            if idx.numel() == 0:
                continue
            lays = sorted({LAYOUT_NAMES[int(i)] for i in batch["layout_id"][idx]})
            bo, kps = project_branch(model, br, lays)
            for i in idx.tolist():
                cname = names[int(batch["class_index"][i])]
                rec = acc[cname]
                lay = LAYOUT_NAMES[int(batch["layout_id"][i])]
                k = kps[lay].shape[1]
                p_px = (kps[lay][i : i + 1] + 1) * size / 2
                g_px = (batch["keypoints"][i : i + 1, :k] + 1) * size / 2
                vis = batch["kp_vis"][i : i + 1, :k] > 0
                if bool(batch["has_mask"][i]):
                    m = batch["mask"][i]
                    area = m.sum() * (size / m.shape[-1]) ** 2
                    norm = pck_norm_mask_area(area[None])
                    rec["pck"].append(float(pck(p_px, g_px, vis, pck_threshold, norm)[0]))
                if bool(batch["has_3d"][i]):
                    nj = model.num_joints
                    pj = bo.joints[i : i + 1]
                    gj = batch["gt_joints"][i : i + 1, :nj]
                    pj, gj = pj - pj[:, :1], gj - gj[:, :1]
                    rec["mpjpe"].append(float(mpjpe(pj, gj)[0]) * 1000)
                    rec["pa_mpjpe"].append(float(pa_mpjpe(pj, gj)[0]) * 1000)
                rec["accuracy"].append(float(pred_cls[i] == batch["class_index"][i]) * 100)
                rec["body_accuracy"].append(
                    float(is_human_class(names[int(pred_cls[i])]) == bool(is_h[i])) * 100
                )
    res: dict[str, dict[str, float]] = {}
    total = defaultdict(list)
    for cname, rec in acc.items():
        row = {"n": float(len(rec["accuracy"]))}
        for key in ("pck", "mpjpe", "pa_mpjpe", "accuracy", "body_accuracy"):
            vals = [v for v in rec[key] if not math.isnan(v)]
            row[key] = float(np.mean(vals)) if vals else math.nan
            if key == "pck":
                row[key] *= 100
            total[key] += rec[key] if key in ("accuracy", "body_accuracy") else []
        res[cname] = row
    res["all"] = {
        "n": float(len(total["accuracy"])),
        "accuracy": float(np.mean(total["accuracy"])) if total["accuracy"] else math.nan,
        "body_accuracy": (
            float(np.mean(total["body_accuracy"])) if total["body_accuracy"] else math.nan
        ),
    }
    return res


def _fmt(v: float, digits: int = 2) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{digits}f}"


def format_table(
    rows: dict[str, dict[str, dict[str, float]]], params: dict[str, int] | None = None
) -> str:
    """Markdown table in the paper's layout: one row per model, MPJPE / PA-MPJPE for humans,
    PCK per animal class, classification accuracy.

    Args:
        rows: ``{model name: evaluate(...) result}``.
        params: optional ``{model name: parameter count}``.
    """
    animal_classes: list[str] = []
    for res in rows.values():
        for c in res:
            if c != "all" and not is_human_class(c) and c not in animal_classes:
                animal_classes.append(c)
    head = [
        "Model",
        "# Params",
        "MPJPE [mm] (human)",
        "PA-MPJPE [mm] (human)",
        "PCK@0.15 [%] (human)",
    ]
    head += [f"PCK@0.15 [%] ({c})" for c in animal_classes]
    head += ["PA-MPJPE [mm] (animals)", "Class acc. [%]"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, res in rows.items():
        hum = next((res[c] for c in res if is_human_class(c)), {})
        pa_an = [
            res[c]["pa_mpjpe"]
            for c in animal_classes
            if c in res and not math.isnan(res[c]["pa_mpjpe"])
        ]
        p = params.get(name) if params else None
        cells = [
            name,
            f"{p / 1e6:.1f}M" if p else "-",
            _fmt(hum.get("mpjpe", math.nan), 1),
            _fmt(hum.get("pa_mpjpe", math.nan), 1),
            _fmt(hum.get("pck", math.nan)),
        ]
        cells += [_fmt(res.get(c, {}).get("pck", math.nan)) for c in animal_classes]
        cells += [
            _fmt(float(np.mean(pa_an)) if pa_an else math.nan, 1),
            _fmt(res.get("all", {}).get("accuracy", math.nan), 1),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
