"""DeMR priors: class-selective shape priors, pose priors and joint limits — and their builders.

Modules:
- :mod:`priors.shape` — :class:`ClassShapePrior` (per-class Gaussian/mixture over betas; hard,
  by-name and soft class selection; Mahalanobis and NLL energies; marginal truncation);
- :mod:`priors.pose` — :class:`PosePrior` (Gaussian or max-mixture over axis-angle);
- :mod:`priors.flow` — :class:`FlowPosePrior` (a normalizing flow over axis-angle, exact NLL);
  :mod:`priors.flow_train` trains it;
- :mod:`priors.build_mocap` — pose priors (mixture or flow) from retargeted motion capture;
- :mod:`priors.ear_carriage` — a census-weighted erect / drop / semi mixture over the ears'
  directions in the head frame (the quadrupeds' default in the silhouette stages);
- :mod:`priors.joint_limits` — squared-hinge joint-limit penalties (SMAL and SMPL tables);
  :mod:`priors.anatomical_limits` / :mod:`priors.anatomy` — the quadrupeds' default: canine
  goniometry on joint-coordinate angles of the SMAL-35 tree;
- :mod:`priors.closed_form` — the guard of the per-iteration energies' closed-form gradients
  (no second derivative through them);
- :mod:`priors.io` — the ``.npz`` prior format, official SMAL loaders, shipped defaults;
- :mod:`priors.estimate` — Ledoit–Wolf shrinkage, eigenvalue floor, trimming, EM (numpy);
- :mod:`priors.build` / :mod:`priors.register` — shape-prior builders from tables, meshes and
  fit results; :mod:`priors.build_pose` — pose priors from poses and fit results;
- :mod:`priors.report` — plots (OpenCV).

Imports :mod:`bodymodels` only.
"""

from priors.anatomical_limits import AnatomicalJointLimits, anatomical_limits_for_model
from priors.build import (
    BuildReport,
    ShapeSamples,
    fit_shape_prior,
    read_shape_table,
    samples_from_fit_results,
    samples_from_meshes,
)
from priors.build_mocap import fit_mocap_prior
from priors.build_pose import (
    block_diagonal_pose_prior,
    fit_pose_prior,
    pose_prior_from_fit_results,
    poses_from_fit_results,
)
from priors.config import FitResultsConfig, RegistrationConfig, ShapeFitConfig, TableConfig
from priors.estimate import InsufficientSamplesError, ledoit_wolf
from priors.flow import FlowPosePrior
from priors.io import (
    PriorFileError,
    PriorRecord,
    default_shape_prior,
    load_pose_prior,
    load_pose_prior_for_model,
    load_prior_record,
    load_shape_prior,
    load_smal_pose_prior,
    load_smal_pose_prior_for_model,
    load_smal_shape_prior,
    save_prior,
    smplify_gmm_record,
)
from priors.joint_limits import (
    JointLimitPrior,
    joint_limits_for_model,
    smal_joint_limits,
    smpl_joint_limits,
)
from priors.pose import GaussianPosePrior, MixturePosePrior, PosePrior
from priors.shape import (
    ClassShapePrior,
    PriorModelMismatchError,
    canonical_class_name,
    model_fingerprint,
)

__all__ = [
    "BuildReport",
    "ClassShapePrior",
    "FitResultsConfig",
    "FlowPosePrior",
    "GaussianPosePrior",
    "InsufficientSamplesError",
    "AnatomicalJointLimits",
    "JointLimitPrior",
    "MixturePosePrior",
    "PosePrior",
    "PriorFileError",
    "PriorModelMismatchError",
    "PriorRecord",
    "RegistrationConfig",
    "ShapeFitConfig",
    "ShapeSamples",
    "TableConfig",
    "block_diagonal_pose_prior",
    "canonical_class_name",
    "default_shape_prior",
    "fit_mocap_prior",
    "fit_pose_prior",
    "fit_shape_prior",
    "anatomical_limits_for_model",
    "joint_limits_for_model",
    "ledoit_wolf",
    "model_fingerprint",
    "pose_prior_from_fit_results",
    "poses_from_fit_results",
    "load_pose_prior",
    "load_pose_prior_for_model",
    "load_prior_record",
    "load_shape_prior",
    "load_smal_pose_prior",
    "load_smal_pose_prior_for_model",
    "load_smal_shape_prior",
    "read_shape_table",
    "samples_from_fit_results",
    "samples_from_meshes",
    "save_prior",
    "smal_joint_limits",
    "smpl_joint_limits",
    "smplify_gmm_record",
]
