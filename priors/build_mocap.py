"""Pose priors for the SMPL tree from retargeted motion capture: a Gaussian mixture or a flow.

Input: a retargeted dataset ``.npz`` (``scripts/build_priors.py human-mocap``, or any file with
these fields): ``poses`` (T,J,3) local axis-angle rotations (radians) in the model's joint
frames, ``clip`` (T,) int clip of each frame and ``split`` (T,) str ``train``/``heldout`` (by
clip); optional ``model_name`` () str (the model the poses were retargeted to) and
``joint_names`` (J,). Only ``train`` frames build a prior; the ``heldout`` clips are for
measuring it (:func:`heldout_scores`).

Both are fitted to the training clips but a validation share of them
(``MocapPriorConfig.val_clips``, seeded), which no prior sees: it picks the flow's best state
and is where the fitter's prior weight may be tuned (``bench/bench_human_pose_prior.py``).

- ``kind="gmm"``: SMPLify's prior (Bogo et al. 2016): ``n_components`` (8) full-covariance
  Gaussians over the covered joints' axis-angle, fitted by EM (:func:`priors.estimate.fit_gmm`),
  used with the max-mixture energy;
- ``kind="flow"``: a RealNVP flow (:mod:`priors.flow`).

By default (``MocapPriorConfig.joints = "moving"``) the prior covers the non-root joints whose
retargeted rotations vary: on CMU's markers the retargeting leaves the feet (10, 11), the head
(15) and the hands (22, 23) at rest — no motion-capture point turns them — and a prior over
them would be a spike at zero that locks them (a turned head, pointed toes); those keep the
fitter's L2 prior. Values are in DeMR's body frame (the built-in human's and official SMPL's
joint frames), tagged ``extra_joint_frames = body`` so a model with other joint frames gets
the prior rotated into its own (:func:`priors.io.load_pose_prior_for_model`). Credit for the
CMU data: ``priors/data/NOTICE-mocap.md``.
"""

from __future__ import annotations

import json
import logging
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from bodymodels.rotations import canonical_axis_angle
from bodymodels.skeletons import SMPL_JOINT_NAMES
from priors.build_pose import resolve_joints
from priors.config import FlowTrainConfig, MocapPriorConfig
from priors.estimate import fit_gmm, floor_eigenvalues, gmm_logpdf
from priors.exemplars import mirror_poses
from priors.flow import FLOW_DENSITY
from priors.flow_train import train_flow
from priors.io import BODY_FRAME, JOINT_FRAMES_KEY, PriorRecord
from priors.joint_limits import SMPL_LIMITS

__all__ = [
    "MOCAP_LICENCE",
    "MocapPoses",
    "body_joints",
    "fit_mocap_prior",
    "heldout_scores",
    "random_limit_poses",
    "read_mocap_dataset",
    "training_rows",
]

log = logging.getLogger(__name__)

#: Licence note recorded in priors built from CMU data (wording: ../shared/mocap/README.md).
MOCAP_LICENCE = (
    "CMU Graphics Lab Motion Capture Database (mocap.cs.cmu.edu): free for research and "
    "commercial use; the database was created with funding from NSF EIA-0196217 (see "
    "priors/data/NOTICE-mocap.md)"
)
#: A joint whose training rotations vary less than this (rad, largest component std) is
#: constant: the retargeting did not move it (no motion-capture point determines it).
CONSTANT_STD = 1e-6
KINDS = ("gmm", "flow")


@dataclass
class MocapPoses:
    """A retargeted dataset: ``poses`` (T,J,3) canonical axis-angle (angles <= π), ``clip``
    (T,) int, ``split`` (T,) str, ``model_name`` and ``joint_names`` (J,)."""

    poses: np.ndarray
    clip: np.ndarray
    split: np.ndarray
    model_name: str
    joint_names: list[str]
    path: str

    def frames(self, split: str) -> np.ndarray:
        """Indices of the frames of one split (``train`` / ``heldout``)."""
        return np.nonzero(self.split == split)[0]


