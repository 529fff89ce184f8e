"""Build the built-in quadruped model and its per-family shape samples (deterministic).

Pipeline: mesh the meshing body once -> bone-heat skinning -> sample every family -> map the
template onto every sample (shared topology) -> PCA -> joint regressor -> keypoint regressors
-> write ``demr_quadruped.npz`` and ``demr_quadruped_family_samples.npz`` atomically.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from bodymodels.atomic import atomic_savez
from bodymodels.data import FORMAT_VERSION, BodyModelData
from bodymodels.quadruped_gen.checks import bend_quality
from bodymodels.quadruped_gen.deform import Deformer
from bodymodels.quadruped_gen.families import FAMILIES, FAMILY_NAMES, sample_family
from bodymodels.quadruped_gen.keypoints import KEYPOINT_LAYOUTS, keypoint_regressors
from bodymodels.quadruped_gen.meshing import mesh_body, mesh_stats
from bodymodels.quadruped_gen.shape_space import (
    fit_joint_regressor,
    joint_candidates,
    pca_shape_space,
    project_betas,
)
from bodymodels.quadruped_gen.skeleton import JOINT_NAMES, PARENTS, Anatomy, build_geometry
from bodymodels.quadruped_gen.skinning import MIRROR_JOINT, bone_heat_weights

__all__ = ["BuildConfig", "BuildResult", "MESHING_ANATOMY", "build", "write_outputs",
           "write_pictures", "family_mean_betas", "model_arrays", "samples_arrays",
           "MODEL_NAME", "LICENCE", "GENERATOR_VERSION"]  # fmt: skip

log = logging.getLogger(__name__)

MODEL_NAME = "demr_quadruped_v1"
GENERATOR_VERSION = "1.0"
LICENCE = (
    "Apache-2.0 (the DeMR licence). Generated procedurally by DeMR's "
    "scripts/build_quadruped_model.py from anatomy parameters only: no third-party mesh, scan "
    "or model data."
)

#: The body that is meshed once: a labrador-like dog of 1 m body length, ears held sideways
#: (halfway between erect and hanging), tail held back clear of the thighs, with the meshing
#: exaggerations of small parts.
MESHING_ANATOMY = replace(Anatomy(), body_length=1.0, ear_angle=0.0, tail_angle=-8.0, tail_curl=2.0)


@dataclass(frozen=True)
class BuildConfig:
    """Build settings (all defaults are the committed model's).

    Attributes:
        seed: seed of the only random generator.
        samples_per_family: generated bodies per family (pooled equally).
        num_betas: shape components kept (SMAL uses 20 of 41).
        target_vertices: template vertex count aimed at.
        project_steps: Newton projection steps onto each sample's implicit surface.
        regressor_samples: bodies (evenly spread over the families) used to fit the joint
            regressor; all bodies are used to measure its error.
    """

    seed: int = 20240611
    samples_per_family: int = 600
    num_betas: int = 20
    target_vertices: int = 3600
    project_steps: int = 2
    regressor_samples: int = 400


@dataclass
class BuildResult:
    """Everything the build produced (arrays float64 until written)."""

    model: BodyModelData
    mirror: np.ndarray
    rest_joints: np.ndarray
    betas: np.ndarray
    family: np.ndarray
    archetype: list[str]
    explained: np.ndarray
    report: dict


def symmetrize_regressor(jreg, mirror: np.ndarray):
    """Average each row with the mirror image of its partner joint's row (exact symmetry).

    Rows stay non-negative and sum to one.
    """
    import scipy.sparse as sp

    dense = jreg.toarray()
    mirrored = dense[MIRROR_JOINT][:, mirror]
    return sp.csr_matrix(0.5 * (dense + mirrored))


def _bend_report(
    verts: np.ndarray, faces: np.ndarray, joints: np.ndarray, weights: np.ndarray
) -> dict[str, dict[str, float]]:
    x, z = np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0])
    tests = {
        "LLeg3_carpus": (9, x), "LLeg2_elbow": (8, x), "LLegBack2_stifle": (18, x),
        "LLegBack3_hock": (19, x), "Neck_pitch": (15, x), "Neck_yaw": (15, np.array([0.0, 1, 0])),
        "Tail1_pitch": (25, x), "Tail1_yaw": (25, np.array([0.0, 1, 0])), "Head_roll": (16, z),
    }  # fmt: skip
    out = {}
    for name, (j, ax) in tests.items():
        for ang in (60.0, -60.0):
            out[f"{name}_{ang:+.0f}"] = bend_quality(verts, faces, joints, weights, j, ax, ang)
    return out


def build(cfg: BuildConfig = BuildConfig()) -> BuildResult:
    """Run the whole generator (a few minutes on two cores)."""
    t0 = time.time()
    rng = np.random.default_rng(cfg.seed)
    timings = {}
    # ------------------------------------------------------------ template mesh and rig
    mgeom = build_geometry(MESHING_ANATOMY, meshing=True)
    mesh = mesh_body(mgeom, cfg.target_vertices)
    verts, faces, mirror = mesh.vertices, mesh.faces, mesh.mirror
    timings["mesh_s"] = time.time() - t0
    deformer = Deformer(mgeom, verts, faces, mirror=mirror)
    groups = np.array([p.group for p in mgeom.primitives])
    vertex_group = groups[np.argmax(deformer.weights, axis=1)]
    weights = bone_heat_weights(mgeom, verts, faces, vertex_group, mirror)
    timings["skinning_s"] = time.time() - t0 - timings["mesh_s"]
    # ------------------------------------------------------------ generated population
    t1 = time.time()
    bodies, joints, fam_idx, arch = [], [], [], []
    for fi, fam in enumerate(FAMILIES):
        for arch_name, anat in sample_family(fam, cfg.samples_per_family, rng):
            geom = build_geometry(anat)
            bodies.append(deformer(geom, cfg.project_steps))
            joints.append(geom.joints)
            fam_idx.append(fi)
            arch.append(arch_name)
    bodies_a = np.stack(bodies)
    joints_a = np.stack(joints)
    fam_a = np.array(fam_idx, dtype=np.int64)
    timings["samples_s"] = time.time() - t1
    # ------------------------------------------------------------ shape space
    t1 = time.time()
    space = pca_shape_space(bodies_a, cfg.num_betas)
    betas = project_betas(space, bodies_a)
    recon = space.mean[None] + np.einsum("vcs,ns->nvc", space.shapedirs, betas)
    # ------------------------------------------------------------ joint regressor
    cand = joint_candidates(verts, mgeom.joints, weights)
    n_total = len(bodies_a)
    pick = np.linspace(0, n_total - 1, min(cfg.regressor_samples, n_total)).round().astype(int)
    jreg = symmetrize_regressor(fit_joint_regressor(bodies_a[pick], joints_a[pick], cand), mirror)
    j_exact = np.einsum("jv,nvc->njc", jreg.toarray(), bodies_a)
    j_model = np.einsum("jv,nvc->njc", jreg.toarray(), recon)
    err_exact = np.linalg.norm(j_exact - joints_a, axis=-1)
    err_model = np.linalg.norm(j_model - joints_a, axis=-1)
    timings["pca_regressor_s"] = time.time() - t1
    rest_joints = jreg @ space.mean
    # ------------------------------------------------------------ keypoints
    kp = keypoint_regressors(mgeom, verts, mirror, KEYPOINT_LAYOUTS)
    # ------------------------------------------------------------ report
    fam_err = {}
    for fi, name in enumerate(FAMILY_NAMES):
        m = fam_a == fi
        fam_err[name] = {
            "joint_err_exact_mean_mm": float(err_exact[m].mean() * 1000),
            "joint_err_exact_max_mm": float(err_exact[m].max() * 1000),
            "joint_err_model_mean_mm": float(err_model[m].mean() * 1000),
            "joint_err_model_p95_mm": float(np.percentile(err_model[m], 95) * 1000),
        }
    vert_err = np.linalg.norm(recon - bodies_a, axis=-1)
    report = {
        "template": mesh_stats(space.mean, faces),
        "meshing_body": mesh_stats(verts, faces),
        "samples": int(n_total),
        "pca_explained_ratio": [float(e) for e in space.explained],
        "pca_explained_total": float(space.explained.sum()),
        "pca_vertex_err_mean_mm": float(vert_err.mean() * 1000),
        "pca_vertex_err_p95_mm": float(np.percentile(vert_err, 95) * 1000),
        "joint_regressor_nnz": int(jreg.nnz),
        "joint_err_exact_mean_mm": float(err_exact.mean() * 1000),
        "joint_err_exact_p95_mm": float(np.percentile(err_exact, 95) * 1000),
        "joint_err_exact_max_mm": float(err_exact.max() * 1000),
        "joint_err_model_mean_mm": float(err_model.mean() * 1000),
        "joint_err_model_p95_mm": float(np.percentile(err_model, 95) * 1000),
        "joint_err_by_family": fam_err,
        "joint_err_by_joint_mean_mm": {
            JOINT_NAMES[j]: float(err_exact[:, j].mean() * 1000) for j in range(len(JOINT_NAMES))
        },
        "joint_err_by_joint_max_mm": {
            JOINT_NAMES[j]: float(err_exact[:, j].max() * 1000) for j in range(len(JOINT_NAMES))
        },
        "bending_template": _bend_report(space.mean, faces, rest_joints, weights),
        "timings": timings,
    }
    provenance = json.dumps({
        "generator": "scripts/build_quadruped_model.py (bodymodels.quadruped_gen)",
        "generator_version": GENERATOR_VERSION,
        "config": asdict(cfg),
        "meshing_anatomy": asdict(MESHING_ANATOMY),
        "families": list(FAMILY_NAMES),
        "frame": "metres; +Y up, head +Z, left +X; root at x=z=0, paws on y=0",
        "sources": "procedural anatomy; proportions from breed standards and livestock "
                   "references (see bodymodels/quadruped_gen/families.py); SMALST joint tree",
    }, sort_keys=True)  # fmt: skip
    model = BodyModelData(
        name=MODEL_NAME, kind="smal", body_class="quadruped", v_template=space.mean,
        shapedirs=space.shapedirs, j_regressor=jreg, weights=weights,
        parents=np.array(PARENTS, dtype=np.int64), faces=faces, joint_names=list(JOINT_NAMES),
        keypoint_regressors=kp, family_names=list(FAMILY_NAMES), licence=LICENCE,
        provenance=provenance,
    )  # fmt: skip
    report["timings"]["total_s"] = time.time() - t0
    return BuildResult(model, mirror, rest_joints, betas, fam_a, arch, space.explained, report)


def model_arrays(res: BuildResult) -> dict[str, np.ndarray]:
    """The model file's arrays (``docs/model_format.md`` keys plus ``extra_*``)."""
    m = res.model
    jreg = m.j_regressor.tocsr()
    arrays: dict[str, np.ndarray] = {
        "format_version": np.array(FORMAT_VERSION),
        "name": np.array(m.name),
        "kind": np.array(m.kind),
        "body_class": np.array(m.body_class),
        "v_template": m.v_template.astype(np.float32),
        "shapedirs": m.shapedirs.astype(np.float32),
        "weights": m.weights.astype(np.float32),
        "parents": np.asarray(m.parents, dtype=np.int64),
        "faces": np.asarray(m.faces, dtype=np.int64),
        "joint_names": np.array(m.joint_names),
        "kp_layouts": np.array(sorted(m.keypoint_regressors), dtype=str),
        "family_names": np.array(m.family_names, dtype=str),
        "licence": np.array(m.licence),
        "provenance": np.array(m.provenance),
        "J_regressor_data": jreg.data.astype(np.float32),
        "J_regressor_indices": jreg.indices.astype(np.int64),
        "J_regressor_indptr": jreg.indptr.astype(np.int64),
        "J_regressor_shape": np.array(jreg.shape, dtype=np.int64),
        "extra_rest_joints": res.rest_joints.astype(np.float32),
        "extra_mirror_vertex": res.mirror.astype(np.int64),
        "extra_pca_explained": res.explained.astype(np.float32),
    }
    for lay, (jw, vw) in m.keypoint_regressors.items():
        arrays[f"kp_{lay}_joint_weights"] = jw.astype(np.float32)
        arrays[f"kp_{lay}_vertex_weights"] = vw.astype(np.float32)
    return arrays


def samples_arrays(res: BuildResult) -> dict[str, np.ndarray]:
    """The family-samples file's arrays."""
    return {
        "betas": res.betas.astype(np.float32),
        "family": res.family.astype(np.int64),
        "family_names": np.array(FAMILY_NAMES, dtype=str),
        "archetype": np.array(res.archetype, dtype=str),
        "model_name": np.array(res.model.name),
        "provenance": np.array(
            json.dumps(
                {
                    "generator": "scripts/build_quadruped_model.py (bodymodels.quadruped_gen)",
                    "generator_version": GENERATOR_VERSION,
                    "seed": int(json.loads(res.model.provenance)["config"]["seed"]),
                    "what": "betas of the generated bodies the shape space was learned from, "
                    "one row per body; family indexes family_names",
                },
                sort_keys=True,
            )
        ),  # fmt: skip
    }


def write_outputs(res: BuildResult, model_path: Path, samples_path: Path) -> None:
    """Write both files atomically (temporary file + rename)."""
    atomic_savez(model_path, model_arrays(res))
    atomic_savez(samples_path, samples_arrays(res))
    # round-trip check through the shared loader
    BodyModelData.from_npz(model_path)


def family_mean_betas(betas: np.ndarray, family: np.ndarray) -> np.ndarray:
    """(num_families, S) mean betas of each family's samples."""
    return np.stack([betas[family == i].mean(0) for i in range(len(FAMILY_NAMES))])


def write_pictures(res: BuildResult, docs_dir: Path, num_pcs: int = 4) -> list[Path]:
    """Side and front renders of every family mean and of +-2 sigma along the first PCs."""
    import cv2

    from bodymodels.quadruped_gen.render import grid, label, render_mesh

    m = res.model
    faces = m.faces
    size = (240, 300)

    def body(b: np.ndarray) -> np.ndarray:
        return m.v_template + np.einsum("vcs,s->vc", m.shapedirs[..., : len(b)], b)

    paths = []
    rows = []
    means = family_mean_betas(res.betas, res.family)
    for fi, name in enumerate(FAMILY_NAMES):
        v = body(means[fi])
        length = float(v[:, 2].max() - v[:, 2].min())
        rows.append([
            label(render_mesh(v, faces, "side", size), f"{name} mean (nose-tail {length:.2f} m)"),
            label(render_mesh(v, faces, "front", size), f"{name} front"),
            label(render_mesh(v, faces, "three_quarter", size), f"{name} 3/4"),
        ])  # fmt: skip
    p = docs_dir / "quadruped_families.png"
    _write_png(p, grid(rows), cv2)
    paths.append(p)
    rows = []
    for k in range(num_pcs):
        row = []
        for sgn in (-2.0, 2.0):
            b = np.zeros(m.num_betas)
            b[k] = sgn
            v = body(b)
            tag = f"PC{k + 1} {sgn:+.0f} sd"
            row.append(label(render_mesh(v, faces, "side", size), f"{tag} side"))
            row.append(label(render_mesh(v, faces, "front", size), f"{tag} front"))
        rows.append(row)
    p = docs_dir / "quadruped_pcs.png"
    _write_png(p, grid(rows), cv2)
    paths.append(p)
    return paths


def _write_png(path: Path, rgb: np.ndarray, cv2) -> None:
    from bodymodels.atomic import atomic_write

    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise RuntimeError(f"could not encode {path}")
    atomic_write(path, lambda t: t.write_bytes(buf.tobytes()), suffix=".png")
