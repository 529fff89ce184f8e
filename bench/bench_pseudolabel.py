"""Throughput and acceptance of pseudo-labelling on the real samples in ../shared.

Usage:
    python bench/bench_pseudolabel.py [--repeat 4] [--workers 1,2] [--quick]

Throughput: the StanfordExtra sample (12 dogs) repeated ``--repeat`` times under new ids,
labelled with the local engine for each worker count, keypoint-only and with silhouettes;
images/s is fitted instances divided by the wall-clock time of :func:`pseudo_label` (model
loading and worker start-up included; no report). Acceptance: the fraction of instances
accepted by the default thresholds on each real sample (StanfordExtra dogs, Animal Pose, COCO,
MPII). Prints a report and appends it to bench/results/pseudolabel.txt.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fitting.config import ClassSettings, FitConfig  # noqa: E402
from fitting.pseudolabel import PseudoLabelConfig, pseudo_label  # noqa: E402

SHARED = ROOT.parent / "shared" / "data"
SE = SHARED / "stanford_extra_sample" / "StanfordExtra_sample_dev.json"
SAMPLES = {
    "stanford_extra (dogs)": SE,
    "animalpose": SHARED / "mmpose_samples" / "animalpose" / "test_animalpose.json",
    "coco (people)": SHARED / "mmpose_samples" / "coco" / "test_coco.json",
    "mpii (people)": SHARED / "mmpose_samples" / "mpii" / "test_mpii.json",
}
QUICK_FIT = FitConfig(
    yaw_hypotheses=4,
    select_iterations=10,
    silhouette_iterations=20,
    mimic_iterations=0,
    human=ClassSettings(
        rigid_iterations=20, keep_hypotheses=1, pose_iterations=40, pose_prior=1e-2
    ),
    quadruped=ClassSettings(rigid_iterations=20, pose_iterations=40),
)


def repeated_stanford(path: Path, repeat: int, tmp: Path) -> Path:
    """The StanfordExtra sample with every record repeated under new image paths' ids."""
    recs = json.loads(path.read_text())
    out = []
    for k in range(repeat):
        for r in recs:
            r = dict(r)
            img = Path(r["img_path"])
            # a symlinked copy of the image gives each repetition its own instance id
            link = tmp / "images" / img.parent / f"{img.stem}_r{k}{img.suffix}"
            link.parent.mkdir(parents=True, exist_ok=True)
            if not link.exists():
                os.symlink(path.parent / "images" / img, link)
            r["img_path"] = str(link.relative_to(tmp / "images"))
            out.append(r)
    ann = tmp / "repeated.json"
    ann.write_text(json.dumps(out))
    return ann


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeat", type=int, default=4, help="copies of the 12-dog sample")
    ap.add_argument("--workers", default="1,2", help="local worker counts")
    ap.add_argument("--batch-size", type=int, default=12)
    ap.add_argument("--quick", action="store_true", help="short fit schedule (smoke run)")
    ap.add_argument("--skip-throughput", action="store_true")
    args = ap.parse_args()
    if not SE.is_file():
        print(f"{SE} not available (../shared is absent)")
        return 1
    fit = QUICK_FIT if args.quick else FitConfig()
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    lines = [
        f"# {datetime.now(UTC).isoformat(timespec='seconds')}  torch {torch.__version__}  "
        f"cpus {os.cpu_count()}  load(1 min) {load:.2f}  {platform.processor()}  "
        f"schedule {'quick' if args.quick else 'default FitConfig'}  "
        f"batch {args.batch_size}"
    ]
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        if not args.skip_throughput:
            ann = repeated_stanford(SE, args.repeat, tmp)
            n = 12 * args.repeat
            lines.append(
                f"throughput, StanfordExtra sample x{args.repeat} = {n} dogs, "
                "local engine (wall clock incl. model load / worker start):"
            )
            lines.append("workers  masks      seconds   images/s  accepted")
            for w in (int(x) for x in args.workers.split(",")):
                for masks in (False, True):
                    cfg = PseudoLabelConfig(
                        fit=fit,
                        workers=w,
                        use_masks=masks,
                        batch_size=args.batch_size,
                        threads=1 if w == 1 else 0,
                    )
                    out = tmp / f"tp_w{w}_m{int(masks)}"
                    t0 = time.perf_counter()
                    s = pseudo_label(ann, out, tmp / "images", cfg, progress=False, report=False)
                    dt = time.perf_counter() - t0
                    lines.append(
                        f"{w:7d}  {'silhouette' if masks else 'keypoints':10s} "
                        f"{dt:8.1f} {s.fitted / dt:10.3f}  {s.accepted}/{s.instances}"
                    )
                    print(lines[-1], flush=True)
        lines.append("acceptance with the default thresholds (use_masks on):")
        for name, path in SAMPLES.items():
            if not path.is_file():
                lines.append(f"  {name}: absent")
                continue
            cfg = PseudoLabelConfig(fit=fit, batch_size=args.batch_size, threads=1)
            s = pseudo_label(path, tmp / name.split()[0], None, cfg, progress=False)
            rep = s.report or {}
            total = s.accepted + s.rejected + s.failed
            lines.append(
                f"  {name:22s} {s.accepted}/{total} accepted "
                f"({s.accepted / max(1, total):.0%}); rejections by test "
                f"{rep.get('rejections_by_test')}"
            )
            print(lines[-1], flush=True)
    text = "\n".join(lines) + "\n"
    print(text)
    res = ROOT / "bench" / "results" / "pseudolabel.txt"
    res.parent.mkdir(parents=True, exist_ok=True)
    with open(res, "a") as fh:
        fh.write(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
