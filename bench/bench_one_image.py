"""CPU time of one-image fits: the figure the issues' speed targets are stated in.

Usage:
    python bench/bench_one_image.py [--repeats 8] [--passes 3]
        [--cases human_kp,quad_kpsil,quad_kp] [--label main]

Cases: ``human_kp`` (built-in human, COCO-17 keypoints only), ``quad_kpsil`` (built-in
quadruped, StanfordExtra-24 keypoints and mask), ``quad_kp`` (the same, keypoints only); each
fits ``--repeats`` different synthetic images (``fitting.synthetic.make_synthetic`` seeds 8,
9, ...) one at a time with fit.py's default priors, after one warm-up fit, ``--passes`` times
over (each image's time is the least of its fits), and reports the best, median and total CPU
seconds over the images (``time.process_time``; one torch thread).

This machine is shared: the same fit's time moves by up to 70% between minutes, so compare
two trees only when run at the same time, each pinned to its own core, and swap the cores
for a second round::

    (cd OLD_TREE && PYTHONPATH=$PWD taskset -c 0 python NEW_TREE/bench/bench_one_image.py \\
        --label old) & \\
    (cd NEW_TREE && PYTHONPATH=$PWD taskset -c 1 python bench/bench_one_image.py --label new); wait

The best and median over 12 different images moved by up to 10% between such pairs. With
``--passes 3`` each image's time is the least of 3 fits of it and the total is the figure to
compare: the ratio of two trees' totals came out 1.280 and 1.281 in one pair of runs (cores
swapped), 1.316 and 1.230 in another an hour later (bench/results/one_image.txt). Take the mean
of several pairs.

Run from an older tree, the script takes that tree's priors (``fitting.defaults.model_priors``,
or ``default_priors`` where the tree predates it). Appends to bench/results/one_image.txt.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import time

import numpy as np
import torch
from timing import append_results, run_header  # bench/timing.py (this folder is on sys.path)

from bodymodels import BodyModel, load_model
from fitting import BodyFitter, FitConfig
from fitting.synthetic import make_synthetic

#: case -> (model spec, keypoint layout, with the mask)
CASES = {
    "human_kp": ("builtin_human", "coco17", False),
    "quad_kpsil": ("builtin_quadruped", "stanford_extra24", True),
    "quad_kp": ("builtin_quadruped", "stanford_extra24", False),
}
FIRST_SEED = 8  # synthetic image seeds FIRST_SEED, FIRST_SEED + 1, ...; the warm-up uses 7


def _priors(model):
    """fit.py's default (shape prior, joint limits, pose prior) for ``model``."""
    try:
        from fitting.defaults import model_priors
    except ImportError:  # a tree before model_priors
        from fitting.defaults import default_priors

        return default_priors(model)
    return model_priors(model, None, None)


def time_case(case: str, repeats: int, passes: int = 1) -> list[float]:
    """CPU seconds of ``repeats`` one-image fits of ``case`` (after a warm-up fit), each the
    least of ``passes`` fits of that image (the passes go over all images in turn)."""
    spec, layout, mask = CASES[case]
    model = BodyModel(load_model(spec), torch.float32)
    shape, limits, pose = _priors(model)
    cfg = FitConfig() if mask else dataclasses.replace(FitConfig(), silhouette_iterations=0)
    fitter = BodyFitter(model, cfg, shape, limits, pose)
    fitter.fit(make_synthetic(model, layout, 1, seed=FIRST_SEED - 1, masks=mask, limits=limits).obs)
    obs = [
        make_synthetic(model, layout, 1, seed=FIRST_SEED + k, masks=mask, limits=limits).obs
        for k in range(repeats)
    ]
    times = [math.inf] * repeats
    for _ in range(passes):
        for k, o in enumerate(obs):
            t0 = time.process_time()
            fitter.fit(o)
            times[k] = min(times[k], time.process_time() - t0)
    return times


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=8, help="images per case")
    ap.add_argument("--cases", default=",".join(CASES), help="comma list of cases")
    ap.add_argument("--label", default="", help="a name for this tree in the results")
    ap.add_argument(
        "--passes",
        type=int,
        default=3,
        help="fits of each image; its time is the least of them (noise on this machine only "
        "ever adds time; 1 gives the figures of the results before 2026-12-24 10:00)",
    )
    args = ap.parse_args()
    torch.set_num_threads(1)
    head = f"bench_one_image label={args.label or '-'} repeats={args.repeats} passes={args.passes}"
    lines = [run_header(head)]
    for case in [c for c in args.cases.split(",") if c]:
        if case not in CASES:
            raise SystemExit(f"unknown case {case!r}; cases: {', '.join(CASES)}")
        t = time_case(case, args.repeats, args.passes)
        lines.append(
            f"{args.label + ': ' if args.label else ''}{case}: CPU best {min(t):.3f} s, "
            f"median {float(np.median(t)):.3f} s, total {sum(t):.2f} s over {len(t)} images"
            + (f" (each the least of {args.passes} fits)" if args.passes > 1 else "")
        )
    append_results("one_image.txt", lines)


if __name__ == "__main__":
    main()
