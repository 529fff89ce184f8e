"""Realistic quadruped recovery: held-out library postures seen from photographic viewpoints.

Usage:
    python bench/bench_quadruped_real.py [--n 48] [--seed 0] [--pose-prior both|default|none]
        [--random-poses N] [--clusters sit,stand] [--yaws 0,180] [--pose-prior-file FILE]
        [--shuffle-tails] [--holdout] [--truncate FRAC] [--shapes prior|generator]
        [--ear-jitter-deg DEG] [--families dog,cat] [--set KEY=VALUE]

Cases (all four families in turn, the posture clusters stand / sit / lie / lie_lateral in
turn within each family where the family has them): a HELD-OUT perturbed library pose
(``priors.posture_prior.library_samples(split="test")``: gait phases half-way between the
fitted ones and perturbation seeds the shipped prior never saw), with the posture's trunk
orientation (a sitting dog pitched nose-up, a lying one rolled on its side); a shape drawn
from the family's shipped shape prior; a viewpoint from the front, 3/4, side or rear (yaw a
multiple of 45° ±10°) and from eye level to 30° down. Observations: StanfordExtra-24
keypoints with 2 px noise and the silhouette (``fitting.synthetic.make_synthetic``).

Scores, per pose-prior setting on the same cases: PA-MPVPE as a fraction of the true body
length (as ``bench_fit.py``); posture recovered (``priors.postures.classify_posture`` of the
fitted body, with the photographer's up known, against the case's cluster; the same rule on
the true bodies is reported as its own check); flips (fitted body facing more than 90° away
from the truth, in the ground plane); plausibility: the spine's lateral bend and torsion (sum
of |components| over the six spine joints, degrees), the worst joint-limit violation
(degrees, the model's default table), and the fractions of fits beyond 30° of bend / 5° of
violation (the issue's targets on real dogs); seconds per instance.

``--pose-prior none`` is main's fitter (the L2 pose prior on every joint), ``default`` the
shipped posture prior (``fitting.defaults.default_pose_prior``); ``both`` runs both.
``--random-poses N`` also runs ``bench_fit.py``'s random-pose quadruped recovery (N cases) with
each setting. ``--cluster-start`` adds one more start per case, the representative of its true
posture cluster at the true facing (an oracle bound for posture hypotheses). ``--truncate
FRAC`` cuts each image off FRAC of the body's box height above its bottom
(``fitting.synthetic.crop_bottom``: a body cut by the image border, its paws or hooves and
their keypoints out of the picture). ``--shapes generator`` draws each case's shape from the
generator's own bodies of its family (``bodymodels/data/demr_quadruped_family_samples.npz``,
the archetypes the shape space was learned from: pendant, pricked and sideways ears as the
breeds carry them) instead of the family's Gaussian, whose mean holds every ear half-way;
``--ear-jitter-deg`` turns each true ear by that SD about each axis (attention and mood). The
ears are scored in 3D either way: the angle between the fitted and the true ear direction in
the head frame (``priors.ear_carriage``), and how often the nearest carriage (erect / drop /
semi) is the true one. Figures are appended to bench/results/quadruped_real.txt.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch
from bench_fit import HELD_OUT  # the real-dog protocol's held-out keypoints
from timing import append_results, apply_overrides, run_header  # bench/timing.py

from bodymodels import BodyModel, load_model
from bodymodels.rotations import axis_angle_to_matrix, matrix_to_axis_angle
from fitting import BodyFitter, FitConfig
from fitting.defaults import default_pose_prior, default_priors, model_priors
from fitting.metrics import pa_mpvpe, pck, pck_norm_mask_area
from fitting.plausibility import PAW_JOINTS, ground_elevation_deg
from fitting.problem import BodyParams
from fitting.run import resolve_holdout
from fitting.synthetic import crop_bottom, make_synthetic
from priors.ear_carriage import ear_carriage_prior_for_model
from priors.posture_library import FAMILIES
from priors.posture_prior import TEST_SEED, library_samples
from priors.postures import TAIL_PARTS, classify_posture, posture_clusters

LAYOUT = "stanford_extra24"
CLUSTERS = ("stand", "sit", "lie", "lie_lateral")
STANDING_GROUPS = ("stand", "walk", "trot", "gallop")
#: The built-in quadruped generator's bodies (``--shapes generator``).
GENERATOR_SAMPLES = Path(__file__).resolve().parents[1] / (
    "bodymodels/data/demr_quadruped_family_samples.npz"
)
SPINE = ("pelvis0", "spine", "spine0", "spine1", "spine2", "spine3")
#: viewpoints: yaw multiples of 45° (0 frontal, 90 side, 180 rear) jittered by ±this
YAW_JITTER_DEG = 10.0
PITCH_RANGE_DEG = (0.0, 30.0)  # eye level to 30° down


def make_cases(
    model, shape_prior, n: int, seed: int, clusters=CLUSTERS, yaws_deg=None,
    shuffle_tails: bool = False, shapes: str = "prior", ear_jitter_deg: float = 0.0,
    families: tuple[str, ...] = FAMILIES,
) -> dict:  # fmt: skip
    """``n`` cases: family, cluster, library entry, body pose (J-1,3), posture root (3,3),
    betas (S,), yaw (radians) each (see the module docstring). ``clusters`` restricts the
    postures, ``yaws_deg`` the viewpoints (base yaws in degrees, 0 frontal, 90 side, 180 rear,
    each jittered by :data:`YAW_JITTER_DEG`; None: the multiples of 45); ``shapes`` and
    ``ear_jitter_deg`` as ``--shapes`` / ``--ear-jitter-deg`` (module docstring); ``families``
    the families drawn, in turn."""
    rng = np.random.default_rng(seed)
    gen = np.load(GENERATOR_SAMPLES) if shapes == "generator" else None
    yaws = np.arange(0.0, 360.0, 45.0) if yaws_deg is None else np.asarray(yaws_deg, float)
    s = library_samples(model, "test", 8, TEST_SEED + seed, include_authored=False)
    groups, fams = np.array(s.groups), np.array(s.families)
    cases = {k: [] for k in ("family", "cluster", "name", "pose", "root", "betas", "yaw")}
    families = [f for f in families if np.any((fams == f) & np.isin(groups, clusters))]
    if not families:
        raise SystemExit(f"no {'/'.join(clusters)} library poses")
    for i in range(n):
        family = families[i % len(families)]
        have = [c for c in clusters if np.any((fams == family) & (groups == c))]
        cluster = have[(i // len(FAMILIES)) % len(have)]
        ok = np.isin(groups, STANDING_GROUPS) if cluster == "stand" else groups == cluster
        k = int(rng.choice(np.flatnonzero(ok & (fams == family))))
        cases["family"].append(family)
        cases["cluster"].append(cluster)
        cases["name"].append(s.names[k])
        cases["pose"].append(s.poses[k, 1:])
        cases["root"].append(s.roots[k])
        cls = shape_prior.class_index(family)
        if gen is None:
            cases["betas"].append(shape_prior.sample(cls, 1, rng)[0])
        else:
            fam_rows = np.flatnonzero(gen["family_names"][gen["family"]] == family)
            row = gen["betas"][int(rng.choice(fam_rows))][: model.num_betas]
            cases["betas"].append(torch.as_tensor(row, dtype=model.v_template.dtype))
        yaw = yaws[rng.integers(0, len(yaws))] + rng.uniform(-YAW_JITTER_DEG, YAW_JITTER_DEG)
        cases["yaw"].append(np.radians(yaw))
    if ear_jitter_deg > 0:
        for name in ("LEar", "REar"):
            j = model.joint_names.index(name) - 1  # no root row
            for k in range(n):
                turn = axis_angle_to_matrix(
                    torch.as_tensor(rng.normal(0.0, np.radians(ear_jitter_deg), 3))
                )
                pose = torch.as_tensor(cases["pose"][k]).clone()
                pose[j] = matrix_to_axis_angle(turn @ axis_angle_to_matrix(pose[j].double()))
                cases["pose"][k] = pose.to(torch.as_tensor(cases["pose"][k]).dtype)
    if shuffle_tails:  # any posture with any tail carriage: tails permuted within a family
        tail = [model.joint_names.index(j) - 1 for j in TAIL_PARTS["tail"]]  # no root row
        fam = np.asarray(cases["family"])
        for f in np.unique(fam):
            idx = np.flatnonzero(fam == f)
            tails = [cases["pose"][k][tail].copy() for k in rng.permutation(idx)]
            for k, t in zip(idx, tails, strict=True):
                cases["pose"][k] = cases["pose"][k].copy()
                cases["pose"][k][tail] = t
    return cases


def _plausibility(model, limits, pose: torch.Tensor) -> dict[str, np.ndarray]:
    """Per fit: spine lateral bend and torsion sums (deg; body-frame Y / Z components of the
    spine joints' local rotations) and the worst joint-limit violation (deg)."""
    idx = [model.joint_names.index(n) for n in SPINE]
    sp = torch.rad2deg(pose[:, idx].double())
    worst = torch.rad2deg(limits.violations(pose.to(limits.lower.dtype)).abs().amax((1, 2)))
    return {
        "bend": sp[..., 1].abs().sum(-1).numpy(),
        "twist": sp[..., 2].abs().sum(-1).numpy(),
        "limit": worst.double().numpy(),
    }


def _ear_scores(ears, fit: BodyParams, truth: BodyParams) -> dict[str, list]:
    """Per case: the angle (deg) between fitted and true ear directions in the head frame,
    mean of both ears, and the nearest carriage of the fit and of the truth (``ears``: the
    model's float64 ear-carriage prior)."""
    dirs, names = [], []
    with torch.no_grad():
        for p in (fit, truth):
            rot = axis_angle_to_matrix(p.pose[:, list(ears.ear_joints)].double())
            dirs.append(ears.directions(p.betas.double(), rot))
            names.append(ears.nearest_carriage(dirs[-1]))
    cos = (dirs[0] * dirs[1]).sum(-1).clamp(-1.0, 1.0)
    deg = torch.rad2deg(torch.acos(cos)).mean(-1)
    return {"ear_deg": deg.tolist(), "ear_carriage": names[0], "true_carriage": names[1]}


def cluster_start(model, shape_prior, cases, sl, syn, roots) -> BodyParams:
    """An extra start per case (``--cluster-start``): the representative of its TRUE
    posture cluster (``posture_clusters``, the case's family) turned to the true facing, on
    the family's mean shape: what a posture hypothesis with the right cluster and yaw gives
    (an oracle upper bound for posture hypotheses, not a fitter setting)."""
    upright = axis_angle_to_matrix(syn.truth.pose[:, 0].double()) @ roots.double().transpose(1, 2)
    pose, betas = [], []
    for k, i in enumerate(range(sl.start, sl.stop)):
        post = {p.name: p for p in posture_clusters(model, cases["family"][i])}[cases["cluster"][i]]
        p = torch.as_tensor(post.pose).clone()
        p[0] = matrix_to_axis_angle(upright[k] @ torch.as_tensor(post.root))
        pose.append(p)
        betas.append(shape_prior.class_means()[shape_prior.class_index(cases["family"][i])])
    return BodyParams(torch.stack(betas).double(), torch.stack(pose), syn.truth.transl.clone(),
                      syn.truth.focal.clone())  # fmt: skip


def run_setting(
    model, cases, fitter, limits, batch: int, seed: int, oracle_start: bool = False,
    holdout: bool = False, truncate: float = 0.0,
) -> dict:  # fmt: skip
    """Fit every case with ``fitter``; per-case scores. ``holdout``: the tail end, chin and
    ear tips are held out of the fit, as for the real dogs, and scored (PCK@0.15 of the
    square root of the mask area, against their noisy projections)."""
    res = {k: [] for k in ("pa", "flip", "posture", "truth_posture", "bend", "twist", "limit")}
    res.update(elev_fit=[], elev_true=[])
    res.update(ear_deg=[], ear_carriage=[], true_carriage=[])
    ears = ear_carriage_prior_for_model(model)
    ears = None if ears is None else ears.double()  # scored in float64, converted once
    res["held"] = {name: [] for name in HELD_OUT}
    held = torch.as_tensor(resolve_holdout(HELD_OUT, LAYOUT))
    t_total, n = 0.0, len(cases["family"])
    sp = fitter.priors.shape_prior
    paws = [model.joint_names.index(j) for j in PAW_JOINTS]
    for start in range(0, n, batch):
        sl = slice(start, min(n, start + batch))
        b = sl.stop - sl.start
        roots = torch.as_tensor(np.stack(cases["root"][sl]))
        syn = make_synthetic(
            model, LAYOUT, b, seed=20_000 + 7919 * seed + start, noise_px=2.0, masks=True,
            betas=torch.as_tensor(np.stack(cases["betas"][sl])),
            yaw=torch.as_tensor(cases["yaw"][sl]),
            body_pose=torch.as_tensor(np.stack(cases["pose"][sl])), root_body=roots,
            pitch_range_deg=PITCH_RANGE_DEG,
        )  # fmt: skip
        syn.obs.class_index = torch.as_tensor([sp.class_index(f) for f in cases["family"][sl]])
        init = cluster_start(model, sp, cases, sl, syn, roots) if oracle_start else None
        obs = crop_bottom(syn.obs, truncate) if truncate > 0 else syn.obs
        if holdout:
            obs.eval_confidence = obs.confidence.clone()
            obs.confidence[:, held] = 0.0
        t0 = time.perf_counter()
        out = fitter.fit(obs, init=init)
        t_total += time.perf_counter() - t0
        if holdout:
            norm = pck_norm_mask_area(torch.tensor([float(m.sum()) for m in obs.masks]))
            for name, k in zip(HELD_OUT, torch.nonzero(held).flatten().tolist(), strict=True):
                vis = obs.eval_confidence[:, k : k + 1] > 0
                got = pck(out.keypoints_2d[:, k : k + 1], obs.keypoints[:, k : k + 1], vis, 0.15,
                          norm)  # fmt: skip
                res["held"][name] += got[torch.isfinite(got)].tolist()
        p = out.params
        with torch.no_grad():
            fit = model(p.betas.float(), p.pose.float(), p.transl.float())
            rest = model(syn.truth.betas.float())
        length = (rest.vertices[..., 2].amax(1) - rest.vertices[..., 2].amin(1)).double()
        res["pa"] += (pa_mpvpe(fit.vertices.double(), syn.vertices) / length).tolist()
        r_true = axis_angle_to_matrix(syn.truth.pose[:, 0].double())
        up = (r_true @ roots.transpose(1, 2).double())[..., 1]  # the body frame's +Y, upright
        r_fit = axis_angle_to_matrix(p.pose[:, 0].double())
        f_true, f_fit = r_true[..., 2], r_fit[..., 2]
        flat = [f - (f * up).sum(-1, keepdim=True) * up for f in (f_true, f_fit)]
        res["flip"] += ((flat[0] * flat[1]).sum(-1) < 0).tolist()
        for key, jts in (("elev_fit", fit.joints.double()), ("elev_true", syn.joints.double())):
            res[key] += ground_elevation_deg(jts[:, paws], jts.mean(1)).tolist()
        for i in range(b):
            u = up[i].numpy()
            res["posture"].append(classify_posture(fit.joints[i].double().numpy(), u))
            res["truth_posture"].append(classify_posture(syn.joints[i].numpy(), u))
        for k, v in _plausibility(model, limits, p.pose[:, :].double().cpu()).items():
            res[k] += v.tolist()
        if ears is not None:
            for k, v in _ear_scores(ears, p, syn.truth).items():
                res[k] += v
    res["seconds"] = t_total / n
    return res


def summarise(label: str, cases, res) -> list[str]:
    pa = np.asarray(res["pa"]) * 100
    truth = np.asarray(cases["cluster"])
    got, self_check = np.asarray(res["posture"]), np.asarray(res["truth_posture"])
    bend, twist, lim = (np.asarray(res[k]) for k in ("bend", "twist", "limit"))
    lines = [
        f"{label}: PA-MPVPE mean {pa.mean():.2f}% median {np.median(pa):.2f}% of body length; "
        f"posture correct {np.mean(got == truth) * 100:.1f}% (the rule on the true bodies "
        f"{np.mean(self_check == truth) * 100:.0f}%); flips {np.mean(res['flip']) * 100:.1f}%; "
        f"spine lateral bend mean {bend.mean():.1f}° (>30°: {np.mean(bend > 30) * 100:.0f}%), "
        f"torsion mean {twist.mean():.1f}°; worst joint-limit violation mean {lim.mean():.1f}° "
        f"(>5°: {np.mean(lim > 5) * 100:.0f}%); {res['seconds']:.2f} s/instance"
    ]
    per = []
    for c in CLUSTERS:
        m = truth == c
        if m.any():
            wrong = {
                k: int(np.sum(got[m] == k)) for k in CLUSTERS if k != c and np.any(got[m] == k)
            }
            per.append(f"{c} n={m.sum()} PA {pa[m].mean():.2f}% correct "
                       f"{np.mean(got[m] == c) * 100:.0f}% (as {wrong or '-'})")  # fmt: skip
    lines.append("  by true posture: " + "; ".join(per))
    fam = np.asarray(cases["family"])
    by_family = [
        f"{f} PA {pa[m].mean():.2f}% posture {np.mean(got[m] == truth[m]) * 100:.0f}%"
        for f in FAMILIES
        for m in [fam == f]
        if m.any()
    ]
    lines.append("  by family: " + "; ".join(by_family))
    grounded = truth != "lie_lateral"
    if res["elev_fit"] and grounded.any():
        err = np.abs(np.asarray(res["elev_fit"]) - np.asarray(res["elev_true"]))[grounded]
        true_e = np.asarray(res["elev_true"])[grounded]
        lines.append(
            f"  camera elevation over the paws' plane (not lying on the side, n={grounded.sum()}): "
            f"error mean {err.mean():.1f}° median {np.median(err):.1f}° (>15°: "
            f"{np.mean(err > 15) * 100:.0f}%); true {true_e.min():.0f}..{true_e.max():.0f}°"
        )
    if res["ear_deg"]:
        deg = np.asarray(res["ear_deg"])
        fitc, truec = np.asarray(res["ear_carriage"]), np.asarray(res["true_carriage"])
        per = "; ".join(
            f"{c} n={np.sum(truec == c)} {deg[truec == c].mean():.1f}° "
            f"right {np.mean(fitc[truec == c] == c) * 100:.0f}%"
            for c in ("erect", "drop", "semi")
            if np.any(truec == c)
        )
        lines.append(
            f"  ears in 3D (head frame): direction error mean {deg.mean():.1f}° median "
            f"{np.median(deg):.1f}°; carriage right {np.mean(fitc == truec) * 100:.0f}%; by true "
            f"carriage: {per}"
        )
    every = [h for v in res["held"].values() for h in v]
    if every:
        parts = ", ".join(f"{n} {np.mean(v):.2f}" for n, v in res["held"].items() if v)
        lines.append(f"  held out of the fit, PCK@0.15: all {np.mean(every):.3f}; {parts}")
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=48, help="cases (default: %(default)s; 0: none)")
    ap.add_argument("--seed", type=int, default=0, help="case set (default: %(default)s)")
    ap.add_argument("--batch", type=int, default=48, help="instances per fit call")
    ap.add_argument("--pose-prior", choices=("both", "default", "none"), default="both")
    ap.add_argument(
        "--random-poses", type=int, default=0,
        help="also run bench_fit.py's random-pose quadruped recovery on N cases",
    )  # fmt: skip
    ap.add_argument(
        "--learned-pose-weight", type=float, default=None,
        help="weight of the learned pose prior (default: FitConfig's)",
    )  # fmt: skip
    ap.add_argument(
        "--cluster-start", action="store_true",
        help="oracle: also start each fit from its true posture cluster at the true facing",
    )  # fmt: skip
    ap.add_argument(
        "--pose-prior-file", default=None,
        help="the 'default' setting fits with this pose prior file, as fit.py's "
             "--quadruped-pose-prior does (over every joint: instead of the shipped prior; over "
             "some, e.g. a part-pose prior: combined with it)",
    )  # fmt: skip
    ap.add_argument(
        "--clusters", default=",".join(CLUSTERS),
        help="posture clusters of the cases (comma list; default: %(default)s)",
    )  # fmt: skip
    ap.add_argument(
        "--yaws", default=None,
        help="viewpoints: base yaws in degrees (comma list; 0 frontal, 90 side, 180 rear; "
             "default: every multiple of 45)",
    )  # fmt: skip
    ap.add_argument(
        "--holdout", action="store_true",
        help="hold the tail end, chin and ear tips out of the fits and score them, as the real "
             "dogs' held-out PCK is taken",
    )  # fmt: skip
    ap.add_argument(
        "--shuffle-tails", action="store_true",
        help="permute the tail carriages among the cases of a family (any posture with any "
             "tail, as real animals carry them; the library ties each posture to its tails)",
    )  # fmt: skip
    ap.add_argument(
        "--truncate", type=float, default=0.0,
        help="cut each image off this fraction of the body's box height above its bottom "
             "(a body cut by the image border; default: %(default)s)",
    )  # fmt: skip
    ap.add_argument(
        "--shapes", choices=("prior", "generator"), default="prior",
        help="shapes: drawn from the family's shape prior, or the generator's own bodies "
             "(archetypes; their ears as the breeds carry them)",
    )  # fmt: skip
    ap.add_argument(
        "--families", default=",".join(FAMILIES),
        help="families of the cases, drawn in turn (comma list; default: %(default)s)",
    )  # fmt: skip
    ap.add_argument(
        "--ear-jitter-deg", type=float, default=0.0,
        help="SD (degrees, per axis) of a random turn of each true ear (default: %(default)s)",
    )  # fmt: skip
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="FitConfig setting for the fits, repeatable (e.g. "
                         "quadruped.posture_runner_up=False)")  # fmt: skip
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    model = BodyModel(load_model("builtin_quadruped"), torch.float32)
    shape_prior, limits = default_priors(model)
    cfg = apply_overrides(FitConfig(), args.set)
    if args.learned_pose_weight is not None:
        cfg.weights.learned_pose_prior = args.learned_pose_weight
    clusters = tuple(c for c in args.clusters.split(",") if c)
    yaws = None if args.yaws is None else [float(y) for y in args.yaws.split(",") if y]
    cases = make_cases(model, shape_prior, args.n, args.seed, clusters, yaws, args.shuffle_tails,
                       args.shapes, args.ear_jitter_deg,
                       tuple(f for f in args.families.split(",") if f))  # fmt: skip
    w = cfg.weights.learned_pose_prior
    lines = [run_header(f"bench_quadruped_real n={args.n} seed={args.seed} layout={LAYOUT} "
                        f"model={model.name} learned_pose_prior={w:g} "
                        f"clusters={','.join(clusters)} yaws={args.yaws or 'all'} "
                        f"set={','.join(args.set) or '-'} "
                        f"shuffle_tails={args.shuffle_tails} holdout={args.holdout} "
                        f"truncate={args.truncate:g} shapes={args.shapes} "
                        f"ear_jitter_deg={args.ear_jitter_deg:g} "
                        f"families={args.families}")]  # fmt: skip
    settings = ("none", "default") if args.pose_prior == "both" else (args.pose_prior,)
    for setting in settings:
        prior = default_pose_prior(model) if setting == "default" else None
        label = "main (L2 pose prior)" if setting == "none" else "posture prior (default)"
        if setting == "default" and args.pose_prior_file:
            prior = model_priors(model, None, args.pose_prior_file)[2]  # as fit.py combines
            label = f"posture prior ({args.pose_prior_file})"
        fitter = BodyFitter(model, cfg, shape_prior, limits, prior)
        if args.cluster_start:
            label += ", + oracle start from the true posture cluster"
        if args.n > 0:
            res = run_setting(model, cases, fitter, limits.double(), args.batch, args.seed,
                              args.cluster_start, args.holdout, args.truncate)  # fmt: skip
            lines += summarise(label, cases, res)
        if args.random_poses:
            from bench_fit import recovery

            sub: list[str] = []
            recovery("builtin_quadruped", LAYOUT, args.random_poses, 50, cfg, sub, args.seed,
                     pose_prior=prior)  # fmt: skip
            lines += [f"  random-pose bench_fit recovery, {label}: {s}" for s in sub]
    append_results("quadruped_real.txt", lines)


if __name__ == "__main__":
    main()
