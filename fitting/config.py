"""Typed configuration of the fitter: the single source of the CLI defaults.

Loss weights: the keypoint term is a confidence-weighted mean of Geman–McClure residuals of
pixel errors divided by the instance's bbox size, so the weights below are independent of image
resolution. For reference, the DeMR paper trains its *regressor* with λ_f^h = 15 (human full
keypoints), λ_f^a = 5 (animal full keypoints), λ_s = 0.1 (sub-keypoints), λ_sil = 0.0075
(silhouette negative IoU) and λ_sh^a = 1e-5 (class-selective shape prior) on un-normalised
pixel losses; SMPLify-X/SMALify stage weights are in ``shared/reference`` notes.

The fitter's prior weights follow from a noise model rather than from those: with residuals
normalised by a bbox of ~150 px and σ = 0.1, the keypoint term equals the keypoint negative
log-likelihood of 2 px Gaussian noise divided by ~480 (for 17 keypoints), so a Gaussian prior
NLL of ``x²/(2s²)`` enters with weight ``1/(2 s² · 480)``: ≈1e-3 for unit-variance betas and
≈1e-2 for local rotations of s ≈ 0.25 rad. ``bench/bench_fit.py`` reports what they give.
The quadruped pose prior's default (``ClassSettings.pose_prior``) is 3x that (s ≈ 0.19 rad):
keypoints leave limbs' depth, ears and tails ambiguous, and a fit that prefers the smaller
rotation picks better among those modes — synthetic PA-MPVPE 2.92 -> 2.84%, held-out
StanfordExtra keypoints PCK@0.15 0.65 -> 0.72 (``bench/results``). Humans keep 1e-2 (see
``FitConfig.human``).

A learned pose prior enters as weight x twice its NLL (x the squared Mahalanobis distance for
one Gaussian), so the same noise model gives 1/(2 · 480) ≈ 1e-3 for a prior that is the true
distribution of poses: the default of ``LossWeights.learned_pose_prior``. The model scales
with the keypoint noise relative to the box: 2 px on a 460 px person (the realistic bench's:
f = 1500 px, 3-8 m) gives ≈1e-4, and so do accurate annotations of large people. Humans'
motion-capture prior (``ClassSettings.learned_pose_prior``) takes 1e-4. Measured on the 6
validation clips of the motion-capture training split (60 frames,
``bench/bench_human_pose_prior.py --split val``; PA-MPJPE of the 12 limb joints vs the motion
capture, COCO-17 / 12 limb joints; the floor, the retargeted truth's own error, is ~43 mm):
no learned prior 147.5 / 157.8 mm; the flow 1e-4 99.4 / 108.7, 3e-4 81.2 / 88.1, 1e-3
75.2 / 76.8 mm; the 8-component mixture 1e-4 85.1 / 89.1, 3e-4 80.4 / 92.9, 1e-3 87.0 / 98.9,
3e-3 100.9 / 100.2 mm. Larger weights fit the bench better (they also absorb the body model's
mismatch with the motion-capture subjects) but not real people, whose poses the CMU clips do
not all cover: on the 12 COCO people of ``../shared/data/mmpose_samples`` the mean 2D error is
3.55 px without a learned prior, 3.33 px with the flow at 1e-4, 5.58 px at 3e-4, 10.1 px at
1e-3 (two people bent into the prior's poses, 42 px off), and 6.08 px with the mixture at
1e-4 (its energies are ~10x the flow's); 5 MPII people 9.02 / 9.22 px (flow, 1e-4).

So humans anneal the learned prior, as SMPLify anneals its pose prior's weight from stage to
stage: 1e-3 (``ClassSettings.learned_pose_prior``) while the selection and pose+shape stages
choose the pose's mode, then 1e-4 (``learned_pose_prior_final``, the noise model's weight)
in a final pose+shape stage, in the choice of the finished problem and in the silhouette and
sequence stages, and (``anneal_compete``) the pose+shape stage also runs at 1e-4 from the
chosen placement with the body pose restarted, competing on that final objective, so a pose
the strong prior bends into a mode the keypoints contradict (sitting, crouching) is refused.
Validation clips, COCO-17 / 12 limb joints: 71.7 / 76.9 mm (one weight of 1e-4: 99.4 / 108.7;
annealing without the competing problems 70.9 / 74.9); the 12 real COCO people 2.88 px (one
weight of 1e-4: 3.33; annealing without them: 6.30, the sitting and crouching people 28 and
22 px off); the 5 MPII people 7.73 px (9.22; 12.81). Held-out clips (n=60, seed 0):
89.9 / 93.3 mm (one weight of 1e-4: 112.6 / 124.5). ``bench/results/human_pose_prior.txt``
has the table. The competing problems now run batched beside the strong-weight ones in the one
pose+shape stage (the same results; a one-image keypoint-only fit 2.63 -> 1.54 s then).

Since the exemplar starts (``exemplar_starts``; they settle the limbs' depth order and the
facing, which the strong weight had to do before) the final weight is 3e-4 with the prior
made robust (``learned_pose_robust`` 30 nats: held-out poses score ~68 nats on average, so a
pose deep in the prior's tails costs a bounded extra). Held-out clips, COCO-17 / 12 limb
joints / 12 limb joints projected from the mocap itself: n=60 seed 0 64.0 / 60.1 / 66.6 mm
(1e-4, not robust) -> 62.3 / 58.6 / 67.7; n=100 seed 1 67.9 / 65.8 / 74.1 -> 66.2 / 64.7 /
73.1; the 12 COCO people 2.93 -> 2.62 px, the 5 MPII people 6.22 -> 5.82 px, COCO
pseudo-label acceptance 11/14 both. 3e-4 without the robust form bent two COCO people into
the prior's poses (6.41 px); robust at 1e-4 fitted the bench worse (69.5 / 66.0 / 76.5, seed
1); one robust weight of 1e-3, no annealing: COCO 4.98 px.

Humans do not fit their masks (``ClassSettings.use_masks``). A person's mask is of the clothed,
haired person, larger than the body (Bălan & Black 2008, "The Naked Truth: Estimating Body
Shape Under Clothing"), and fitting a naked body to it inflates the body. Synthetic people
(``make_synthetic``, 256 px images, pose scale 0.15, seeds 4 and 5, 8 people) with masks
dilated by 4 px a side: PA-MPVPE 125 mm fitting the mask, 76 mm without it, 130 mm fitting it
with the shape frozen in the silhouette stage. With exact masks: 65 mm fitting it, 76 mm
without. On the 12 real COCO people the 2D error is the same, 2.71 -> 2.70 px (10 better, a
crouching catcher seen from behind and a woman on a low chair worse: 7.5 -> 10.4 and 3.6 ->
7.5 px). The mean betas go from (0.59, 0.29, -0.50, 1.05) to (0.57, 0.08, 0.30, 0.29), and
the heavy bellies of their side views are gone. Animals fit theirs: fur is in the shape space.
"""