def read_mocap_dataset(path: str | Path) -> MocapPoses:
    """Read a retargeted dataset ``.npz`` (fields in the module docstring); bad files raise
    ``ValueError`` naming the file and the field."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"mocap dataset {path} does not exist")
    try:
        z = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise ValueError(f"{path}: not a readable .npz: {exc}") from exc
    with z:
        for key in ("poses", "clip", "split"):
            if key not in z.files:
                raise ValueError(f"{path}: missing field {key!r} (needs poses, clip, split)")
        poses = np.asarray(z["poses"], np.float64)
        clip = np.asarray(z["clip"]).astype(np.int64)
        split = np.asarray(z["split"]).astype(str)
        model_name = str(z["model_name"]) if "model_name" in z.files else ""
        names = [str(n) for n in z["joint_names"]] if "joint_names" in z.files else []
    if poses.ndim != 3 or poses.shape[2] != 3:
        raise ValueError(f"{path}: poses must be (T,J,3) axis-angle, got {poses.shape}")
    t = len(poses)
    if clip.shape != (t,) or split.shape != (t,):
        raise ValueError(f"{path}: clip {clip.shape} / split {split.shape} must be ({t},)")
    bad = np.nonzero(~np.isfinite(poses).all(axis=(1, 2)))[0]
    if len(bad):
        raise ValueError(f"{path}: poses of {len(bad)} frames are not finite (first: {bad[:5]})")
    unknown = sorted(set(split.tolist()) - {"train", "heldout"})
    if unknown:
        raise ValueError(f"{path}: split values {unknown}; expected 'train' / 'heldout'")
    for c in np.unique(clip):
        if len(set(split[clip == c].tolist())) > 1:
            raise ValueError(f"{path}: clip {c} has frames in both splits (split by clip)")
    if not names:
        names = list(SMPL_JOINT_NAMES) if poses.shape[1] == 24 else []
    if names and len(names) != poses.shape[1]:
        raise ValueError(f"{path}: {len(names)} joint names for {poses.shape[1]} joints")
    canon = canonical_axis_angle(torch.from_numpy(poses)).numpy()
    return MocapPoses(canon, clip, split, model_name, names, str(path))


def body_joints(spec: str, joint_names: list[str], poses: np.ndarray | None = None) -> list[int]:
    """Joint indices of ``MocapPriorConfig.joints``.

    ``moving``: every non-root joint whose rotation varies over ``poses`` (N,J,3) (std above
    :data:`CONSTANT_STD`); ``body``: the SMPL tree's 1..21; ``all``: 1..J-1; else names or
    indices. The root is refused (it is the camera's, not the body's).
    """
    if spec == "moving":
        if poses is None:
            raise ValueError("'moving' joints need the poses")
        std = poses.std(0).max(-1)
        idx = [j for j in range(1, poses.shape[1]) if std[j] > CONSTANT_STD]
        if not idx:
            raise ValueError("no joint rotation varies over the training poses")
        return idx
    if spec == "body":
        if len(joint_names) != 24:
            raise ValueError("'body' joints are the SMPL tree's 1..21; give names for this model")
        return list(range(1, 22))
    if spec == "all":
        return list(range(1, len(joint_names)))
    idx = resolve_joints([s for s in spec.split(",") if s.strip()], joint_names)
    if 0 in idx:
        raise ValueError("the root (joint 0) is the global orientation; leave it out")
    return idx


def training_rows(
    clip: np.ndarray, split: np.ndarray, cfg: MocapPriorConfig
) -> tuple[np.ndarray, np.ndarray]:
    """(fit rows, validation rows) of the ``train`` frames of a dataset with (T,) ``clip`` and
    ``split``: a ``val_clips`` share of the training clips (seeded; at least one, and one
    left to fit, when there are two or more) is held back; ``max_frames`` thins the fit rows
    evenly."""
    train = np.nonzero(np.asarray(split) == "train")[0]
    if len(train) == 0:
        raise ValueError("no 'train' frames in the dataset")
    clips = np.unique(clip[train])
    n_val = 0
    if cfg.val_clips > 0 and len(clips) >= 2:
        n_val = min(max(int(round(cfg.val_clips * len(clips))), 1), len(clips) - 1)
    val_clips = np.random.default_rng(cfg.seed).choice(clips, n_val, replace=False)
    is_val = np.isin(clip[train], val_clips)
    fit_rows, val_rows = train[~is_val], train[is_val]
    if cfg.max_frames and len(fit_rows) > cfg.max_frames:
        fit_rows = fit_rows[np.linspace(0, len(fit_rows) - 1, cfg.max_frames).astype(int)]
    return fit_rows, val_rows


def fit_mocap_prior(
    dataset_path: str | Path,
    kind: str = "gmm",
    config: MocapPriorConfig | None = None,
    flow_config: FlowTrainConfig | None = None,
) -> tuple[PriorRecord, dict]:
    """A pose prior from the ``train`` split of a retargeted dataset.

    Args:
        dataset_path: the dataset ``.npz`` (module docstring).
        kind: ``"gmm"`` (mixture, EM) or ``"flow"``.
        config: joints, mixture settings, validation clips.
        flow_config: the flow's architecture and training.

    Returns:
        The prior record (``model_name`` empty: any SMPL-tree model, in DeMR's body frame) and
        a report (frames used, mean training/validation NLL in nats per pose, timings).
    """
    if kind not in KINDS:
        raise ValueError(f"unknown prior kind {kind!r}; choose one of {KINDS}")
    cfg = config or MocapPriorConfig()
    fcfg = flow_config or FlowTrainConfig()
    ds = read_mocap_dataset(dataset_path)
    fit_rows, val_rows = training_rows(ds.clip, ds.split, cfg)
    joints = body_joints(cfg.joints, ds.joint_names, ds.poses[fit_rows])

    def variables(rows: np.ndarray) -> np.ndarray:
        poses = ds.poses[rows]
        if cfg.mirror:
            poses = np.concatenate([poses, mirror_poses(poses, tuple(ds.joint_names))])
        return poses[:, joints].reshape(len(poses), -1)

    names = ds.joint_names
    report: dict = {"kind": kind, "joints": [names[j] for j in joints],
                    "train_clips": int(len(np.unique(ds.clip[ds.frames("train")])))}  # fmt: skip
    if kind == "gmm":
        x, x_val = variables(fit_rows), variables(val_rows)
        gmm = fit_gmm(x, cfg.n_components, cfg.eig_floor, cfg.gmm_max_iter, seed=cfg.seed,
                      name=f"{ds.path} train poses")  # fmt: skip
        means, covs, weights = gmm.means[None], gmm.covs[None], gmm.weights[None]
        flow, density = {}, "gaussian_mixture"
        val_ll = (gmm_logpdf(x_val, gmm.weights, gmm.means, gmm.covs).mean()
                  if len(x_val) else float("nan"))  # fmt: skip
        report |= {"frames": len(x), "val_frames": len(x_val),
                   "train_ll": gmm.log_likelihood, "val_ll": float(val_ll), "em_iter": gmm.n_iter,
                   "converged": gmm.converged}  # fmt: skip
        built = {"n_components": cfg.n_components, "eig_floor": cfg.eig_floor}
    else:
        if len(val_rows) == 0:
            raise ValueError(f"{ds.path}: the flow needs validation clips (val_clips > 0 and "
                             "at least 2 training clips)")  # fmt: skip
        x, x_val = variables(fit_rows), variables(val_rows)
        flow, rep = train_flow(x, x_val, fcfg)
        cov, _ = floor_eigenvalues(np.cov(x.T, bias=True), cfg.eig_floor)
        means, covs, weights = x.mean(0)[None, None], cov[None, None], np.ones((1, 1))
        density = FLOW_DENSITY
        report |= {"frames": len(x), "val_frames": len(x_val), **asdict(rep)}
        built = {"flow": asdict(fcfg)}
    provenance = json.dumps({
        "builder": "priors.build_mocap.fit_mocap_prior", "kind": kind,
        "dataset": Path(ds.path).name, "retargeted_to": ds.model_name,
        "frames": report["frames"], "config": asdict(cfg), **built,
    })  # fmt: skip
    rec = PriorRecord(
        "pose", means, covs, weights, ["all"],
        [f"{names[j]}_{a}" for j in joints for a in "xyz"], model_name="", model_kind="smpl",
        counts=np.array([report["frames"]]), joints=np.array(joints), joint_names=list(names),
        provenance=provenance, licence=MOCAP_LICENCE,
        extras={JOINT_FRAMES_KEY: np.array(BODY_FRAME)}, density=density, flow=flow,
    )  # fmt: skip
    return rec, report


def random_limit_poses(n: int, joint_names: list[str], seed: int = 0) -> np.ndarray:
    """(n,J,3) poses with every limited component uniform within the SMPL joint-limit table
    (:data:`priors.joint_limits.SMPL_LIMITS`; 0 for joints without limits): plausible-looking
    per joint, but with no coordination between joints — the "random poses" of the tests."""
    rng = np.random.default_rng(seed)
    out = np.zeros((n, len(joint_names), 3))
    for j, name in enumerate(joint_names):
        if name in SMPL_LIMITS:
            rngs = np.asarray(SMPL_LIMITS[name])
            out[:, j] = rng.uniform(rngs[:, 0], rngs[:, 1], size=(n, 3))
    return out


def heldout_scores(prior, poses: np.ndarray) -> np.ndarray:
    """(N,) energy in nats of (N,J,3) poses under a pose prior: ``prior(pose, "nll")``, the
    max-mixture NLL for a mixture, the exact NLL for a flow."""
    with torch.no_grad():
        x = torch.as_tensor(np.asarray(poses), dtype=prior.dtype)
        return np.concatenate(
            [prior(x[i : i + 4096], energy="nll").double().numpy() for i in range(0, len(x), 4096)]
        )
