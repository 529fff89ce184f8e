"""Load every available body model, pose it, and write the meshes (a smoke demo).

Usage: python scripts/model_demo.py [--out demo_out]
"""

from __future__ import annotations

import argparse
import logging
import math

import torch

from bodymodels import BodyModel, ModelNotFoundError, load_model
from bodymodels.export import save_mesh

log = logging.getLogger("model_demo")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="demo_out", help="output folder (default: %(default)s)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    wrote = 0
    for spec in ("builtin_human", "builtin_quadruped", "smpl", "smal"):
        try:
            data = load_model(spec)
        except ModelNotFoundError as exc:
            log.info("%s: skipped (%s)", spec, str(exc).split(".")[0])
            continue
        model = BodyModel(data)
        pose = torch.zeros(1, model.num_joints, 3)
        pose[0, 1:, 0] = 0.25 * torch.sin(torch.arange(1, model.num_joints) * 1.3)
        pose[0, 0, 1] = math.pi / 6
        betas = torch.linspace(-1, 1, model.num_betas)[None]
        out = model(betas, pose)
        for fmt in ("obj", "glb"):
            p = save_mesh(f"{args.out}/{data.name}.{fmt}", out.vertices[0].numpy(), data.faces)
            log.info(
                "%s: %d vertices, %d joints -> %s", spec, model.num_vertices, model.num_joints, p
            )
        wrote += 1
    if wrote == 0:
        log.error("no body model could be loaded")
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
