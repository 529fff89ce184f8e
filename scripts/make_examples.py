"""Regenerate the bundled examples (examples/): a person, a dog, a horse and a cow rendered from
the built-in models, with DeMR simple-JSON annotations (keypoints and RLE masks).

Usage: python scripts/make_examples.py [--out examples] [--seed 0]
"""

from __future__ import annotations

import argparse

import torch

from bodymodels import BodyModel, load_model
from fitting.defaults import default_priors
from fitting.examples import make_examples


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="examples", help="output folder (default: %(default)s)")
    ap.add_argument("--seed", type=int, default=0, help="random seed (default: %(default)s)")
    args = ap.parse_args(argv)
    models = {
        "human": BodyModel(load_model("builtin_human"), torch.float64),
        "quadruped": BodyModel(load_model("builtin_quadruped"), torch.float64),
    }
    priors = {c: default_priors(m) for c, m in models.items()}
    path = make_examples(
        args.out,
        models,
        {c: p[0] for c, p in priors.items()},
        {c: p[1] for c, p in priors.items()},
        seed=args.seed,
    )
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
