"""Fit SMPL/SMAL bodies to annotated images: meshes, overlays and a report.

Usage:
    python scripts/fit.py ANNOTATIONS --out OUT_DIR [--images IMAGE_DIR] [--holdout NAMES] ...

ANNOTATIONS: StanfordExtra JSON, COCO-format keypoint JSON (person, Animal Pose, AP-10K,
H36M), MPII JSON, OpenPose JSON, or DeMR's simple per-image JSON (docs/annotation_formats.md).
Every option's default comes from fitting.run.RunConfig / fitting.config.FitConfig.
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
from bodymodels.layouts import LAYOUTS
from fitting.run import RunConfig, run_fit


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="fit.py",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    ap.add_argument("annotations", nargs="?", help="annotation file or folder")
    ap.add_argument("--out", help="output folder")
    ap.add_argument("--images", default=None, help="image folder (unset: the annotations' folder)")
    add_config_file_arguments(ap)
    ap.add_argument("--list-layouts", action="store_true", help="print the keypoint layouts")
    ap.add_argument("--log-level", default="INFO", help="DEBUG, INFO, WARNING, ERROR")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_config_arguments(ap, RunConfig)
    return ap


def regressor_initializer(cfg: RunConfig):
    """The DeMR regressor (``--regressor`` or the shipped one) as ``init_fn(instances,
    body_class)``, or None."""
    from regressor.hooks import FitInitializer, shipped_initializer

    return shipped_initializer(
        FitInitializer, cfg.init, cfg.device, cfg.fit.focal_factor, cfg.regressor
    )


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args, cfg = parse_config(ap, RunConfig, argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(levelname)s %(name)s: %(message)s")
    if args.list_layouts:
        for name, lay in LAYOUTS.items():
            print(f"{name} ({lay.body_class}, {lay.num_keypoints}): {lay.description}")
            for i, n in enumerate(lay.names):
                print(f"  {i:2d} {n}")
        return 0
    if args.save_config:
        save_config(args.save_config, cfg)
        return 0
    if not args.annotations or not args.out:
        ap.error("ANNOTATIONS and --out are required")
    try:
        summary = run_fit(
            args.annotations,
            args.out,
            args.images,
            cfg,
            progress=not args.no_progress,
            initializer=regressor_initializer(cfg),
        )
    except (FileNotFoundError, ValueError, KeyError) as exc:
        logging.getLogger("fit").error("%s", exc)
        return 2
    agg = summary.aggregate
    print(
        f"{agg['ok']}/{agg['instances']} fitted; IoU {agg.get('iou')}, "
        f"PCK@0.15 {agg.get('pck@0.15')}, held-out PCK@0.15 {agg.get('holdout_pck@0.15')}; "
        f"report: {args.out}/index.html"
    )
    return 0 if agg["ok"] > 0 or agg["instances"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