from __future__ import annotations

from dataclasses import dataclass, field

__all__ = ["LIMB_FLIP_STAGES", "ClassSettings", "FitConfig", "LossWeights"]

#: Where the limb depth flips are tried (``ClassSettings.limb_flip_stage``): after the
#: selection stage on every hypothesis (the pose+shape stage then refines them), after the
#: pose+shape stage on the finished problems, or both.
LIMB_FLIP_STAGES = ("select", "final", "select+final")


@dataclass
class LossWeights:
    """Weights of the objective terms (dimensionless; see module docstring). The pose prior's
    weight differs by body class: :attr:`ClassSettings.pose_prior`."""

    keypoints: float = field(default=1.0, metadata={"help": "full-keypoint reprojection term"})
    subkeypoints: float = field(
        default=1.0, metadata={"help": "sub-keypoint term of the mimic (other-class) body"}
    )
    silhouette: float = field(default=1.0, metadata={"help": "silhouette negative IoU"})
    shape_prior: float = field(
        default=1e-3, metadata={"help": "class-selective shape prior (squared Mahalanobis)"}
    )
    joint_limits: float = field(
        default=1e-2, metadata={"help": "joint-limit penalty (squared hinge, rad^2)"}
    )
    learned_pose_prior: float = field(
        default=1e-3,
        metadata={
            "help": "pose prior from priors/ (squared Mahalanobis distance; twice the NLL for "
            "mixtures) on the joints it covers, when one is given; 1e-3 as the shape prior's, "
            "from the same noise model"
        },
    )
    temporal: float = field(
        default=10.0,
        metadata={
            "help": "temporal smoothness of sequences: squared acceleration of the 3D joints "
            "(m^2, mean over joints) of three consecutive frames"
        },
    )


