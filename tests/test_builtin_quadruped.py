"""Invariants of the committed built-in quadruped model and its per-family shape samples.

The files are produced by ``scripts/build_quadruped_model.py``; these tests read the committed
files only (fast) and pin what the rest of DeMR relies on: the SMALST tree, a closed manifold
mesh shared by every shape, left/right symmetry (left = +X), sane skinning under +-60 degree
bends, recognisable family proportions and keypoints on or inside the body.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from bodymodels.data import BodyModelData
from bodymodels.layouts import get_layout
from bodymodels.model import BodyModel
from bodymodels.skeletons import SMAL_JOINT_NAMES, SMAL_PARENTS

DATA = Path(__file__).resolve().parents[1] / "bodymodels" / "data"
MODEL = DATA / "demr_quadruped.npz"
SAMPLES = DATA / "demr_quadruped_family_samples.npz"
MIRROR_JOINT = np.array([0, 1, 2, 3, 4, 5, 6, 11, 12, 13, 14, 7, 8, 9, 10, 15, 16, 21, 22, 23,
                         24, 17, 18, 19, 20, 25, 26, 27, 28, 29, 30, 31, 32, 34, 33])  # fmt: skip
J = {n: i for i, n in enumerate(SMAL_JOINT_NAMES)}
FLIP_X = np.array([-1.0, 1.0, 1.0])


@pytest.fixture(scope="module")
def z() -> dict[str, np.ndarray]:
    with np.load(MODEL, allow_pickle=False) as f:
        return {k: f[k] for k in f.files}


@pytest.fixture(scope="module")
def samples() -> dict[str, np.ndarray]:
    with np.load(SAMPLES, allow_pickle=False) as f:
        return {k: f[k] for k in f.files}


@pytest.fixture(scope="module")
def data() -> BodyModelData:
    return BodyModelData.from_npz(MODEL)


@pytest.fixture(scope="module")
def model(data: BodyModelData) -> BodyModel:
    return BodyModel(data, dtype=torch.float64)


@pytest.fixture(scope="module")
def family_betas(samples, z) -> dict[str, np.ndarray]:
    names = [str(s) for s in samples["family_names"]]
    return {n: samples["betas"][samples["family"] == i].mean(0) for i, n in enumerate(names)}


def _shape(z, betas: np.ndarray) -> np.ndarray:
    return z["v_template"].astype(np.float64) + np.einsum(
        "vcs,s->vc", z["shapedirs"][..., : len(betas)].astype(np.float64), betas
    )


def _joints(data: BodyModelData, verts: np.ndarray) -> np.ndarray:
    return np.asarray(data.j_regressor @ verts)


def _edges(faces: np.ndarray) -> np.ndarray:
    return np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])


def _volume(v: np.ndarray, f: np.ndarray) -> float:
    t = v[f]
    return float(np.einsum("ij,ij->i", t[:, 0], np.cross(t[:, 1], t[:, 2])).sum() / 6.0)


def _winding(points: np.ndarray, v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Generalised winding number of (K,3) points w.r.t. a closed mesh (1 inside, 0 outside)."""
    a = v[f[:, 0]][None] - points[:, None]
    b = v[f[:, 1]][None] - points[:, None]
    c = v[f[:, 2]][None] - points[:, None]
    la, lb, lc = (np.linalg.norm(x, axis=-1) for x in (a, b, c))
    det = np.einsum("kfi,kfi->kf", a, np.cross(b, c))
    den = (la * lb * lc + np.einsum("kfi,kfi->kf", a, b) * lc
           + np.einsum("kfi,kfi->kf", a, c) * lb + np.einsum("kfi,kfi->kf", b, c) * la)  # fmt: skip
    return np.arctan2(det, den).sum(1) / (2 * np.pi)


# ------------------------------------------------------------------------------- file contents
def test_file_keys_and_tree(z):
    assert int(z["format_version"]) == 1
    assert str(z["kind"]) == "smal" and str(z["body_class"]) == "quadruped"
    assert str(z["name"]) == "demr_quadruped_v1"
    assert [str(s) for s in z["joint_names"]] == list(SMAL_JOINT_NAMES)
    assert tuple(int(p) for p in z["parents"]) == SMAL_PARENTS
    assert [str(s) for s in z["family_names"]] == ["cat", "dog", "horse", "cow"]
    nv = z["v_template"].shape[0]
    assert 3000 <= nv <= 4000
    assert z["shapedirs"].shape == (nv, 3, 20)
    assert z["weights"].shape == (nv, 35)
    assert z["v_template"].dtype == np.float32 and z["faces"].dtype == np.int64
    assert {"stanford_extra24", "animal_pose20", "ap10k17"} <= {str(s) for s in z["kp_layouts"]}
    assert str(z["licence"]) and "build_quadruped_model" in str(z["provenance"])
    assert "posedirs" not in z


