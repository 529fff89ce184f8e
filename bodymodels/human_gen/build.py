"""The whole build of ``bodymodels/data/demr_human.npz`` from Anny (see the package
docstring), its held-out metrics, the check of a built file against Anny's own forward pass,
and the byte-reproducible writer."""

from __future__ import annotations

import io
import json
import time
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bodymodels.atomic import atomic_write
from bodymodels.data import BodyModelData
from bodymodels.human_gen.anny_source import (
    ANNY_TO_BODY,
    bone_groups,
    load_anny,
    sample_phenotypes,
    sample_population,
)
from bodymodels.human_gen.decimate import build_resampling
from bodymodels.human_gen.regress import (
    JOINT_HOPS,
    JOINT_RADIUS,
    KEYPOINT_NOTES,
    KEYPOINT_RADIUS,
    MAX_JOINT_ERROR,
    MAX_KEYPOINT_ERROR,
    RIDGE,
    base_name,
    fit_point_regressors,
    keypoint_layouts,
    tree_neighbourhood,
)
from bodymodels.human_gen.rig import fk, make_rig, tposed_bodies
from bodymodels.human_gen.shape_space import Population, ShapeSpace, linearise, pca
from bodymodels.regressors import sparsify_keypoint_regressors
from bodymodels.skeletons import SMPL_JOINT_NAMES, SMPL_PARENTS

__all__ = [
    "LICENCE",
    "MODEL_NAME",
    "BuildConfig",
    "build",
    "evaluate_file",
    "height",
    "write_npz",
]

MODEL_NAME = "demr_human_v1"
LICENCE = (
    "Apache-2.0. Derived from Anny (c) 2025 NAVER Corp. (Apache-2.0) and its MakeHuman/MPFB2 "
    "assets (CC0-1.0); see bodymodels/data/LICENSE-anny.txt and NOTICE-human.md."
)
SPARSE_KP_VERTICES = 32  # vertices kept per keypoint (bodymodels.regressors)


def _err_stats(pred: np.ndarray, true: np.ndarray) -> dict[str, float]:
    e = np.linalg.norm(pred - true, axis=-1)
    return {"mean_mm": round(float(1e3 * e.mean()), 3), "max_mm": round(float(1e3 * e.max()), 2)}


def height(verts: np.ndarray) -> np.ndarray:
    """(…,V,3) -> (…,) standing height (y extent), metres."""
    return verts[..., 1].max(-1) - verts[..., 1].min(-1)


def linear_metrics(
    pop: Population,
    shape: ShapeSpace,
    jreg: np.ndarray,
    kreg: np.ndarray,
    coef: np.ndarray,
    age: np.ndarray,
) -> dict:
    """Held-out accuracy of the shape space and the regressors (exact affine bodies)."""
    verts, joints = pop.bodies(coef)
    kps = pop.keypoints(coef)
    betas = shape.project(verts)
    recon = shape.v_template + np.einsum("vas,bs->bva", shape.shapedirs, betas)
    ev = np.linalg.norm(recon - verts, axis=-1)
    adult = age >= 18
    return {
        "heldout_bodies": int(len(coef)),
        "pca_vertex_error": {"mean_mm": round(float(1e3 * ev.mean()), 3),
                             "p99_mm": round(float(1e3 * np.percentile(ev, 99)), 2),
                             "max_mm": round(float(1e3 * ev.max()), 2)},
        "joint_regressor_error": _err_stats(np.einsum("jv,bva->bja", jreg, verts), joints),
        "model_joint_error": _err_stats(np.einsum("jv,bva->bja", jreg, recon), joints),
        "coco_regressor_error": _err_stats(np.einsum("kv,bva->bka", kreg, verts), kps),
        "betas_std_first4": [round(float(x), 3) for x in betas.std(0)[:4]],
        "height_m": {"mean_body": round(float(height(shape.v_template)), 3),
                     "adults_min": round(float(height(verts[adult]).min()), 3),
                     "adults_max": round(float(height(verts[adult]).max()), 3),
                     "all_min": round(float(height(verts).min()), 3)},
    }  # fmt: skip


