"""Typed configuration of a pseudo-labelling run (``scripts/pseudo_label.py``).

Every command-line option of the script is a field below (``bodymodels.config`` builds the
argparse options from the ``help`` metadata); the accept/reject thresholds are documented in
``docs/pseudo_labelling.md``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from fitting.config import FitConfig

__all__ = ["ENGINES", "PseudoLabelConfig", "QualityThresholds"]

ENGINES = ("local", "ray")


@dataclass
class QualityThresholds:
    """Accept/reject thresholds of a pseudo-label (all must hold to accept)."""

    max_kp_err_norm: float = field(
        default=0.05,
        metadata={
            "help": "largest mean keypoint error of the fit divided by the instance's bbox size "
            "(longer side)"
        },
    )
    min_iou: float = field(
        default=0.6,
        metadata={
            "help": "smallest silhouette IoU of the fitted mesh against the mask (only instances "
            "with a mask)"
        },
    )
    max_shape_energy: float | None = field(
        default=None,
        metadata={
            "help": "largest squared Mahalanobis distance of the betas from their class (a mixture "
            "prior's moment-matched Gaussian: quality field shape_mahalanobis); unset: the "
            "chi-square 0.999 quantile with S (number of betas) degrees of freedom"
        },
    )
    min_visible_keypoints: int = field(
        default=8, metadata={"help": "fewest labelled keypoints the fit used"}
    )
    max_disagreement: float | None = field(
        default=None,
        metadata={
            "help": "largest regressor-fit disagreement (mean distance of their projected "
            "keypoints / bbox size); unset: not checked (NaN without an initializer)"
        },
    )
    max_limit_violation_deg: float | None = field(
        default=5.0,
        metadata={
            "help": "largest excess of the fitted pose over a joint's anatomical range, degrees "
            "(quality field limit_worst_deg; only --quality-plausibility-classes); unset: not "
            "checked"
        },
    )
    max_spine_lateral_deg: float | None = field(
        default=30.0,
        metadata={
            "help": "largest total lateral bending of the spine, degrees (quality field "
            "spine_lateral_deg, summed along the spine; quadrupeds only); unset: not checked"
        },
    )
    max_spine_torsion_deg: float | None = field(
        default=None,
        metadata={
            "help": "largest total spine torsion, degrees (quality field spine_torsion_deg); "
            "unset: not checked"
        },
    )
    max_paw_plane_pct: float | None = field(
        default=None,
        metadata={
            "help": "largest RMS distance of the four paws to their best-fitting plane, percent "
            "of body length (quality field paw_plane_pct; only fits whose posture is 'stand' "
            "or unknown, as sitting and lying animals lift paws); unset: not checked"
        },
    )
    max_ground_elevation_deg: float | None = field(
        default=None,
        metadata={
            "help": "largest elevation of the camera above the fitted paws' plane, degrees "
            "(quality field ground_elevation_deg; photographs: about 0 to 30-45 down; not "
            "for fits lying on their side); unset: not checked"
        },
    )
    min_ground_elevation_deg: float | None = field(
        default=None,
        metadata={
            "help": "smallest elevation of the camera above the fitted paws' plane, degrees "
            "(negative: the camera sees the ground from below); unset: not checked"
        },
    )
    plausibility_classes: str = field(
        default="quadruped",
        metadata={
            "help": "comma-separated body classes the plausibility thresholds above apply to "
            "(human fits have joint violations too: add 'human' to reject on them)"
        },
    )


@dataclass
class PseudoLabelConfig:
    """Options of a pseudo-labelling run."""

    human_model: str = field(
        default="human",
        metadata={"help": "human model: a file path, 'smpl', 'human' or 'builtin_human'"},
    )
    quadruped_model: str = field(
        default="quadruped",
        metadata={
            "help": "quadruped model: a file path, 'smal', 'quadruped' or 'builtin_quadruped'"
        },
    )
    human_shape_prior: str | None = field(
        default=None,
        metadata={"help": "shape prior file for the human model (as scripts/fit.py's)"},
    )
    human_pose_prior: str | None = field(
        default=None,
        metadata={
            "help": "pose prior file for the human model, or 'none' (as scripts/fit.py's)",
            "parse": str,
        },
    )
    quadruped_shape_prior: str | None = field(
        default=None,
        metadata={"help": "shape prior file for the quadruped model (as scripts/fit.py's)"},
    )
    quadruped_pose_prior: str | None = field(
        default=None,
        metadata={
            "help": "pose prior of the quadruped model (as scripts/fit.py's): unset the shipped "
            "posture prior, a file (e.g. an ear prior from scripts/build_priors.py part-pose, "
            "with the posture prior on the other joints) or 'none' (L2)",
            "parse": str,
        },
    )
    layout: str | None = field(
        default=None,
        metadata={"help": "keypoint layout of the annotations when it cannot be recognised"},
    )
    class_override: str | None = field(
        default=None,
        metadata={"help": "class of every instance (person, dog, horse, cow, cat, ...)"},
    )
    default_family: str = field(
        default="dog", metadata={"help": "family for animals of unknown species"}
    )
    init: str = field(
        default="regressor",
        metadata={
            "help": "initialisation: 'regressor' (the shipped DeMR regressor competes with the yaw "
            "hypotheses and gives the regressor-fit disagreement) or 'keypoints'"
        },
    )
    regressor: str | None = field(
        default=None,
        metadata={
            "help": "regressor checkpoint for --init regressor (scripts/train_regressor.py, full "
            "or --export); unset: the shipped one"
        },
    )
    engine: str = field(
        default="local",
        metadata={"help": "'local' (in-process or --workers processes) or 'ray' (Ray actors)"},
    )
    address: str | None = field(
        default=None,
        metadata={
            "help": "Ray cluster address for --engine ray (unset: RAY_ADDRESS or a new local "
            "instance)"
        },
    )
    workers: int = field(
        default=1,
        metadata={
            "help": "worker processes (local) or Ray actors (ray; 0: one per cluster CPU); "
            "1 with the local engine fits in this process"
        },
    )
    batch_size: int = field(default=16, metadata={"help": "instances fitted together"})
    shard_size: int = field(
        default=256,
        metadata={
            "help": "labels per shard file (a crash loses at most the unwritten ones, which are "
            "refitted on restart)"
        },
    )
    threads: int = field(
        default=0,
        metadata={
            "help": "torch CPU threads of an in-process run (0: torch's default; workers use 1)"
        },
    )
    dtype: str = field(
        default="float32",
        metadata={
            "help": "precision of the fits, float32 or float64 (fit.py --dtype): float64 labels "
            "do not depend on the batch an image fell into (workers, restarts), for ~7% more "
            "CPU time"
        },
    )
    use_masks: bool = field(
        default=True, metadata={"help": "use the annotations' silhouettes (fit term and IoU check)"}
    )
    retry_failed: bool = field(
        default=False, metadata={"help": "on restart, refit instances whose fit failed earlier"}
    )
    report_samples: int = field(
        default=12, metadata={"help": "accepted and rejected overlays each on the contact sheet"}
    )
    report_views: bool = field(
        default=True,
        metadata={
            "help": "beside each contact-sheet overlay, the mesh from the camera, the side and "
            "above with the keypoints' camera rays (fitting/views.py)"
        },
    )
    quality: QualityThresholds = field(default_factory=QualityThresholds)
    fit: FitConfig = field(default_factory=FitConfig)

    def __post_init__(self) -> None:
        if self.engine not in ENGINES:
            raise ValueError(f"engine must be one of {ENGINES}, got {self.engine!r}")
        if self.batch_size < 1 or self.shard_size < 1:
            raise ValueError("batch_size and shard_size must be at least 1")
        if self.workers < 0:
            raise ValueError("workers must be >= 0")