def test_loads_through_body_model_layer(data, model):
    from bodymodels import load_model

    assert load_model("builtin_quadruped").name == data.name
    assert data.num_joints == 35 and data.num_betas == 20
    out = model(betas=torch.zeros(2, 20, dtype=torch.float64))
    assert out.vertices.shape == (2, data.num_vertices, 3)
    rest = _joints(data, data.v_template.astype(np.float64))
    assert np.allclose(out.joints[0].numpy(), rest, atol=1e-6)
    for lay in ("stanford_extra24", "animal_pose20", "ap10k17"):
        assert out.keypoints(lay).shape == (2, get_layout(lay).num_keypoints, 3)


def test_samples_file(samples, z):
    b = samples["betas"]
    assert b.dtype == np.float32 and b.ndim == 2 and b.shape[1] == 20 and len(b) >= 1000
    fam = samples["family"]
    assert fam.shape == (len(b),) and np.issubdtype(fam.dtype, np.integer)
    assert [str(s) for s in samples["family_names"]] == ["cat", "dog", "horse", "cow"]
    assert set(np.unique(fam)) == {0, 1, 2, 3}
    assert str(samples["model_name"]) == str(z["name"]) and str(samples["provenance"])
    # betas are unit-variance over the pooled population (PCA whitening)
    assert np.allclose(b.mean(0), 0.0, atol=0.05)
    assert np.allclose(b.std(0), 1.0, atol=0.05)


# ------------------------------------------------------------------------------- mesh topology
def _check_closed_manifold(faces: np.ndarray, nv: int) -> None:
    und = np.sort(_edges(faces), axis=1)
    _, counts = np.unique(und, axis=0, return_counts=True)
    assert np.all(counts == 2), "every edge must be shared by exactly two faces"
    _, dcounts = np.unique(_edges(faces), axis=0, return_counts=True)
    assert np.all(dcounts == 1), "faces must be consistently oriented"
    assert nv - len(counts) + len(faces) == 2, "genus 0"
    assert len(np.unique(faces)) == nv, "no unused vertices"


def test_template_is_watertight_manifold(z):
    v, f = z["v_template"].astype(np.float64), z["faces"]
    _check_closed_manifold(f, len(v))
    assert _volume(v, f) > 0, "outward normals"
    e = _edges(f)
    lengths = np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1)
    assert lengths.min() > 1e-4


def test_every_family_mean_is_a_valid_closed_body(z, family_betas):
    f = z["faces"]
    for name, b in family_betas.items():
        v = _shape(z, b)
        assert _volume(v, f) > 0, name
        tri = v[f]
        area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
        assert area.min() > 0, name
        assert abs(v[:, 1].min()) < 0.02, f"{name} paws should stand on y = 0"


# ------------------------------------------------------------------------------- weights
def test_skinning_weights(z):
    w = z["weights"].astype(np.float64)
    assert np.all(w >= 0)
    assert np.allclose(w.sum(1), 1.0, atol=1e-5)
    assert (w > 0).sum(1).max() <= 4


def test_joint_regressor_convex(data):
    jr = data.j_regressor.toarray()
    assert np.all(jr >= 0)
    assert np.allclose(jr.sum(1), 1.0, atol=1e-5)


# ------------------------------------------------------------------------------- symmetry
def test_left_right_symmetry(z, data):
    m = z["extra_mirror_vertex"]
    assert np.array_equal(m[m], np.arange(len(m)))
    v = z["v_template"].astype(np.float64)
    assert np.allclose(v[m], v * FLIP_X, atol=1e-5)
    sd = z["shapedirs"].astype(np.float64)
    assert np.allclose(sd[m], sd * FLIP_X[None, :, None], atol=1e-5)
    w = z["weights"].astype(np.float64)
    assert np.allclose(w[m][:, MIRROR_JOINT], w, atol=1e-5)
    rest = _joints(data, v)
    assert np.allclose(rest[MIRROR_JOINT], rest * FLIP_X, atol=1e-4)
    for left in ("LLeg1", "LLeg2", "LLeg3", "LFoot", "LLegBack1", "LLegBack2", "LLegBack3",
                 "LFootBack", "LEar"):  # fmt: skip
        assert rest[J[left], 0] > 0.01, f"{left} must be on +X (the animal's left)"


