#!/usr/bin/env python
"""Build DeMR's built-in quadruped model (SMAL-compatible) and its per-family shape samples.

Writes, deterministically from a fixed seed (a few minutes on two cores):

- ``bodymodels/data/demr_quadruped.npz`` (the model, ``docs/model_format.md``),
- ``bodymodels/data/demr_quadruped_family_samples.npz`` (betas of the generated bodies with
  their family labels, from which ``priors`` fits class-selective shape priors),
- ``docs/quadruped_families.png`` and ``docs/quadruped_pcs.png`` (renders).

Needs the ``build-models`` extra: scikit-image and gpytoolbox (meshing only).

Usage: ``python scripts/build_quadruped_model.py [--samples-per-family N] [--seed S]
[--out-dir DIR] [--docs-dir DIR] [--no-pictures] [--report report.json]``
"""

from __future__ import annotations

import os

# one BLAS thread: identical sums (bit-for-bit reproducible) and polite on shared machines
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import logging  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from bodymodels.atomic import atomic_write_json  # noqa: E402
from bodymodels.quadruped_gen.build import (  # noqa: E402
    BuildConfig,
    build,
    write_outputs,
    write_pictures,
)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--samples-per-family", type=int, default=BuildConfig.samples_per_family)
    ap.add_argument("--seed", type=int, default=BuildConfig.seed)
    ap.add_argument("--out-dir", type=Path, default=REPO / "bodymodels" / "data")
    ap.add_argument("--docs-dir", type=Path, default=REPO / "docs")
    ap.add_argument("--no-pictures", action="store_true")
    ap.add_argument("--report", type=Path, default=None, help="also write the report as JSON")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    cfg = BuildConfig(seed=args.seed, samples_per_family=args.samples_per_family)
    res = build(cfg)
    model_path = args.out_dir / "demr_quadruped.npz"
    samples_path = args.out_dir / "demr_quadruped_family_samples.npz"
    write_outputs(res, model_path, samples_path)
    print(f"wrote {model_path}\nwrote {samples_path}")
    if not args.no_pictures:
        for p in write_pictures(res, args.docs_dir):
            print(f"wrote {p}")
    rep = res.report
    print(json.dumps({k: rep[k] for k in (
        "samples", "pca_explained_total", "pca_vertex_err_mean_mm", "joint_err_exact_mean_mm",
        "joint_err_exact_max_mm", "joint_err_model_mean_mm", "joint_err_model_p95_mm",
        "timings")}, indent=2))  # fmt: skip
    print("template:", json.dumps(rep["template"]))
    if args.report:
        atomic_write_json(args.report, rep)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
