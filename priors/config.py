"""Typed configs of the prior builders. Each field's docstring (the string literal under it) is
its ``--help``: ``bodymodels.config.add_config_arguments`` builds the command-line options.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = [
    "ShapeFitConfig",
    "TableConfig",
    "FitResultsConfig",
    "RegistrationConfig",
    "FlowTrainConfig",
    "MocapPriorConfig",
]


@dataclass
class ShapeFitConfig:
    """How per-class shape Gaussians (or mixtures) are estimated from samples."""

    shrinkage: str = "ledoit_wolf"
    """Covariance estimator: 'ledoit_wolf' (shrink towards an isotropic matrix by the
    Ledoit-Wolf optimal intensity), 'fixed' (intensity --fixed-shrinkage) or 'none' (sample
    covariance; needs more samples than shape components)."""

    fixed_shrinkage: float = 0.1
    """Shrinkage intensity in [0,1] when --shrinkage fixed."""

    eig_floor: float = 1e-3
    """Smallest allowed covariance eigenvalue (beta units squared), so classes with few samples
    stay well-conditioned; betas are ~N(0,1) over a model's population."""

    min_samples: int = 2
    """Refuse classes with fewer samples than this (the estimator may need more: 'none'
    shrinkage needs S+1)."""

    trim_quantile: float | None = None
    """Outlier rejection: iteratively drop samples whose squared Mahalanobis distance exceeds
    this chi-square quantile (e.g. 0.999); unset disables."""

    trim_max_fraction: float = 0.2
    """Never drop more than this fraction of a class as outliers."""

    n_components: int = 1
    """Gaussian components per class (>1 fits a mixture by EM; energy = max-mixture NLL)."""

    group_components: bool = True
    """When the samples carry sub-class groups (the built-in quadruped's breed archetypes),
    one Gaussian per group of a class, weighted by its share (instead of --n-components
    fitted by EM); classes with a single group stay one Gaussian."""

    gmm_max_iter: int = 200
    """EM iterations at most (mixtures)."""

    n_folds: int = 5
    """Folds for the held-out log-likelihood report (0 disables it)."""

    seed: int = 0
    """Seed of fold splits and mixture initialisation."""


@dataclass
class TableConfig:
    """How a table of shape parameters is read."""

    class_column: str = "class"
    """CSV column holding each row's class name (or integer label)."""

    beta_prefix: str = "beta"
    """CSV columns whose names start with this are the shape parameters, in column order."""


@dataclass
class FitResultsConfig:
    """Which fit results (``scripts/fit.py`` output: ``<id>.json`` + ``<id>.npz``) are used."""

    min_quality: float | None = None
    """Skip fits whose quality.score is below this; unset keeps every successful fit."""

    recursive: bool = False
    """Search sub-folders for <id>.json files too."""


@dataclass
class RegistrationConfig:
    """Least-squares registration of the body model to meshes in its topology."""

    rigid_steps: int = 20
    """L-BFGS iterations on global rotation and translation (after the Procrustes init)."""

    shape_steps: int = 40
    """L-BFGS iterations on betas + global rotation + translation."""

    full_steps: int = 50
    """L-BFGS iterations on betas, all joint rotations and translation."""

    lm_steps: int = 30
    """Levenberg-Marquardt iterations per mesh after L-BFGS (0: L-BFGS only)."""

    pose_reg: float = 0.0
    """Weight of an L2 penalty on non-root joint rotations (m^2 per rad^2; it biases the fit,
    so keep it tiny, e.g. 1e-9, and only for meshes that leave joints unconstrained)."""

    max_rmse: float = 0.005
    """Registrations with a vertex RMSE above this (metres) are reported and not used."""

    batch_size: int = 32
    """Meshes registered together in one batched optimisation."""

    float64: bool = True
    """Register in float64 (more accurate; float32 is faster)."""


@dataclass
class FlowTrainConfig:
    """How a normalizing-flow pose prior (:mod:`priors.flow`) is trained from pose samples."""

    layers: int = 4
    """Affine coupling layers (consecutive layers transform complementary halves)."""

    hidden: int = 64
    """Hidden units of each coupling layer's network."""

    hidden_layers: int = 0
    """Extra hidden (hidden x hidden) layers in each coupling network (0: one hidden layer)."""

    scale_cap: float = 2.0
    """Bound c of every log-scale, s = c tanh(s_raw / c)."""

    steps: int = 600
    """Adam steps (mini-batches)."""

    batch_size: int = 512
    """Poses per mini-batch."""

    lr: float = 2e-3
    """Adam learning rate at the start (cosine decay to 0 over --steps)."""

    weight_decay: float = 1e-4
    """L2 penalty on the coupling networks' weights (per weight, added to the mean NLL)."""

    noise: float = 0.05
    """Std (rad) of Gaussian noise added to the training poses each step. Consecutive mocap
    frames are near-duplicates of few clips: with 0.01-0.02 the flow learns the training clips
    and loses to its own starting Gaussian on clips it has not seen; 0.05 keeps it smooth
    (validation clips' NLL improving to the last step), which fits unseen poses best."""

    eig_floor: float = 1e-4
    """Smallest eigenvalue (rad^2) of the covariance the flow starts from (its whitening)."""

    eval_every: int = 50
    """Steps between evaluations on the validation poses (the best state is kept)."""

    seed: int = 0
    """Seed of the masks, weights, batches and noise."""


@dataclass
class MocapPriorConfig:
    """Which poses of a retargeted motion-capture dataset a pose prior is built from."""

    joints: str = "moving"
    """Joints covered: 'moving' (every non-root joint whose training rotations vary: joints
    the retargeting left at rest, e.g. feet, head and hands on CMU markers, keep the L2
    prior), 'body' (1..21 of the SMPL tree), 'all' (1..J-1) or comma-separated names/indices."""

    n_components: int = 8
    """Gaussian components of the mixture prior (SMPLify: 8)."""

    eig_floor: float = 1e-4
    """Smallest covariance eigenvalue of every mixture component (rad^2; 0.01 rad std)."""

    gmm_max_iter: int = 200
    """EM iterations at most."""

    max_frames: int = 0
    """Use at most this many training frames, evenly spaced (0: all)."""

    val_clips: float = 0.1
    """Fraction of the training clips held back from both priors (chosen by seed): the flow's
    validation set, and where the fitter's prior weight may be tuned."""

    seed: int = 0
    """Seed of the EM initialisation and of the validation clips."""

    mirror: bool = False
    """Also fit (and validate on) the left-right mirror images of the frames
    (:func:`priors.exemplars.mirror_poses`): a turn to the left, a left-footed kick or a
    left-handed throw is as likely as the right-handed one a clip recorded."""