@dataclass
class ClassSettings:
    """Schedule and prior settings that differ between body classes (``FitConfig.human``,
    ``FitConfig.quadruped``; the defaults here are the quadruped's)."""

    rigid_iterations: int = field(
        default=10, metadata={"help": "iterations of the rigid stage (orientation, translation)"}
    )
    keep_hypotheses: int = field(
        default=2,
        metadata={
            "help": "hypotheses per instance carried from the selection through the pose+shape "
            "stage, the lowest final objective winning"
        },
    )
    pose_iterations: int = field(
        default=110, metadata={"help": "pose+shape iterations on the kept hypotheses"}
    )
    pose_prior: float = field(
        default=3e-2,
        metadata={"help": "pose prior weight (squared norm of local axis-angle, rad^2)"},
    )
    joint_limits: float | None = field(
        default=1.0,
        metadata={
            "help": "joint-limit penalty weight (squared hinge, rad^2) for this class; unset: "
            "--fit-weights-joint-limits. Quadrupeds 1.0: at 1e-2 a 10 deg excess costs 3e-4, "
            "less than one keypoint a few percent of the box off, and the 12 StanfordExtra "
            "dogs. fits exceed the anatomical limits by up to 23 deg (elbows and stifles "
            "abducted 15-23 deg); at 1.0 by at most 3.4 deg (bench/bench_joint_limits.py)"
        },
    )
    shape_prior: float | None = field(
        default=None,
        metadata={
            "help": "shape-prior weight (squared Mahalanobis) for this class; unset: "
            "--fit-weights-shape-prior"
        },
    )
    ear_carriage: float = field(
        default=5e-3,
        metadata={
            "help": "weight of the ear-carriage prior (twice its NLL: a mixture of erect, drop "
            "and semi carriages weighted by the breeds' census, priors/ear_carriage.py), "
            "charged on the ears instead of the L2 pose prior in the silhouette stages (the "
            "keypoint stages, which choose the posture, keep the L2 prior on them), on models "
            "with ears; 0: off. 5e-3: near a carriage the energy is ~weight x kappa (6) x the "
            "squared angle, the stiffness of the L2 pose prior (3e-2) it replaces there. "
            "Measured on 12 StanfordExtra dogs (ear tips, tail end, chin held out), held-out "
            "PCK@0.15 / IoU over 8 numerically equivalent runs (batch sizes 1, 4, 6, 16 and two "
            "exact rewritings of the priors; single runs move by +-0.03): off 0.625-0.653 "
            "(median 0.625) / 0.858-0.862; 5e-3 0.681-0.736 (median 0.708) / 0.853-0.858. "
            "One run each: 1e-2 0.729 / 0.858, 3e-2 0.729 / 0.857. Charged in every stage: 5e-3 "
            "0.736 / 0.851, 3e-2 0.792 / 0.855, but freeing the ears in the keypoint stages "
            "moved the posture of the dog lying on a desk (n02093754_1148) to standing. "
            "Generator dogs (bench_quadruped_real.py --shapes generator --families dog "
            "--ear-jitter-deg 10 --holdout, 48, seed 0), off / 5e-3: ear direction error "
            "35.0 / 43.3 deg, held-out PCK 0.740 / 0.708 (their fitted shapes already carry "
            "the truth's ears; their semi carriages, 15 of 48 against 9% of the breeds, are "
            "pulled to drop; erect ones are missed either way)"
        },
    )
    learned_pose_prior: float | None = field(
        default=None,
        metadata={
            "help": "weight of a learned pose prior (twice its NLL) on the joints it covers, "
            "for this class (with learned_pose_prior_final: in the stages that choose the "
            "pose's mode); unset: LossWeights.learned_pose_prior"
        },
    )
    learned_pose_robust: float = field(
        default=0.0,
        metadata={
            "help": "robust scale tau of the learned pose prior: its energy E is charged as "
            "tau log(1 + E/tau), so poses far in the prior's tails (activities its data did not "
            "hold) cost a bounded extra and the keypoints decide (0: E as is)"
        },
    )
    learned_pose_prior_final: float | None = field(
        default=None,
        metadata={
            "help": "weight of the learned pose prior in the final refinement (SMPLify-style "
            "annealing): the selection and pose+shape stages charge learned_pose_prior and "
            "choose the pose's mode, then a final pose+shape stage (final_iterations), the "
            "choice of the finished problem, the silhouette and sequence stages charge it, so "
            "the keypoints are matched within that mode; unset: learned_pose_prior throughout"
        },
    )
    final_iterations: int = field(
        default=40,
        metadata={
            "help": "iterations of the final pose+shape stage at learned_pose_prior_final on "
            "the problems of the pose+shape stage; run only when that weight differs from "
            "learned_pose_prior"
        },
    )
    anneal_compete: bool = field(
        default=True,
        metadata={
            "help": "with learned_pose_prior_final set: the pose+shape stage also runs at the "
            "final weight from the same start, and those problems compete with the annealed "
            "ones on the final objective (the strong prior proposes a mode, the keypoints may "
            "refuse it: poses its data did not hold, e.g. sitting, crouching)"
        },
    )
    use_masks: bool = field(
        default=True,
        metadata={
            "help": "fit this class's masks when an instance has one (the silhouette stage, "
            "and the silhouette terms in choosing between hypotheses). Humans: off. A person's "
            "mask is of the clothed, haired person, larger than the body (Balan & Black 2008, "
            "'The Naked Truth'), and fitting it inflates the body (fitting/config.py's module "
            "docstring has the figures). Animals' masks are their bodies: fur is in the shape "
            "space"
        },
    )
    outline: float = field(
        default=3.0,
        metadata={
            "help": "weight of the mask-outline term (robust chamfer from the mask's contour to "
            "the mesh, in [0,1); fitting.silhouette.outline_term) in the silhouette stage"
        },
    )
    select_with_mask: bool = field(
        default=True,
        metadata={
            "help": "instances with a mask: the finished hypothesis or shape restart that is "
            "lowest counting its silhouette terms also goes through the silhouette stage, "
            "beside the one lowest without them, and the lower full objective of the two wins. "
            "Quadrupeds (on since 2026-12-24; before, the keypoints and priors alone chose "
            "between the best posture's hypotheses and the runner-up posture): the 12 "
            "StanfordExtra dogs IoU 0.851 -> 0.862, held-out PCK@0.15 0.625 -> 0.653, the "
            "sitting puppy n02093754_1845 sits (was lying, IoU 0.805 -> 0.900); realistic bench "
            "(bench_quadruped_real.py --n 48) PA-MPVPE 1.58 -> 1.59% (seed 0), 1.83 -> 1.78% "
            "(seed 1), postures unchanged (100%, 97.9%)"
        },
    )
    shape_hypothesis_axes: int = field(
        default=0,
        metadata={
            "help": "after the selection, the best hypothesis is also restarted with its shape "
            "moved by ±shape_hypothesis_sigma along this many leading principal axes of its "
            "class's shape prior (2 starts per axis; the lowest final objective wins)"
        },
    )
    limb_flips: tuple[str, ...] = field(
        default=(),
        metadata={
            "help": "limb bones whose depth flips are tried (upper_arm, forearm, thigh, shin; "
            "none by default: with the humans' exemplar starts the arm flips changed no fit of "
            "the held-out mocap bench, 0.0 mm, and 0.02 px on the real COCO people, for 8% of a "
            "one-image fit; before them they bought 1-2 mm; "
            "fitting.alternatives): the child joint moved along its camera ray to the other "
            "side of its bone's sphere, keeping the 2D exactly; per limb the alternative with "
            "the lowest objective (keypoints and priors) is kept, if lower"
        },
    )
    limb_flip_stage: str = field(
        default="final",
        metadata={"help": "where the limb flips are tried: " + ", ".join(LIMB_FLIP_STAGES)},
    )
    limb_flip_refine: int = field(
        default=20,
        metadata={
            "help": "pose+shape iterations run on every limb-flip alternative (and the problem "
            "itself) before they are compared (0: compared as flipped, exactly in 2D; a "
            "flipped bone keeps its twist only as far as the smallest rotation does, which "
            "the prior charges until the joints around it settle)"
        },
    )
    exemplar_starts: int = field(
        default=0,
        metadata={
            "help": "starts from real poses (fitting.exemplar_starts; BodyFitter(exemplars=...), "
            "by default the shipped motion-capture exemplars for SMPL-tree humans): per "
            "instance, the exemplars whose projections best match the keypoints, this many "
            "headings apart, join the yaw hypotheses (0: none)"
        },
    )
    posture_runner_up: bool = field(
        default=True,
        metadata={
            "help": "with posture starts: the best problem of the second-best posture after "
            "the selection stage also goes through the pose+shape stage and competes on the "
            "final objective (the selection stage's short fit can rank a sitting dog's sit "
            "start behind an end-on stand start); off: only the winning posture's problems "
            "go on. Measured (bench_quadruped_real.py, off -> on): sitting animals seen from "
            "the front (--clusters sit --yaws 0, 24 cases) posture right 91.7 -> 100%, "
            "PA-MPVPE 1.96 -> 1.73%; from the front or rear (--yaws 0,180, seed 1) sitting 83 "
            "-> 100% (2.74 -> 2.03%), lying 88 -> 100% (2.28 -> 1.50%); the standard 48 cases "
            "1.57 -> 1.57% and 97.9 -> 100% (seed 1: 1.74 -> 1.82%, 100% both: lateral lying "
            "1.68 -> 1.96%, where a stand start's fit sometimes wins the final objective); no "
            "measurable CPU time (the pose+shape stage fits 3 problems instead of 2)"
        },
    )
    posture_yaws: int = field(
        default=2,
        metadata={
            "help": "with posture starts (BodyFitter(postures=...)): yaw hypotheses of each "
            "posture kept after the rigid stage (lowest rigid objective) for the selection "
            "stage; the posture whose best selected problem is lowest counting the mask terms "
            "goes on (0: no posture starts). Quadrupeds, with the default sit / lie / lateral "
            "lying starts and the posture prior: realistic bench (bench_quadruped_real.py, 48 "
            "held-out library poses) PA-MPVPE 3.89 -> 1.51%, posture correct 75 -> 98%; random "
            "poses (bench_fit.py, 100) 3.75 -> 3.83%, flips 1 -> 2%; +5% CPU time for a "
            "one-image keypoint+silhouette fit (1 yaw per posture: the same time)"
        },
    )
    head_turn_starts: bool = field(
        default=True,
        metadata={
            "help": "with posture starts: also start standing with the head turned 55 deg to "
            "either side (the posture library's stand_head_left / stand_head_right; they "
            "compete as the stand posture). Measured (off -> on): the 12 StanfordExtra sample "
            "dogs at batch sizes 1/4/6/16 held-out PCK@0.15 0.681 / 0.694 / 0.736 -> 0.736 at "
            "every batch size (IoU 0.855-0.859 -> 0.857-0.862; a Weimaraner's raised docked "
            "tail 4.5 -> 0.35 thresholds); realistic bench (bench_quadruped_real.py, seed 0) "
            "PA-MPVPE 1.59 -> 1.61%, posture 100% both; the selection stage fits 18 problems "
            "instead of 14"
        },
    )


