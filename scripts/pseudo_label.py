"""Pseudo-label large image collections with 3D SMAL/SMPL fits: shards, manifest and a report.

Usage:
    python scripts/pseudo_label.py ANNOTATIONS --out OUT_DIR [--images IMAGE_DIR]
        [--engine local|ray] [--address ADDR] [--workers N] ...

ANNOTATIONS: any format scripts/fit.py reads (StanfordExtra, COCO-format keypoints, MPII,
OpenPose, DeMR simple JSON); a bare image folder is labelled through a simple-JSON keypoint
file (docs/pseudo_labelling.md). Killing the run and starting it again with the same OUT_DIR
continues it without losing or duplicating labels. Every option's default comes from
fitting.pseudolabel.config.PseudoLabelConfig / fitting.config.FitConfig.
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
from fitting.pseudolabel import PseudoLabelConfig, export_for_priors, pseudo_label


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="pseudo_label.py",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    ap.add_argument("annotations", nargs="?", help="annotation file or folder")
    ap.add_argument("--out", help="output folder (shards/, manifest.jsonl, report)")
    ap.add_argument("--images", default=None, help="image folder (unset: the annotations' folder)")
    add_config_file_arguments(ap)
    ap.add_argument(
        "--export-priors",
        default=None,
        help="also write the accepted betas as a .npz table for 'scripts/build_priors.py table'",
    )
    ap.add_argument("--log-level", default="INFO", help="DEBUG, INFO, WARNING, ERROR")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    ap.add_argument("--no-report", action="store_true", help="skip the report files")
    add_config_arguments(ap, PseudoLabelConfig)
    return ap


def _initializer(cfg: PseudoLabelConfig):
    """The shipped regressor as a picklable initialiser, or None."""
    from regressor.hooks import PseudoLabelInitializer, shipped_initializer

    return shipped_initializer(
        PseudoLabelInitializer, cfg.init, "cpu", cfg.fit.focal_factor, cfg.regressor
    )


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args, cfg = parse_config(ap, PseudoLabelConfig, argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(levelname)s %(name)s: %(message)s")
    log = logging.getLogger("pseudo_label")
    if args.save_config:
        save_config(args.save_config, cfg)
        return 0
    if not args.annotations or not args.out:
        ap.error("ANNOTATIONS and --out are required")
    from fitting.pseudolabel.engine_ray import RayUnavailableError

    try:
        s = pseudo_label(
            args.annotations,
            args.out,
            args.images,
            cfg,
            init_fn=_initializer(cfg),
            progress=not args.no_progress,
            report=not args.no_report,
        )
        if args.export_priors and s.accepted:
            export_for_priors(args.out, args.export_priors)
    except RayUnavailableError as exc:
        log.error("%s", exc)
        return 3
    except (FileNotFoundError, ValueError, KeyError) as exc:
        log.error("%s", exc)
        return 2
    total = s.accepted + s.rejected + s.failed
    print(
        f"{s.accepted}/{total} accepted ({s.rejected} rejected, {s.failed} failed, "
        f"{s.fitted} fitted now, {s.unreadable} unreadable records); "
        f"manifest: {args.out}/manifest.jsonl"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