def regressor_conditioning(reg: np.ndarray, template: np.ndarray, points: np.ndarray) -> dict:
    dist = np.linalg.norm(template[None] - points[:, None], axis=-1)
    return {"max_l1": round(float(np.abs(reg).sum(1).max()), 2),
            "max_l2": round(float(np.linalg.norm(reg, axis=1).max()), 3),
            "max_support_radius_m": round(float(dist[reg != 0].max()), 3)}  # fmt: skip


# ------------------------------------------------------------------------------ writing
def write_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """A byte-reproducible ``.npz`` (numpy ``.npy`` members, fixed zip timestamps), written
    atomically (:func:`bodymodels.atomic.atomic_write`)."""

    def writer(tmp: Path) -> None:
        with open(tmp, "wb") as fh, zipfile.ZipFile(fh, "w", zipfile.ZIP_DEFLATED) as zf:
            for key in sorted(arrays):
                buf = io.BytesIO()
                np.lib.format.write_array(buf, np.asarray(arrays[key]), allow_pickle=False)
                info = zipfile.ZipInfo(f"{key}.npy", date_time=(1980, 1, 1, 0, 0, 0))
                info.compress_type = zipfile.ZIP_DEFLATED
                info.external_attr = 0o644 << 16
                zf.writestr(info, buf.getvalue(), compresslevel=9)

    atomic_write(path, writer, suffix=".npz")


def _strs(items) -> np.ndarray:
    return np.array([str(x) for x in items], dtype=str)


# ------------------------------------------------------------------------------ build
@dataclass
class BuildConfig:
    """Options of one build (all part of the provenance)."""

    seed: int = 0
    """Population seed: training bodies use it, validation ``seed + 1``, test ``seed + 2``."""
    train_samples: int = 4000
    """Bodies drawn from Anny's prior for the shape space (PCA) and the regressors."""
    validation_samples: int = 500
    """Bodies choosing each regressor's support radius."""
    test_samples: int = 1000
    """Held-out bodies of the report's metrics."""
    components: int = 16
    """Shape components (betas) kept."""
    target_vertices: int | None = 6890
    """Vertices of the decimated mesh (SMPL's count); None keeps Anny's full resolution."""