def test_rest_frame(data, z):
    rest = _joints(data, z["v_template"].astype(np.float64))
    assert abs(rest[0, 0]) < 1e-4 and abs(rest[0, 2]) < 0.01, "root at x = z = 0"
    assert rest[J["Head"], 2] > rest[J["root"], 2] > rest[J["Tail7"], 2], "head toward +Z"
    assert rest[J["spine3"], 1] > rest[J["LFoot"], 1] + 0.2, "standing, +Y up"


# ------------------------------------------------------------------------------- families
def _proportions(z, data, b: np.ndarray) -> dict[str, float]:
    v = _shape(z, b)
    j = _joints(data, v)
    body = j[J["LLeg1"], 2] - j[J["LLegBack1"], 2]  # shoulder-to-hip length
    ground = v[:, 1].min()
    return {
        "body": body,
        "leg": (j[J["LLeg2"], 1] - ground) / body,  # elbow height / body length
        "neck": np.linalg.norm(j[J["Head"]] - j[J["Neck"]]) / body,
        "nose_tail": v[:, 2].max() - v[:, 2].min(),
    }


def test_family_means_are_recognisably_proportioned(z, data, samples, family_betas):
    p = {n: _proportions(z, data, b) for n, b in family_betas.items()}
    arch = samples["archetype"]
    dachs = _proportions(z, data, samples["betas"][arch == "dachshund"].mean(0))
    assert p["horse"]["leg"] > p["dog"]["leg"] > dachs["leg"]
    assert p["horse"]["leg"] > p["cow"]["leg"]
    assert p["horse"]["neck"] > p["cow"]["neck"]
    assert p["cat"]["body"] < p["dog"]["body"] < p["horse"]["body"]
    assert p["cat"]["nose_tail"] < 0.5 * p["horse"]["nose_tail"]
    assert 0.5 < p["cat"]["nose_tail"] < 1.0 and 2.2 < p["horse"]["nose_tail"] < 3.4


# ------------------------------------------------------------------------------- bending
def _bend(model: BodyModel, betas: np.ndarray, joint: str, axis, deg: float):
    pose = torch.zeros(1, 35, 3, dtype=torch.float64)
    pose[0, J[joint]] = torch.tensor(axis, dtype=torch.float64) * np.radians(deg)
    b = torch.tensor(betas[None], dtype=torch.float64)
    rest = model(betas=b).vertices[0].numpy()
    posed = model(betas=b, pose=pose).vertices[0].numpy()
    return rest, posed


@pytest.mark.parametrize("joint,axis", [
    ("LLeg3", (1, 0, 0)), ("LLeg2", (1, 0, 0)), ("LLegBack3", (1, 0, 0)),
    ("LLegBack2", (1, 0, 0)), ("Neck", (1, 0, 0)), ("Neck", (0, 1, 0)),
    ("Tail1", (1, 0, 0)), ("Tail1", (0, 1, 0)),
])  # fmt: skip
def test_bending_60_degrees_keeps_the_surface_sane(model, z, family_betas, joint, axis):
    f = z["faces"]
    e = _edges(f)
    for b in (np.zeros(20), family_betas["dog"], family_betas["horse"]):
        for deg in (60.0, -60.0):
            rest, posed = _bend(model, b, joint, axis, deg)
            r = (np.linalg.norm(posed[e[:, 0]] - posed[e[:, 1]], axis=1)
                 / np.linalg.norm(rest[e[:, 0]] - rest[e[:, 1]], axis=1))  # fmt: skip
            assert r.min() > 0.05 and r.max() < 6.0, (joint, deg, r.min(), r.max())
            vol = _volume(posed, f) / _volume(rest, f)
            assert 0.95 < vol < 1.05, (joint, deg, vol)
            n0 = np.cross(rest[f[:, 1]] - rest[f[:, 0]], rest[f[:, 2]] - rest[f[:, 0]])
            n1 = np.cross(posed[f[:, 1]] - posed[f[:, 0]], posed[f[:, 2]] - posed[f[:, 0]])
            # a face is folded over when its normal turns by more than 90 degrees against the
            # rotation its vertices follow; allow at most a handful in the crease of a joint
            w = model.weights.numpy()[f].sum(1)
            rot = np.eye(3)
            if deg:
                ax = np.asarray(axis, dtype=np.float64)
                kx = np.array([[0, -ax[2], ax[1]], [ax[2], 0, -ax[0]], [-ax[1], ax[0], 0]])
                th = np.radians(deg)
                rot = np.eye(3) + np.sin(th) * kx + (1 - np.cos(th)) * kx @ kx
            moved = _descendant_mask(J[joint])[np.argmax(w, axis=1)]
            expected = np.where(moved[:, None], n0 @ rot.T, n0)
            folded = np.einsum("fi,fi->f", expected, n1) <= 0
            assert folded.sum() <= 4, (joint, deg, int(folded.sum()))