def _human_settings() -> ClassSettings:
    return ClassSettings(
        rigid_iterations=40,
        keep_hypotheses=1,
        pose_iterations=80,
        pose_prior=1e-2,
        shape_prior=2e-4,
        learned_pose_prior=1e-3,
        learned_pose_prior_final=3e-4,
        learned_pose_robust=30.0,
        outline=0.0,
        joint_limits=None,
        shape_hypothesis_axes=1,
        select_with_mask=True,
        use_masks=False,
        exemplar_starts=4,
        final_iterations=25,
        ear_carriage=0.0,
    )


@dataclass
class FitConfig:
    """Fitter schedule and options."""

    weights: LossWeights = field(default_factory=LossWeights)
    quadruped: ClassSettings = field(
        default_factory=ClassSettings,
        metadata={
            "help": "quadrupeds: a 10-iteration rigid stage, so that the yaw hypotheses stay "
            "apart until shape and pose are free (with the mean shape, 40 pull them to the same "
            "biased orientation); 2 hypotheses finished (PA-MPVPE 3.63 -> 3.39%); 110 pose "
            "iterations (converged: PA-MPVPE unchanged from 130); pose prior 3e-2 (see the "
            "module docstring); outline weight 3: it finds tails the IoU does not, held-out "
            "tail-end PCK@0.15 on 100 synthetic dogs 0.32 -> 0.66 (bench/bench_fit.py), 12 "
            "StanfordExtra dogs' held-out PCK 0.715 -> 0.736 (weights 1 and 10 did worse there); "
            "no shape restarts (2 axes lower PA-MPVPE by ~4% with keep_hypotheses=3, but the "
            "pose+shape stage then fits 7 problems per image instead of 2); the 2 hypotheses "
            "compared without the silhouette terms (with them PA-MPVPE rose on each of three "
            "case sets, 2.82/2.81/3.16 -> 2.85/2.89/3.17%)"
        },
    )
    human: ClassSettings = field(
        default_factory=_human_settings,
        metadata={
            "help": "humans: shape prior 2e-4 (1e-3 before: with it the shape stays near the "
            "mean and the trunk leans in depth to match a body's 2D proportions; held-out mocap "
            "bench, truth shapes fitted per clip, limbs regressed onto the mocap skeleton, "
            "seed 0 / seed 1: COCO-17 47.8 / 51.9 -> 45.1 / 48.7 mm, BODY-25 44.1 / 49.8 -> "
            "42.2 / 47.5, 12 limb joints 44.7 / 52.6 -> 44.5 / 51.0, keypoints of the mocap "
            "skeleton itself 63.7 / 68.6 -> 60.4 / 62.7 mm with trunk tilt over 15 deg 12 / 15 "
            "-> 5 / 10%; real COCO 2.70 -> 2.38 px, MPII 4.47 -> 4.29 px; on mean-shape "
            "validation clips 55.3 -> 55.5 mm (COCO-17), 58.7 -> 59.1 mm (limbs); 3e-4 in "
            "between, 1e-4 as good on the bench but "
            "4 of 17 real people's shapes then lie beyond the population's 99th percentile "
            "(squared Mahalanobis > 32 over 16 betas; at 2e-4 all below 28)); "
            "40 rigid iterations (the torso fixes the orientation; 10 raised "
            "flips 1 -> 3%); 1 hypothesis finished (their keypoints leave depth ambiguities the "
            "objective cannot rank: 2 raised flips 2 -> 3%); 4 exemplar starts (real poses matched "
            "to the keypoints; held-out mocap bench, 60 poses, PA-MPJPE COCO-17 90.0 -> 64.4 mm, "
            "12 limb joints 93.2 -> 63.2 mm; 8 starts the same); 80 pose iterations since then "
            "(130 before: real COCO pseudo-label acceptance 100 iterations 9/14, 130 11/14; with "
            "the exemplar starts 80 and 130 both 11/14, mocap bench unchanged; 60 raised the "
            "real COCO people's 2D error 2.62 -> 3.43 px); 25 final-stage iterations (40 before: "
            "held-out mocap 62.3 / 58.6 -> 62.0 / 58.4 mm on 60 poses, 66.2 / 64.7 -> 65.8 / "
            "64.9 on 100; real COCO 2.62 -> 2.71 px, MPII 5.82 -> 5.70 px; ~8% less time) and "
            "pose prior "
            "1e-2 for real COCO people ("
            "prior 3e-2 fits synthetic people better, 63 -> 60 mm, but accepts 8/14); no outline "
            "term (their keypoints pin every limb: synthetic PA-MPJPE 63.1 -> 63.5 mm with weight "
            "3, and one more real COCO person rejected); shape restarts along the leading axis: "
            "a wrong body size makes limbs lean in depth to match their 2D lengths, PA-MPJPE "
            "63.1 -> 60.3 mm (COCO-17), 43.2 -> 40.5 mm (BODY-25) for 3 problems per image "
            "instead of 1 (2 axes, 5 problems: the same errors); select_with_mask: a torso "
            "turned the wrong way fits the keypoints almost as well but not the mask, PA-MPJPE "
            "over three case sets of 100 COCO-17 59.9 -> 56.8 mm, BODY-25 45.0 -> 43.6 mm, for "
            "~50% more silhouette-stage time (choosing by the silhouette terms before the stage, "
            "one problem: 56.2 / 43.7 mm, but one of 12 real COCO people then ended at a "
            "keypoint error of 0.070 instead of 0.045 of its box; comparing the yaw hypotheses "
            "so too: mixed); arm depth flips after the pose+shape stage, refined 20 iterations: "
            "on 100 held-out CMU mocap poses (bench_human_mocap.py, keypoint-only, an 8-component "
            "mixture prior fitted to the mocap training clips) PA-MPJPE vs mocap COCO-17 100.1 "
            "-> 99.0 mm, 12 limb joints 115.7 -> 113.4, BODY-25 95.9 -> 94.7 (60 poses: COCO-17 "
            "98.4 -> 94.2); leg flips added nothing (98.4 -> 98.8 on the 60), nor did the "
            "refinement without flips (98.9); scored without refinement no flip is ever taken "
            "(the flipped bone's twist is charged by the prior until the joints settle); "
            "+12% CPU time for a one-image keypoint-only fit; masks not fitted (use_masks: "
            "clothing makes a person's mask larger than the body; the select_with_mask figures "
            "above are with exact synthetic masks fitted)"
        },
    )
    subkeypoint_setting: int = field(
        default=10, metadata={"help": "sub-keypoint setting for the mimic body: 0, 6, 10 or 15"}
    )
    yaw_hypotheses: int = field(
        default=8, metadata={"help": "initial orientations (yaw steps of 360/N degrees) tried"}
    )
    init_with_hypotheses: bool = field(
        default=True,
        metadata={"help": "with a given initialisation (regressor), still try the yaw hypotheses"},
    )
    select_iterations: int = field(
        default=40,
        metadata={"help": "pose+shape iterations run on every hypothesis before choosing one"},
    )
    shape_hypothesis_sigma: float = field(
        default=1.5, metadata={"help": "step of those shape restarts, in prior standard deviations"}
    )
    silhouette_iterations: int = field(
        default=100, metadata={"help": "pose+shape+silhouette iterations (when a mask is given)"}
    )
    sequence_iterations: int = field(
        default=60,
        metadata={
            "help": "iterations of the sequence stage, for observations with sequence ids: "
            "after the per-frame fits, all frames of a sequence are refined together with one "
            "shape (the mean of their fitted shapes, then fixed) and the temporal term"
        },
    )
    mimic_iterations: int = field(
        default=120, metadata={"help": "iterations fitting the mimic body (0 disables it)"}
    )
    lr_rigid: float = field(default=0.05, metadata={"help": "Adam step, rigid stage"})
    lr_pose: float = field(default=0.02, metadata={"help": "Adam step, pose/shape stages"})
    lr_silhouette: float = field(default=0.01, metadata={"help": "Adam step, silhouette stage"})
    shape_step_factor: float = field(
        default=3.0,
        metadata={
            "help": "Adam step of the shape coefficients as a multiple of the stage's step "
            "(a prior standard deviation is ~1 in betas but a rotation moves ~0.3 rad)"
        },
    )
    gmof_sigma: float = field(
        default=0.1, metadata={"help": "Geman-McClure scale, fraction of the bbox size"}
    )
    min_keypoints: int = field(
        default=4, metadata={"help": "fewest visible keypoints for a fit (else a failure record)"}
    )
    focal_factor: float = field(
        default=1.5, metadata={"help": "focal length as a multiple of the longer image side"}
    )
    optimise_focal: bool = field(
        default=False, metadata={"help": "also optimise the focal length (silhouette stage)"}
    )
    part_hypotheses: bool = field(
        default=True,
        metadata={
            "help": "before the silhouette stage, try raised/lowered/sideways tails and "
            "drooping/erect ears and keep what matches the mask best (models with a tail/ears)"
        },
    )
    silhouette_resolution: int = field(
        default=128, metadata={"help": "longer side in pixels of the silhouette crop grid"}
    )
    outline_sigma: float = field(
        default=0.1,
        metadata={"help": "Geman-McClure scale of the outline term, fraction of the grid side"},
    )
    silhouette_sigma: float = field(
        default=0.7, metadata={"help": "soft-silhouette blur in crop-grid pixels"}
    )
    convergence_window: int = field(
        default=10, metadata={"help": "iterations between per-sample convergence checks"}
    )
    convergence_tol: float = field(
        default=1e-4, metadata={"help": "relative loss improvement per window counted as progress"}
    )
    seed: int = field(default=0, metadata={"help": "random seed"})

    def class_settings(self, body_class: str) -> ClassSettings:
        """The settings of a body class: :attr:`human` for ``"human"``, else :attr:`quadruped`."""
        return self.human if body_class == "human" else self.quadruped
