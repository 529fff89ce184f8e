#!/usr/bin/env python
"""Train the DeMR regressor (thin CLI over :func:`regressor.train.train`).

Examples::

    # paper-style run (ResNet-50, 224 px, batch 64) on synthetic renders + real annotations
    python scripts/train_regressor.py --out-dir runs/demr --data-annotations data/train.json

    # the shipped compact model (CPU, ~14 min of training; see docs/regressor.md)
    python scripts/train_regressor.py --out-dir runs/small --model-backbone resnet18 \
        --model-width 16 --model-input-size 128 --model-head-hidden 512 --batch-size 32 \
        --lr 1e-3 --loss-joints3d 0 --loss-rotations3d 1 --loss-betas3d 0.01 \
        --data-synthetic-size 1024 --time-limit-min 14 --evaluate 256 \
        --export regressor/data/demr_regressor_small.pt

Re-running the same command resumes from ``OUT_DIR/checkpoint.pt``.
"""

from __future__ import annotations

import argparse
import logging
import sys

from bodymodels.config import (
    add_config_arguments,
    add_config_file_arguments,
    parse_config,
    save_config,
)
from regressor.train import TrainConfig, export_compact, train


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n")[1], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    add_config_arguments(parser, TrainConfig)
    add_config_file_arguments(parser)
    parser.add_argument(
        "--no-resume", action="store_true", help="start afresh even if out_dir holds a checkpoint"
    )
    parser.add_argument(
        "--export", default=None, help="also write a compact fp16 inference checkpoint here"
    )
    parser.add_argument(
        "--evaluate",
        type=int,
        default=0,
        help="evaluate on this many held-out synthetic samples at the end",
    )
    args, cfg = parse_config(parser, TrainConfig, argv)
    if args.save_config:
        save_config(args.save_config, cfg)
        return 0
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    ck = train(cfg, resume=not args.no_resume)
    print(f"checkpoint: {ck}")
    extra = {}
    if args.evaluate > 0:
        from regressor.evaluate import evaluate, format_table
        from regressor.model import count_parameters
        from regressor.train import held_out_loader, load_regressor

        net, mcfg, human, animal = load_regressor(ck)
        loader = held_out_loader(mcfg, cfg.data, human, animal, n=args.evaluate)
        res = evaluate(net, loader, human, animal)
        table = format_table(
            {"DeMR (" + cfg.ablation + ")": res},
            {"DeMR (" + cfg.ablation + ")": count_parameters(net)},
        )
        print(table)
        extra["held_out_synthetic"] = res
    if args.export:
        export_compact(ck, args.export, extra=extra)
        print(f"exported: {args.export}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