def build(cfg: BuildConfig) -> tuple[dict[str, np.ndarray], dict]:
    """Run the whole pipeline; returns the file's arrays and a report."""
    t0 = time.time()
    data = load_anny()
    t_anny = time.time() - t0
    coef_train, _ = sample_population(data, cfg.train_samples, cfg.seed)
    coef_val, _ = sample_population(data, cfg.validation_samples, cfg.seed + 1)
    coef_test, age_test = sample_population(data, cfg.test_samples, cfg.seed + 2)
    rig = make_rig(data, coef_train.mean(0))
    mean_full, _ = tposed_bodies(data, rig, coef_train.mean(0)[None])
    res, mesh_info = build_resampling(mean_full[0], data.faces, cfg.target_vertices)
    pop = linearise(data, rig, res, coef_train)
    shape = pca(pop, cfg.components)
    val_v, val_j = pop.bodies(coef_val)
    weights = res.take(rig.weights)
    part = weights.argmax(1)  # dominant skinning joint of each vertex
    jreg, jradii = fit_point_regressors(
        pop, pop.joints_mean, pop.joints_basis, list(SMPL_JOINT_NAMES),
        lambda n: JOINT_RADIUS[base_name(n)], res.mirror, val_v, val_j, MAX_JOINT_ERROR,
        allowed=lambda j: np.isin(part, sorted(tree_neighbourhood(j, JOINT_HOPS))),
    )  # fmt: skip
    kreg, _ = fit_point_regressors(
        pop, pop.kp_mean, pop.kp_basis, data.coco_labels, lambda n: KEYPOINT_RADIUS,
        res.mirror, val_v, pop.keypoints(coef_val), MAX_KEYPOINT_ERROR,
    )  # fmt: skip
    layouts = keypoint_layouts(kreg, data.coco_labels, shape.v_template)
    metrics = linear_metrics(pop, shape, jreg, kreg, coef_test, age_test)
    # joints of Anny as an affine function of betas (least squares over the population)
    nv = len(shape.v_template)
    cov_root = pop.verts_basis.reshape(nv * 3, -1) @ pop.chol
    z_to_beta = (shape.basis.T @ cov_root) / shape.std[:, None]
    joint_dirs = np.einsum("jac,cr,kr->jak", pop.joints_basis, pop.chol, z_to_beta)
    metrics["pca_explained_variance"] = round(float(shape.explained.sum()), 6)
    metrics["joint_regressor"] = regressor_conditioning(jreg, shape.v_template, pop.joints_mean)
    metrics["joint_support_radius_m"] = {k: round(v, 3) for k, v in jradii.items()}
    metrics["mesh"] = mesh_info
    provenance = {
        "script": "scripts/build_human_model.py", "model": MODEL_NAME, "anny_version": data.version,
        "anny_model": "anny.Anny(rig='anny', topology='anny', phenotypes='default', "
                      "skinning_method='lbs')",
        "population": "anny.shape_distribution.SimpleShapeDistribution (morphological age "
                      "U(0,90), adults and children)",
        **{k: getattr(cfg, k) for k in ("seed", "train_samples", "validation_samples",
                                        "test_samples", "components", "target_vertices")},
        "ridge": RIDGE, "joint_hops": JOINT_HOPS, "max_joint_error_m": MAX_JOINT_ERROR,
        "max_keypoint_error_m": MAX_KEYPOINT_ERROR,
        "heldout_metrics": {k: metrics[k] for k in ("pca_vertex_error", "joint_regressor_error",
                                                    "model_joint_error", "coco_regressor_error")},
        "keypoints": KEYPOINT_NOTES,
    }  # fmt: skip
    f32 = np.float32
    arrays: dict[str, np.ndarray] = {
        "format_version": np.array(1, dtype=np.int64),
        "name": np.array(MODEL_NAME if cfg.target_vertices else MODEL_NAME + "_fullres"),
        "kind": np.array("smpl"),
        "body_class": np.array("human"),
        "v_template": shape.v_template.astype(f32),
        "shapedirs": shape.shapedirs.astype(f32),
        "J_regressor": jreg.astype(f32),
        "weights": weights.astype(f32),
        "parents": np.array(SMPL_PARENTS, dtype=np.int64),
        "faces": res.faces.astype(np.int64),
        "joint_names": _strs(SMPL_JOINT_NAMES),
        "kp_layouts": _strs(sorted(layouts)),
        "licence": np.array(LICENCE),
        "provenance": np.array(json.dumps(provenance, indent=1)),
        "extra_anny_vertex_index": res.index.astype(np.int64),
        "extra_mirror_vertices": res.mirror.astype(np.int64),
        "extra_anny_frame_rotation": ANNY_TO_BODY.astype(f32),
        "extra_anny_frame_translation": rig.offset.astype(f32),
        "extra_anny_tpose_rotations": rig.tpose.astype(f32),
        "extra_rest_joints": pop.joints_mean.astype(f32),
        "extra_joint_shapedirs": joint_dirs.astype(f32),
        "extra_pca_explained_variance": shape.explained.astype(f32),
    }
    for lay, (jw, vw) in layouts.items():
        arrays[f"kp_{lay}_joint_weights"] = jw.astype(f32)
        arrays[f"kp_{lay}_vertex_weights"] = vw.astype(f32)
    # keypoint-only fitting skins only the vertices the keypoints use: keep 32 per keypoint
    record = BodyModelData.from_arrays(arrays)
    metrics["sparse_keypoint_error"] = sparsify_keypoint_regressors(
        record, SPARSE_KP_VERTICES, mirror=res.mirror
    )
    for lay, (_, vw) in record.keypoint_regressors.items():
        arrays[f"kp_{lay}_vertex_weights"] = vw.astype(f32)
    provenance["sparse_keypoint_vertices"] = SPARSE_KP_VERTICES
    provenance["sparse_keypoint_error"] = metrics["sparse_keypoint_error"]
    arrays["provenance"] = np.array(json.dumps(provenance, indent=1))
    metrics["build_seconds"] = round(time.time() - t0, 1)
    metrics["anny_load_seconds"] = round(t_anny, 1)
    return arrays, metrics


