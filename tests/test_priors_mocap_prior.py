"""Pose priors built from retargeted motion capture; the shipped human default."""

from __future__ import annotations

import dataclasses
import importlib.util
from pathlib import Path

import numpy as np
import pytest
import torch

from bodymodels.skeletons import SMPL_JOINT_NAMES
from priors.build_mocap import (
    body_joints,
    fit_mocap_prior,
    heldout_scores,
    random_limit_poses,
    read_mocap_dataset,
    training_rows,
)
from priors.config import FlowTrainConfig, MocapPriorConfig
from priors.io import DEFAULT_HUMAN_POSE_PRIOR_FILE, load_pose_prior, save_prior
from priors.joint_limits import SMPL_LIMITS
from tests.conftest import shared_path

ROOT = Path(__file__).resolve().parents[1]
STILL = (10, 11, 15, 22, 23)  # left at rest, as the retargeting leaves them on CMU markers


def _dataset(path: Path, clips: int = 12, frames: int = 60, seed: int = 0) -> Path:
    """Clips of coordinated motion: every limited component of each joint a smooth function
    of a 3-D latent trajectory, inside the joint limits; 1 clip in 4 held out."""
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(24, 3, 3)) * 0.8
    poses, clip, split = [], [], []
    for c in range(clips):
        t = np.linspace(0, 2 * np.pi, frames)[:, None]
        z = np.sin(t * rng.uniform(0.5, 2, 3) + rng.uniform(0, 6, 3))
        p = np.zeros((frames, 24, 3))
        for j, name in enumerate(SMPL_JOINT_NAMES):
            if name in SMPL_LIMITS and j not in STILL:
                r = np.asarray(SMPL_LIMITS[name])
                mid, half = r.mean(1), (r[:, 1] - r[:, 0]) / 2
                p[:, j] = 0.3 * mid + 0.4 * half * np.tanh(z @ a[j].T)
        poses.append(p + rng.normal(size=p.shape) * 0.005 * (np.abs(p) > 0))
        clip += [c] * frames
        split += ["heldout" if c % 4 == 0 else "train"] * frames
    np.savez(path, poses=np.concatenate(poses).astype(np.float32), clip=np.array(clip),
             split=np.array(split), model_name=np.array("demr_human_v1"))  # fmt: skip
    return path


def test_dataset_reading_and_clip_split(tmp_path):
    ds = read_mocap_dataset(_dataset(tmp_path / "d.npz"))
    fit, val = training_rows(ds.clip, ds.split, MocapPriorConfig(val_clips=0.2))
    assert len(val) and not set(ds.clip[fit]) & set(ds.clip[val])
    assert set(ds.split[fit]) == set(ds.split[val]) == {"train"}
    assert body_joints("moving", ds.joint_names, ds.poses[fit]) == [
        j for j in range(1, 24) if j not in STILL
    ]
    bad = dict(np.load(tmp_path / "d.npz"))
    bad["split"] = bad["split"].copy()
    bad["split"][0] = "train" if bad["split"][0] == "heldout" else "heldout"
    np.savez(tmp_path / "bad.npz", **bad)
    with pytest.raises(ValueError, match="both splits"):
        read_mocap_dataset(tmp_path / "bad.npz")
    del bad["clip"]
    np.savez(tmp_path / "bad2.npz", **bad)
    with pytest.raises(ValueError, match="missing field 'clip'"):
        read_mocap_dataset(tmp_path / "bad2.npz")


@pytest.mark.parametrize("kind", ["gmm", "flow"])
def test_heldout_clips_score_better_than_random_poses(tmp_path, kind):
    path = _dataset(tmp_path / "d.npz")
    flow = FlowTrainConfig(layers=2, hidden=16, steps=40, batch_size=128, eval_every=20)
    rec, report = fit_mocap_prior(path, kind, MocapPriorConfig(n_components=2), flow)
    save_prior(tmp_path / "p.npz", rec)
    prior = load_pose_prior(tmp_path / "p.npz")
    assert prior.joints == [j for j in range(1, 24) if j not in STILL]
    assert rec.model_kind == "smpl" and rec.model_name == "" and "CMU" in rec.licence
    ds = read_mocap_dataset(path)
    held = heldout_scores(prior, ds.poses[ds.frames("heldout")])
    rnd = heldout_scores(prior, random_limit_poses(len(held), ds.joint_names, seed=3))
    assert np.median(held) < np.min(rnd)
    assert report["frames"] == len(training_rows(ds.clip, ds.split, MocapPriorConfig())[0])


def test_mirror_option_fits_a_left_right_symmetric_prior(tmp_path):
    from priors.exemplars import mirror_poses

    path = _dataset(tmp_path / "d.npz")
    ds = read_mocap_dataset(path)
    names = tuple(ds.joint_names)
    pose = ds.poses[ds.frames("heldout")][:20].astype(np.float64)
    scores = {}
    for mirror in (False, True):
        cfg = MocapPriorConfig(n_components=1, mirror=mirror)
        rec, report = fit_mocap_prior(path, "gmm", cfg)
        assert report["frames"] == len(training_rows(ds.clip, ds.split, cfg)[0]) * (1 + mirror)
        save_prior(tmp_path / f"p{mirror}.npz", rec)
        prior = load_pose_prior(tmp_path / f"p{mirror}.npz")
        scores[mirror] = (
            heldout_scores(prior, pose),
            heldout_scores(prior, mirror_poses(pose, names)),
        )
    # one Gaussian over the frames and their mirror images: a pose and its mirror image score
    # the same; without them the recorded motion's handedness shows
    np.testing.assert_allclose(scores[True][0], scores[True][1], rtol=1e-4, atol=1e-3)
    assert np.abs(scores[False][0] - scores[False][1]).max() > 1.0


