"""Prior builders: tables, fit-result folders, meshes (registration), errors, CLI."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from bodymodels.config import add_config_arguments, config_from_args, field_docs
from bodymodels.model import BodyModel
from priors.build import (
    ShapeSamples,
    fit_shape_prior,
    read_shape_table,
    samples_from_fit_results,
    samples_from_meshes,
)
from priors.config import FitResultsConfig, RegistrationConfig, ShapeFitConfig
from priors.estimate import InsufficientSamplesError
from priors.io import load_prior_record, load_shape_prior, save_prior
from priors.register import procrustes
from priors.shape import PriorModelMismatchError
from tests.conftest import make_tiny_model

ROOT = Path(__file__).resolve().parents[1]


def _synthetic(counts=(300, 150, 60), s=4, seed=0, sep=3.0):
    """Class Gaussians with known means/covariances and samples from them."""
    rng = np.random.default_rng(seed)
    means = rng.normal(size=(len(counts), s)) * sep
    covs = []
    betas, labels = [], []
    for c, n in enumerate(counts):
        a = rng.normal(size=(s, s)) * 0.5
        cov = a @ a.T + 0.1 * np.eye(s)
        covs.append(cov)
        betas.append(rng.multivariate_normal(means[c], cov, size=n))
        labels += [c] * n
    return np.concatenate(betas), np.array(labels), means, np.stack(covs)


def test_fit_recovers_class_gaussians_and_reports():
    betas, labels, means, covs = _synthetic(counts=(4000, 3000, 2000))
    samples = ShapeSamples(betas, labels, ["cats", "dogs", "horses"], model_name="m")
    rec, report = fit_shape_prior(samples, ShapeFitConfig(n_folds=3), model_name="m", num_betas=4)
    assert rec.class_names == ["cat", "dog", "horse"] and rec.model_name == "m"
    for c in range(3):
        np.testing.assert_allclose(rec.means[c, 0], means[c], atol=0.06)
        assert np.linalg.norm(rec.covs[c, 0] - covs[c]) / np.linalg.norm(covs[c]) < 0.06
    assert [r.n for r in report.classes] == [4000, 3000, 2000]
    for r in report.classes:
        assert r.heldout_gain > 0.5  # separated classes: class prior beats the pooled one
        assert np.isfinite(r.condition) and r.condition >= 1
    assert "cat" in report.table() and "gain" in report.table()
    assert np.all(rec.extras["heldout_ll"] > rec.extras["heldout_ll_pooled"])


def test_few_samples_stay_well_conditioned_and_errors_say_what_helps():
    betas, labels, _, _ = _synthetic(counts=(200, 3), s=10)
    samples = ShapeSamples(betas, labels, ["dog", "hippo"])
    rec, report = fit_shape_prior(samples, ShapeFitConfig(eig_floor=1e-3))
    hippo = report.classes[1]
    assert hippo.n == 3 and hippo.condition < 1e5
    assert np.linalg.eigvalsh(rec.covs[1, 0])[0] >= 1e-3 * (1 - 1e-9)
    with pytest.raises(InsufficientSamplesError, match="'hippo' has 3 .* as few as 2"):
        fit_shape_prior(samples, ShapeFitConfig(shrinkage="none"))
    with pytest.raises(InsufficientSamplesError, match="'hippo' has 3 sample"):
        fit_shape_prior(samples, ShapeFitConfig(min_samples=5))


def test_bad_input_errors():
    betas, labels, _, _ = _synthetic(counts=(20, 20))
    with pytest.raises(ValueError, match="4 shape components but the model has 3"):
        fit_shape_prior(ShapeSamples(betas, labels, ["a", "b"]), num_betas=3)
    with pytest.raises(PriorModelMismatchError, match="'m1', not 'm2'"):
        fit_shape_prior(ShapeSamples(betas, labels, ["a", "b"], model_name="m1"), model_name="m2")
    bad = betas.copy()
    bad[7, 2] = np.nan
    with pytest.raises(ValueError, match=r"NaN or inf, e\.g\. \['7'\]"):
        ShapeSamples(bad, labels, ["a", "b"])
    with pytest.raises(ValueError, match="labels must be in 0..0"):
        ShapeSamples(betas, labels, ["a"])


def test_outlier_trimming_and_mixtures(tmp_path):
    rng = np.random.default_rng(1)
    a = rng.normal(size=(400, 3))
    a[:8] += 30
    two = np.concatenate([rng.normal(size=(300, 3)) - 4, rng.normal(size=(300, 3)) + 4])
    samples = ShapeSamples(np.concatenate([a, two]), np.r_[np.zeros(400), np.ones(600)], ["a", "b"])
    rec, report = fit_shape_prior(samples, ShapeFitConfig(trim_quantile=0.999, n_folds=0))
    assert 385 <= report.classes[0].n_used <= 392  # the 8 planted outliers, maybe 1-2 tail samples
    np.testing.assert_allclose(rec.means[0, 0], a[8:].mean(0), atol=0.03)
    plain, _ = fit_shape_prior(samples, ShapeFitConfig(n_folds=0))
    assert np.abs(plain.means[0, 0] - a[8:].mean(0)).min() > 0.5  # untrimmed mean is pulled away
    rec2, report2 = fit_shape_prior(samples, ShapeFitConfig(n_components=2, n_folds=2))
    assert rec2.means.shape == (2, 2, 3)
    np.testing.assert_allclose(np.sort(rec2.means[1, :, 0]), [-4, 4], atol=0.2)
    save_prior(tmp_path / "gmm.npz", rec2)
    prior = load_shape_prior(tmp_path / "gmm.npz", dtype=torch.float64)
    x = torch.tensor([[4.0, 4.0, 4.0], [0.0, 0.0, 0.0]], dtype=torch.float64)
    e = prior.nll(x, "b")
    assert e[0] < e[1]  # a component mean is more likely than the gap between components
    assert report2.classes[1].heldout_gain > 0


def test_read_tables_npz_and_csv(tmp_path):
    betas, labels, _, _ = _synthetic(counts=(5, 7), s=3)
    np.savez(tmp_path / "t.npz", betas=betas.astype(np.float32), family=labels,
             family_names=np.array(["dog", "horse"]), model_name=np.array("quad"))  # fmt: skip
    s = read_shape_table(tmp_path / "t.npz")
    assert s.class_names == ["dog", "horse"] and s.model_name == "quad"
    np.testing.assert_allclose(s.betas, betas, rtol=1e-6)
    names = np.array(["dogs", "horses"])[labels]
    rows = ["class,beta_0,beta_1,beta_2,other"] + [
        f"{n},{b[0]:.17g},{b[1]:.17g},{b[2]:.17g},x" for n, b in zip(names, betas, strict=True)
    ]
    (tmp_path / "t.csv").write_text("\n".join(rows) + "\n")
    c = read_shape_table(tmp_path / "t.csv")
    assert c.class_names == ["dog", "horse"]
    np.testing.assert_array_equal(c.labels, labels)
    np.testing.assert_allclose(c.betas, betas)
    (tmp_path / "bad.csv").write_text("class,beta_0\ndog,1.0\ndog,oops\n")
    with pytest.raises(ValueError, match="row 3 column 'beta_0'"):
        read_shape_table(tmp_path / "bad.csv")
    (tmp_path / "nan.csv").write_text("class,beta_0\ndog,1.0\ndog,\n")
    with pytest.raises(ValueError, match=r"NaN or inf, e\.g\. \['row3'\]"):
        read_shape_table(tmp_path / "nan.csv")


def _write_fit(folder: Path, sid: str, cls: str, status: str, score: float, betas) -> None:
    (folder / f"{sid}.json").write_text(
        json.dumps({"class": cls, "status": status, "quality": {"score": score, "iou": 0.8}})
    )
    np.savez(folder / f"{sid}.npz", betas=np.asarray(betas, dtype=np.float32)[None])


def test_samples_from_fit_results_skip_failed_and_low_quality(tmp_path):
    rng = np.random.default_rng(2)
    for i in range(6):
        _write_fit(tmp_path, f"dog_{i}", "dog", "ok", 0.9, rng.normal(size=5))
        _write_fit(tmp_path, f"cat_{i}", "cats", "ok", 0.8, rng.normal(size=5) + 2)
    _write_fit(tmp_path, "bad_fit", "dog", "failed", 0.0, np.full(5, 99.0))
    _write_fit(tmp_path, "blurry", "dog", "ok", 0.1, np.full(5, 50.0))
    (tmp_path / "notes.json").write_text("[1, 2]")  # not a fit result: ignored
    samples, summary = samples_from_fit_results(tmp_path, FitResultsConfig(min_quality=0.5))
    assert sorted(samples.class_names) == ["cat", "dog"]
    assert len(summary.used) == 12 and summary.failed == ["bad_fit"]
    assert summary.low_quality == ["blurry"]
    assert samples.betas.max() < 20
    rec, _ = fit_shape_prior(samples, ShapeFitConfig(n_folds=3))
    assert rec.counts.tolist() == [6, 6]
    # fit.py's output folder itself (records under instances/, summary.json beside) reads the same
    run = tmp_path / "run"
    (run / "instances").mkdir(parents=True)
    for f in tmp_path.glob("*.*"):
        (run / "instances" / f.name).write_bytes(f.read_bytes())
    (run / "summary.json").write_text(json.dumps({"status": "ok", "records": []}))
    again, summary2 = samples_from_fit_results(run, FitResultsConfig(min_quality=0.5))
    np.testing.assert_array_equal(again.betas, samples.betas)
    assert summary2.used == summary.used


def test_procrustes_recovers_rigid_motion():
    rng = np.random.default_rng(3)
    src = rng.normal(size=(30, 3))
    q = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    r = q * np.sign(np.linalg.det(q))
    t = rng.normal(size=3)
    r_est, t_est = procrustes(src, src @ r.T + t)
    np.testing.assert_allclose(r_est, r, atol=1e-10)
    np.testing.assert_allclose(t_est, t, atol=1e-10)


def test_build_from_meshes_recovers_generating_betas(tmp_path):
    import trimesh

    data = make_tiny_model(num_joints=4, num_vertices=60, num_betas=3, seed=1)
    data.shapedirs = data.shapedirs * 5  # 5 cm per unit beta: betas well determined
    model = BodyModel(data, dtype=torch.float64)
    rng = np.random.default_rng(4)
    truth = {}
    for cls, centre in (("cat", -1.0), ("horse", 1.5)):
        (tmp_path / cls).mkdir()
        for i in range(4):
            b = centre + 0.3 * rng.normal(size=3)
            pose = rng.normal(size=(4, 3)) * 0.25
            pose[0] = rng.normal(size=3)
            with torch.no_grad():
                v = model(torch.tensor(b)[None], torch.tensor(pose)[None],
                          torch.tensor(rng.normal(size=3))[None]).vertices[0].numpy()  # fmt: skip
            suffix = ".obj" if i % 2 else ".ply"
            trimesh.Trimesh(v, data.faces, process=False).export(tmp_path / cls / f"m{i}{suffix}")
            truth[f"{cls}/m{i}"] = b
    cfg = RegistrationConfig(max_rmse=1e-3)
    samples, summary = samples_from_meshes(tmp_path, model, cfg)
    assert samples.class_names == ["cat", "horse"] and not summary.rejected
    assert max(summary.rmse) < 1e-6  # float precision of the mesh files
    for sid, b in zip(samples.ids, samples.betas, strict=True):
        np.testing.assert_allclose(b, truth[sid], atol=1e-5)
    rec, _ = fit_shape_prior(samples, ShapeFitConfig(n_folds=0), model_name="tiny", num_betas=3)
    true_means = [np.mean([truth[f"{c}/m{i}"] for i in range(4)], 0) for c in ("cat", "horse")]
    np.testing.assert_allclose(rec.means[:, 0], true_means, atol=1e-5)
    (tmp_path / "cat" / "wrong.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    with pytest.raises(ValueError, match="3 vertices, model 'tiny' has 60"):
        samples_from_meshes(tmp_path, model, cfg)


def test_field_docs_feed_the_cli():
    docs = field_docs(ShapeFitConfig)
    assert set(docs) == {f for f in ShapeFitConfig.__dataclass_fields__}
    assert "Ledoit-Wolf" in docs["shrinkage"]
    # the one CLI builder takes docstring help and round-trips the values, Optional included
    ap = argparse.ArgumentParser()
    add_config_arguments(ap, ShapeFitConfig)
    assert "Ledoit-Wolf optimal intensity" in " ".join(ap.format_help().split())
    cfg = config_from_args(
        ShapeFitConfig, ap.parse_args(["--trim-quantile", "0.99", "--no-group-components"])
    )
    assert cfg == ShapeFitConfig(trim_quantile=0.99, group_components=False)
    assert config_from_args(ShapeFitConfig, ap.parse_args([])) == ShapeFitConfig()
    ap2 = argparse.ArgumentParser()
    add_config_arguments(ap2, ShapeFitConfig)
    assert (
        config_from_args(ShapeFitConfig, ap2.parse_args(["--trim-quantile", "none"])).trim_quantile
        is None
    )


def test_cli_table_builds_file_plot_and_report(tmp_path):
    betas, labels, _, _ = _synthetic(counts=(40, 25), s=3)
    np.savez(tmp_path / "t.npz", betas=betas, family=labels, family_names=np.array(["dog", "cow"]))
    out, plot, rep = tmp_path / "p.npz", tmp_path / "p.png", tmp_path / "r.json"
    script = str(ROOT / "scripts" / "build_priors.py")
    cmd = [sys.executable, script, "table", str(tmp_path / "t.npz"),
           "--out", str(out), "--plot", str(plot), "--report-json", str(rep),
           "--eig-floor", "0.01", "--n-folds", "3"]  # fmt: skip
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert "dog" in res.stdout and "LL_pooled" in res.stdout
    rec = load_prior_record(out)
    assert (
        rec.class_names == ["dog", "cow"]
        and json.loads(rec.provenance)["config"]["eig_floor"] == 0.01
    )
    import cv2

    img = cv2.imread(str(plot))
    assert img is not None and img.shape[0] > 100 and (img < 250).any()
    assert json.loads(rep.read_text())["classes"][0]["n"] == 40


def test_group_components_one_gaussian_per_group(tmp_path):
    """A class whose samples carry groups (breeds) gets one component per group, with the
    group's mean and its share as weight; a class with one group stays one Gaussian; the
    groups travel through an .npz table (``archetype`` key) and can be switched off."""
    rng = np.random.default_rng(3)
    s = 3
    g_means = {"beagle": np.array([2.0, 0.0, 0.0]), "pug": np.array([-2.0, 1.0, 0.0])}
    parts, labels, groups = [], [], []
    for g, n in (("beagle", 300), ("pug", 100)):
        parts.append(rng.multivariate_normal(g_means[g], 0.1 * np.eye(s), n))
        labels += [1] * n
        groups += [g] * n
    parts.append(rng.multivariate_normal(np.zeros(s), np.eye(s), 200))
    labels += [0] * 200
    groups += ["cat"] * 200
    path = tmp_path / "samples.npz"
    np.savez(
        path, betas=np.concatenate(parts), family=np.array(labels),
        family_names=np.array(["cat", "dog"]), archetype=np.array(groups),
    )  # fmt: skip
    samples = read_shape_table(path)
    assert samples.groups is not None and set(samples.groups) == {"beagle", "pug", "cat"}
    rec, _ = fit_shape_prior(samples, ShapeFitConfig(n_folds=0))
    save_prior(tmp_path / "p.npz", rec)
    prior = load_shape_prior(tmp_path / "p.npz")
    w = prior.weights.numpy()
    np.testing.assert_allclose(w[0], [1.0, 0.0])  # cat: one group, one Gaussian
    np.testing.assert_allclose(w[1], [0.75, 0.25])  # beagle 300, pug 100 (sorted names)
    m = prior.means.numpy()[1]
    np.testing.assert_allclose(m[0], g_means["beagle"], atol=0.06)
    np.testing.assert_allclose(m[1], g_means["pug"], atol=0.1)
    # the bimodal dog: a beagle-like shape is far likelier than under one broad Gaussian
    one, _ = fit_shape_prior(samples, ShapeFitConfig(n_folds=0, group_components=False))
    assert one.weights.shape[1] == 1
    save_prior(tmp_path / "q.npz", one)
    single = load_shape_prior(tmp_path / "q.npz")
    x = torch.as_tensor(g_means["beagle"][None], dtype=torch.float32)
    assert prior.nll(x, "dog") < single.nll(x, "dog") - 1.0