def _descendant_mask(j: int) -> np.ndarray:
    mask = np.zeros(35, dtype=bool)
    mask[j] = True
    for k in range(j + 1, 35):
        if mask[SMAL_PARENTS[k]]:
            mask[k] = True
    return mask


# ------------------------------------------------------------------------------- keypoints
_SURFACE = {"nose", "chin", "left_eye", "right_eye", "left_ear_tip", "right_ear_tip", "withers",
            "throat", "tail_end"}  # fmt: skip


@pytest.mark.parametrize("layout", ["stanford_extra24", "animal_pose20", "ap10k17"])
def test_keypoints_on_or_inside_the_body(model, z, family_betas, layout):
    lay = get_layout(layout)
    jw = z[f"kp_{layout}_joint_weights"].astype(np.float64)
    vw = z[f"kp_{layout}_vertex_weights"].astype(np.float64)
    assert jw.shape == (lay.num_keypoints, 35)
    assert np.allclose(jw.sum(1) + vw.sum(1), 1.0, atol=1e-5), "every slot is defined"
    f = z["faces"]
    for name, b in {"template": np.zeros(20), **family_betas}.items():
        out = model(betas=torch.tensor(b[None], dtype=torch.float64))
        v = out.vertices[0].numpy()
        kp = out.keypoints(layout)[0].numpy()
        length = v[:, 2].max() - v[:, 2].min()
        wn = _winding(kp, v, f)
        for k, slot in enumerate(lay.names):
            nearest = np.linalg.norm(v - kp[k], axis=1).min()
            if slot in _SURFACE:
                assert nearest < 0.02 * length, (name, slot, nearest)
                assert wn[k] > 0.4, f"{name} {slot} must be on or inside the surface"
            else:
                assert wn[k] > 0.5, f"{name} {slot} must be inside the body"
        for a, bb in lay.flip_pairs:
            assert kp[a, 0] > kp[bb, 0], f"{lay.names[a]} must be on +X"
            assert np.allclose(kp[a], kp[bb] * FLIP_X, atol=1e-4)


def test_joints_inside_the_body(data, z, family_betas):
    f = z["faces"]
    for name, b in {"template": np.zeros(20), **family_betas}.items():
        v = _shape(z, b)
        wn = _winding(_joints(data, v), v, f)
        outside = [SMAL_JOINT_NAMES[j] for j in np.where(wn < 0.5)[0]]
        assert not outside, f"{name}: joints outside the mesh: {outside}"


# ------------------------------------------------------------------------------- generator
def test_frame_converters_match_smal_axes():
    from bodymodels.quadruped_gen.frames import (
        demr_to_smal_points,
        demr_to_smal_root_rotation,
        smal_to_demr_points,
        smal_to_demr_root_rotation,
    )

    head, left, up = np.eye(3)[2], np.eye(3)[0], np.eye(3)[1]
    assert np.allclose(demr_to_smal_points(head), [1, 0, 0])  # SMAL: head +X
    assert np.allclose(demr_to_smal_points(left), [0, 1, 0])  # SMAL: left +Y
    assert np.allclose(demr_to_smal_points(up), [0, 0, 1])  # SMAL: up +Z
    p = np.random.default_rng(0).normal(size=(5, 3))
    assert np.allclose(smal_to_demr_points(demr_to_smal_points(p)), p)
    th = 0.7
    rz = np.array([[np.cos(th), -np.sin(th), 0], [np.sin(th), np.cos(th), 0], [0, 0, 1]])
    r = smal_to_demr_root_rotation(rz)
    assert np.allclose(demr_to_smal_root_rotation(r), rz)
    # a yaw about SMAL's up axis is a yaw about DeMR's up axis
    assert np.allclose(r @ up, up)


def test_family_sampling_is_deterministic():
    from bodymodels.quadruped_gen.families import FAMILIES, sample_family

    a = sample_family(FAMILIES[1], 20, np.random.default_rng(3))
    b = sample_family(FAMILIES[1], 20, np.random.default_rng(3))
    assert a == b
    assert len({name for name, _ in a}) > 3, "dogs are a mixture of breed archetypes"
