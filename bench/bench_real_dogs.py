"""The 12 StanfordExtra sample dogs, fitted as a user fits them, and how much the figures move.

Usage:
    python bench/bench_real_dogs.py [--batch-sizes 1,4,6,16] [--out DIR] [-- FIT_ARGS...]

Runs ``scripts/fit.py ../shared/data/stanford_extra_sample/StanfordExtra_sample_dev.json
--holdout left_ear_tip,right_ear_tip,tail_end,chin`` (the issues' real-dog protocol) once per
batch size, each into a fresh folder, with ``FIT_ARGS`` (e.g. ``--fit-quadruped-ear-carriage
0``) passed on. Batch size changes nothing but the order of floating-point operations, and
that is enough to move single fits: a posture or an ear tip decided by a near tie goes one
way or the other. So one run of these 12 dogs is not a measurement to better than about
±0.03 of held-out PCK; compare the ranges and medians printed here instead.

Prints, per batch size and then as min / median / max over them: IoU, PCK@0.15 of the fitted
keypoints, held-out PCK@0.15, the worst joint-limit excess and the largest spine lateral bend
(degrees), the range of the camera's elevation above the paws' plane, and the postures.
Appends to bench/results/real_dogs.txt.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
from timing import append_results, run_header  # bench/timing.py (this folder is on sys.path)

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT.parent / "shared/data/stanford_extra_sample/StanfordExtra_sample_dev.json"
HOLDOUT = "left_ear_tip,right_ear_tip,tail_end,chin"
#: summary.json aggregate fields reported, with their labels
FIELDS = (("iou", "IoU"), ("pck@0.15", "PCK"), ("holdout_pck@0.15", "held-out PCK"))


def fit_once(out: Path, batch: int, fit_args: list[str]) -> dict:
    """Run fit.py into ``out`` with batch size ``batch``; its summary.json aggregate."""
    cmd = [sys.executable, str(ROOT / "scripts/fit.py"), str(SAMPLE), "--out", str(out)]
    cmd += ["--holdout", HOLDOUT, "--no-progress", "--batch-size", str(batch), *fit_args]
    subprocess.run(cmd, check=True, cwd=ROOT, stdout=subprocess.DEVNULL)
    return json.loads((out / "summary.json").read_text())["aggregate"]


def row(agg: dict) -> dict:
    """The reported figures of one run's aggregate."""
    p = agg["plausibility"]
    out = {label: agg[key] for key, label in FIELDS}
    out["worst limit"] = p["limit_worst_deg"]["max"]
    out["spine bend"] = p["spine_lateral_deg"]["max"]
    elev = p.get("ground_elevation_deg", {})
    out["elevation"] = (elev.get("min"), elev.get("max"))
    out["postures"] = p["posture"]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--batch-sizes", default="1,4,6,16")
    ap.add_argument("--out", default=None, help="keep the runs here (default: a temp folder)")
    ap.add_argument("fit_args", nargs=argparse.REMAINDER, help="-- then fit.py options")
    args = ap.parse_args()
    if not SAMPLE.exists():
        sys.exit(f"{SAMPLE} not found: this bench needs the read-only ../shared folder")
    fit_args = [a for a in args.fit_args if a != "--"]
    sizes = [int(b) for b in args.batch_sizes.split(",")]
    base = Path(args.out or tempfile.mkdtemp(prefix="real_dogs_"))
    rows = {}
    for b in sizes:
        out = base / f"batch{b}"
        if out.exists():
            sys.exit(f"{out} exists: fit.py would resume it; choose another --out")
        rows[b] = row(fit_once(out, b, fit_args))
    lines = [run_header(f"bench_real_dogs batch_sizes={args.batch_sizes} fit_args={fit_args}")]
    for b, r in rows.items():
        lo, hi = r["elevation"]
        lines.append(
            f"batch {b}: " + ", ".join(f"{k} {r[k]:.3f}" for _, k in FIELDS)
            + f", worst limit {r['worst limit']:.1f}°, spine bend max {r['spine bend']:.1f}°, "
            f"elevation {lo:.0f}..{hi:.0f}°, postures {r['postures']}"
        )  # fmt: skip
    for _, k in FIELDS:
        v = np.array([r[k] for r in rows.values()])
        lines.append(f"  {k}: min {v.min():.3f} median {np.median(v):.3f} max {v.max():.3f}")
    append_results("real_dogs.txt", lines)


if __name__ == "__main__":
    main()