# ------------------------------------------------------------------------------ evaluate
def evaluate_file(path: Path, num_bodies: int = 200, seed: int = 12345) -> dict:
    """Held-out round trip of a built file against Anny's own forward pass.

    Bodies are drawn from Anny's prior with a seed the build does not use, T-posed by Anny's
    forward kinematics and skinning (``pose_parameterization="world"``, each bone given the
    transform of its SMPL joint under the file's ``extra_anny_tpose_rotations``), mapped to the
    model's vertices and frame with the file's ``extra_anny_*`` arrays; betas are fitted by
    least squares. Reports the vertex error of the fit, the file's ``J_regressor`` on Anny's
    vertices and on the fitted model vs Anny's posed joints, and the fitted betas' spread.
    """
    import torch

    z = np.load(path, allow_pickle=False)
    data = load_anny()
    ph, age = sample_phenotypes(data, num_bodies, seed)
    group, anchors = bone_groups(data.bone_labels)
    tpose = z["extra_anny_tpose_rotations"].astype(np.float64)
    rot = z["extra_anny_frame_rotation"].astype(np.float64)
    trans = z["extra_anny_frame_translation"].astype(np.float64)
    index = z["extra_anny_vertex_index"]
    verts, joints = [], []
    for start in range(0, num_bodies, 50):
        p = torch.as_tensor(ph[start : start + 50])
        with torch.no_grad():
            rest = data.model(phenotype_kwargs=p)
        heads = rest["rest_bone_heads"].numpy()
        rest_poses = rest["rest_bone_poses"].numpy()
        j_rest = np.einsum("jn,bnd->bjd", anchors, heads)
        world, posed = fk(tpose, j_rest)
        t = np.tile(np.eye(4), (len(p), 24, 1, 1))
        t[:, :, :3, :3] = world
        t[:, :, :3, 3] = posed - np.einsum("jab,njb->nja", world, j_rest)
        bone_world = np.einsum("nbij,nbjk->nbik", t[:, group], rest_poses)
        with torch.no_grad():
            out = data.model(pose_parameters=torch.as_tensor(bone_world), phenotype_kwargs=p,
                             pose_parameterization="world")  # fmt: skip
        v = out["vertices"].numpy()[:, index]
        bone_heads = out["bone_poses"].numpy()[:, :, :3, 3]
        verts.append(v @ rot.T + trans)
        joints.append(np.einsum("jn,bnd->bjd", anchors, bone_heads) @ rot.T + trans)
    verts, joints = np.concatenate(verts), np.concatenate(joints)
    tmpl = z["v_template"].astype(np.float64)
    sd = z["shapedirs"].astype(np.float64)
    jreg = z["J_regressor"].astype(np.float64)
    a = sd.reshape(-1, sd.shape[-1])
    betas = np.linalg.lstsq(a, (verts - tmpl).reshape(len(verts), -1).T, rcond=None)[0].T
    fitted = tmpl + np.einsum("vas,bs->bva", sd, betas)
    ev = np.linalg.norm(fitted - verts, axis=-1)
    return {
        "file": str(path), "bodies": num_bodies, "seed": seed,
        "fit_vertex_error": {"mean_mm": round(float(1e3 * ev.mean()), 3),
                             "max_mm": round(float(1e3 * ev.max()), 2)},
        "joint_regressor_error": _err_stats(np.einsum("jv,bva->bja", jreg, verts), joints),
        "model_joint_error": _err_stats(np.einsum("jv,bva->bja", jreg, fitted), joints),
        "betas_std_first4": [round(float(x), 3) for x in betas.std(0)[:4]],
        "betas_abs_max": round(float(np.abs(betas).max()), 2),
        "youngest_age": round(float(age.min()), 1),
    }  # fmt: skip