def test_cli_builds_a_loadable_prior(tmp_path):
    path = _dataset(tmp_path / "d.npz", clips=8)
    out = tmp_path / "prior.npz"
    spec = importlib.util.spec_from_file_location(
        "build_priors_cli", ROOT / "scripts" / "build_priors.py"
    )
    cli = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(cli)
    argv = ["human-pose-prior", str(path), "--prior", "gmm", "--n-components", "2", "--out",
            str(out)]  # fmt: skip
    assert cli.main(argv) == 0
    assert load_pose_prior(out).num_components == 2
    assert cli.main(["human-pose-prior", str(tmp_path / "missing.npz"), "--out", str(out)]) == 2


def test_human_default_pose_prior_and_switching_it_off(tmp_path):
    from bodymodels import BodyModel, load_model
    from fitting.defaults import model_priors

    human = BodyModel(load_model("builtin_human"))
    if not DEFAULT_HUMAN_POSE_PRIOR_FILE.is_file():
        pytest.fail(f"the shipped human pose prior {DEFAULT_HUMAN_POSE_PRIOR_FILE} is missing")
    _, _, default = model_priors(human)
    ref = load_pose_prior(DEFAULT_HUMAN_POSE_PRIOR_FILE)
    assert default is not None and default.joints == ref.joints
    pose = torch.randn(3, 24, 3) * 0.2
    torch.testing.assert_close(default(pose), ref(pose))  # built-in human: body frame
    assert model_priors(human, None, "none")[2] is None
    assert model_priors(human, None, "None")[2] is None
    rec, _ = fit_mocap_prior(_dataset(tmp_path / "d.npz", clips=8), "gmm",
                             MocapPriorConfig(n_components=2))  # fmt: skip
    save_prior(tmp_path / "mine.npz", rec)
    assert model_priors(human, None, tmp_path / "mine.npz")[2].num_components == 2
    quad = BodyModel(load_model("builtin_quadruped"))  # its default is the posture mixture
    assert model_priors(quad)[2].model_kind == "smal"


def test_fit_cli_option_keeps_none_as_a_word():
    import argparse

    from bodymodels.config import add_config_arguments, config_from_args
    from fitting.run import RunConfig

    ap = argparse.ArgumentParser()
    add_config_arguments(ap, RunConfig)
    assert config_from_args(RunConfig, ap.parse_args([])).human_pose_prior is None
    cfg = config_from_args(RunConfig, ap.parse_args(["--human-pose-prior", "none"]))
    assert cfg.human_pose_prior == "none"


def test_shipped_prior_prefers_heldout_mocap_to_random_poses():
    """Frames of held-out CMU clips of ../shared (every 5th clip, the build's split),
    retargeted onto the built-in human, score better under the shipped prior than random
    poses within the joint limits."""
    src = shared_path("mocap", "cmu_positions_train.npz")
    mocap = pytest.importorskip(
        "priors.mocap", reason="needs the motion-capture readers", exc_type=ImportError
    )
    from bodymodels import BodyModel, load_model

    clips = mocap.load_sources([str(src)])
    split = mocap.split_clips([c.name for c in clips], [c.source for c in clips],
                              [c.kind for c in clips], 5)  # fmt: skip
    held = [
        dataclasses.replace(c, positions=c.positions[::40], frames=c.frames[::40])
        for c, s in zip(clips, split, strict=True)
        if s == "heldout"
    ][:3]
    model = BodyModel(load_model("builtin_human"))
    ds = mocap.retarget_clips(held, model, mocap.RetargetConfig(), every=0)
    prior = load_pose_prior(DEFAULT_HUMAN_POSE_PRIOR_FILE)
    a = heldout_scores(prior, ds["poses"])
    b = heldout_scores(prior, random_limit_poses(len(a), list(model.joint_names), seed=4))
    assert np.median(a) < np.median(b)
    assert np.mean(a[:, None] < b[None]) > 0.95


def test_official_smpl_file_gets_the_default_prior_in_its_joint_frames(tmp_path):
    """An official-format SMPL file (the built-in human written in SMPL's layout) gets the
    shipped prior; SMPL's joint frames are the body frame, so its energies are the file's."""
    from bodymodels import BodyModel, load_model
    from fitting.defaults import model_priors
    from tests.official_like import write_official_like

    smpl = BodyModel(load_model(str(write_official_like("smpl", tmp_path / "SMPL.pkl").path)))
    assert smpl.name != "demr_human_v1" and smpl.kind == "smpl"
    prior = model_priors(smpl)[2]
    assert prior is not None
    pose = torch.randn(4, 24, 3) * 0.3
    torch.testing.assert_close(prior(pose), load_pose_prior(DEFAULT_HUMAN_POSE_PRIOR_FILE)(pose))
