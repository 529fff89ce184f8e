#!/usr/bin/env python
"""Evaluate DeMR regressor checkpoints (thin CLI over :mod:`regressor.evaluate`).

PCK@0.15 with WLDO's sqrt(mask area) normalisation (samples with masks), MPJPE / PA-MPJPE
(samples with 3D ground truth: the synthetic renders), classification accuracy; prints (and
optionally writes) a markdown table in the paper's format, one row per checkpoint.

Examples::

    python scripts/evaluate.py                         # shipped model, 256 synthetic samples
    python scripts/evaluate.py runs/naive/checkpoint.pt runs/full/checkpoint.pt \
        --annotations data/val.json --synthetic 0 --out table.md
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from torch.utils.data import DataLoader


def main(argv: list[str] | None = None) -> int:
    from bodymodels.atomic import atomic_write_text
    from regressor.data import DataConfig, RealCropDataset
    from regressor.evaluate import evaluate, format_table
    from regressor.initializer import DEFAULT_CHECKPOINT
    from regressor.model import count_parameters
    from regressor.train import held_out_loader, load_regressor

    parser = argparse.ArgumentParser(
        description=__doc__.split("\n")[1], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    parser.add_argument(
        "checkpoints", nargs="*", default=[str(DEFAULT_CHECKPOINT)], help="checkpoints to compare"
    )
    parser.add_argument(
        "--synthetic", type=int, default=256, help="held-out synthetic samples (0: none)"
    )
    parser.add_argument(
        "--synthetic-seed", type=int, default=12345, help="seed of the held-out synthetic set"
    )
    parser.add_argument(
        "--annotations",
        nargs="*",
        default=[],
        help="real annotation files (fitting.readers formats)",
    )
    parser.add_argument("--images-dir", default=None, help="image folder for --annotations")
    parser.add_argument("--pck-threshold", type=float, default=0.15, help="PCK threshold")
    parser.add_argument("--batch-size", type=int, default=32, help="crops per batch")
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    parser.add_argument("--out", default=None, help="write the markdown table here")
    parser.add_argument("--json", default=None, help="write the metrics as JSON here")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s")
    import torch

    torch.set_num_threads(args.threads)

    instances = []
    if args.annotations:
        from fitting.readers import read_annotations

        for a in args.annotations:
            instances += read_annotations(Path(a), images_dir=args.images_dir)
    rows, params, metrics, pools = {}, {}, {}, {}
    for ck in args.checkpoints:
        net, mcfg, human, animal = load_regressor(ck)
        name = Path(ck).stem if Path(ck).name != "checkpoint.pt" else Path(ck).parent.name
        params[name] = count_parameters(net)
        for kind in ("synthetic", "real"):
            if kind == "synthetic" and args.synthetic > 0:
                key = (
                    mcfg.input_size,
                    tuple(mcfg.class_names),
                    mcfg.human_model,
                    mcfg.quadruped_model,
                )
                if key not in pools:  # render each held-out set once
                    pools[key] = held_out_loader(
                        mcfg,
                        DataConfig(),
                        human,
                        animal,
                        n=args.synthetic,
                        seed=args.synthetic_seed,
                        batch_size=args.batch_size,
                    )
                loader = pools[key]
            elif kind == "real" and instances:
                ds = RealCropDataset(instances, mcfg.class_names, mcfg.input_size)
                loader = DataLoader(ds, batch_size=args.batch_size)
            else:
                continue
            key = f"{name} [{kind}]"
            rows[key] = evaluate(net, loader, human, animal, args.pck_threshold)
            params[key] = params[name]
            metrics[key] = rows[key]
    table = format_table(rows, params)
    print(table)
    if args.out:
        atomic_write_text(args.out, table)
    if args.json:
        atomic_write_text(args.json, json.dumps(metrics, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
