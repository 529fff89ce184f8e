#!/usr/bin/env python
"""Build DeMR's built-in human body model (``bodymodels/data/demr_human.npz``) from Anny.

The build itself, step by step, is :mod:`bodymodels.human_gen` (its docstring); this is its
command line.

Run (needs ``anny`` without its optional 400 MB ``warp-lang`` dependency:
``pip install --no-deps anny==0.6.2 && pip install roma pyyaml pillow requests safetensors``,
plus DeMR's own numpy/scipy/trimesh/opencv; no network, CPU only; ~20 s once Anny's cache,
~0.8 GB written to ``$ANNY_CACHE_DIR`` (default here ``/tmp/anny_cache``) on the first
construction in about a minute, exists)::

    ANNY_CACHE_DIR=/tmp/anny_cache python scripts/build_human_model.py
    python scripts/build_human_model.py --full-resolution --out /tmp/demr_human_full.npz
    python scripts/build_human_model.py --evaluate bodymodels/data/demr_human.npz --json
    python scripts/build_human_model.py --render-docs docs   # docs/human_*.png
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # run as `python scripts/build_human_model.py`
    sys.path.insert(0, str(REPO))

from bodymodels.human_gen.build import BuildConfig, build, evaluate_file, write_npz  # noqa: E402

DEFAULT_OUT = REPO / "bodymodels" / "data" / "demr_human.npz"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT, help="output .npz")
    ap.add_argument(
        "--full-resolution",
        action="store_true",
        help="keep Anny's full mesh (13,492 vertices) instead of decimating",
    )
    ap.add_argument(
        "--seed", type=int, default=BuildConfig.seed, help="population seed (BuildConfig.seed)"
    )
    ap.add_argument(
        "--train-samples",
        type=int,
        default=BuildConfig.train_samples,
        help="bodies for the shape space and regressors",
    )
    ap.add_argument(
        "--components", type=int, default=BuildConfig.components, help="shape components kept"
    )
    ap.add_argument(
        "--target-vertices",
        type=int,
        default=BuildConfig.target_vertices,
        help="vertices of the decimated mesh",
    )
    ap.add_argument(
        "--evaluate",
        type=Path,
        metavar="NPZ",
        help="only evaluate a built file against Anny's forward pass",
    )
    ap.add_argument("--evaluate-bodies", type=int, default=200)
    ap.add_argument(
        "--render-docs", type=Path, metavar="DIR", help="only render docs/human_*.png from --out"
    )
    ap.add_argument("--json", action="store_true", help="print the report as one JSON line")
    args = ap.parse_args(argv)  # fmt: skip
    import torch

    torch.set_num_threads(min(2, os.cpu_count() or 1))  # the committed file's setting
    try:
        if args.evaluate is not None:
            report = evaluate_file(args.evaluate, args.evaluate_bodies)
        elif args.render_docs is not None:
            from bodymodels.human_gen.pictures import render_docs

            report = {"written": [str(p) for p in render_docs(args.out, args.render_docs)]}
        else:
            cfg = BuildConfig(
                seed=args.seed,
                train_samples=args.train_samples,
                components=args.components,
                target_vertices=None if args.full_resolution else args.target_vertices,
            )
            arrays, report = build(cfg)
            write_npz(args.out, arrays)
            report["written"] = str(args.out)
    except ImportError as exc:  # anny (the build-models extra) missing
        raise SystemExit(str(exc)) from exc
    print(json.dumps(report) if args.json else json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
