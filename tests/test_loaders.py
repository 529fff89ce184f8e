"""Official-format loaders, the restricted unpickler, model resolution and error messages."""

import io
import os
import pickle
import sys
import types

import numpy as np
import pytest
import scipy.sparse as sp
import torch

from bodymodels import BodyModel, ModelFileError, load_model, resolve_model_path
from bodymodels.data import BodyModelData
from bodymodels.loaders import load_model_file, load_smal, load_smpl
from bodymodels.resolve import ModelNotFoundError
from bodymodels.safe_pickle import UnsafePickleError, load_pickle
from bodymodels.skeletons import SMAL_PARENTS, SMPL_PARENTS
from tests.conftest import shared_path


class _FakeChumpy:
    """Installs a throw-away ``chumpy.ch.Ch`` class so tests can write chumpy-style pickles."""

    def __enter__(self):
        ch = types.ModuleType("chumpy.ch")

        class Ch:
            def __init__(self, x):
                self.x = np.asarray(x)
                self._dirty_vars = set()

        Ch.__module__ = "chumpy.ch"
        Ch.__qualname__ = "Ch"
        ch.Ch = Ch
        self.saved = {k: sys.modules.get(k) for k in ("chumpy", "chumpy.ch")}
        sys.modules["chumpy"] = types.ModuleType("chumpy")
        sys.modules["chumpy.ch"] = ch
        return Ch

    def __exit__(self, *exc):
        for k, v in self.saved.items():
            if v is None:
                sys.modules.pop(k, None)
            else:
                sys.modules[k] = v


def synthetic_smpl_arrays(nv=500, seed=0):
    rng = np.random.default_rng(seed)
    nj = 24
    w = rng.random((nv, nj)) ** 3
    w /= w.sum(1, keepdims=True)
    jreg = sp.random(nj, nv, density=0.05, random_state=seed, format="csc")
    jreg = sp.csc_matrix(jreg.multiply(1.0 / (jreg.sum(1) + 1e-9)))
    kin = np.array([[4294967295] + list(SMPL_PARENTS[1:]), list(range(nj))], dtype=np.int64)
    return dict(
        v_template=rng.normal(size=(nv, 3)), shapedirs=rng.normal(size=(nv, 3, 10)) * 0.01,
        posedirs=rng.normal(size=(nv, 3, 207)) * 0.001, J_regressor=jreg, weights=w,
        kintree_table=kin, f=rng.integers(0, nv, size=(900, 3)).astype(np.uint32),
        bs_style="lbs", bs_type="lrotmin",
    )  # fmt: skip


@pytest.mark.parametrize("protocol", [0, 2])
def test_chumpy_pickle_loads_like_npz_twin(tmp_path, protocol):
    arrays = synthetic_smpl_arrays()
    with _FakeChumpy() as Ch:
        obj = {
            **arrays,
            "v_template": Ch(arrays["v_template"]),
            "shapedirs": Ch(arrays["shapedirs"]),
            "posedirs": Ch(arrays["posedirs"]),
        }
        data = pickle.dumps(obj, protocol=protocol)
    (tmp_path / "SMPL_NEUTRAL.pkl").write_bytes(data)
    npz = {k: (v.toarray() if sp.issparse(v) else v) for k, v in arrays.items()}
    np.savez(tmp_path / "SMPL_NEUTRAL.npz", **npz)
    a = load_smpl(tmp_path / "SMPL_NEUTRAL.pkl")
    b = load_model_file(tmp_path / "SMPL_NEUTRAL.npz")
    assert a.name == b.name == "smpl_neutral" and a.kind == "smpl"
    for key in ("v_template", "shapedirs", "posedirs", "weights", "faces", "parents"):
        np.testing.assert_array_equal(np.asarray(getattr(a, key)), np.asarray(getattr(b, key)))
    np.testing.assert_allclose(a.j_regressor.toarray(), b.j_regressor)
    pose = torch.randn(2, 24, 3, dtype=torch.float64) * 0.3
    va = BodyModel(a, torch.float64)(pose=pose).vertices
    vb = BodyModel(b, torch.float64)(pose=pose).vertices
    assert torch.allclose(va, vb, atol=1e-12)
    assert set(a.keypoint_regressors) == {"coco17", "mpii16", "lsp14", "h36m17", "body25"}
    # nose (vertex 332) is defined; a vertex id beyond this tiny mesh (e.g. 2800) is not
    coco_def = a.keypoint_defined("coco17")
    assert coco_def[0] and not coco_def[1]


def test_hostile_pickle_is_refused_without_running(tmp_path):
    marker = tmp_path / "pwned"

    class Evil:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    p = tmp_path / "evil.pkl"
    p.write_bytes(pickle.dumps({"v_template": Evil()}))
    with pytest.raises(UnsafePickleError, match="refusing to load global"):
        load_pickle(p)
    assert not marker.exists()
    with pytest.raises(UnsafePickleError):
        load_model_file(p)


def test_truncated_and_malformed_files(tmp_path):
    arrays = synthetic_smpl_arrays()
    full = pickle.dumps(arrays, protocol=2)
    p = tmp_path / "SMPL_NEUTRAL.pkl"
    p.write_bytes(full[: len(full) // 2])
    with pytest.raises(ValueError, match="truncated or corrupt"):
        load_smpl(p)
    broken = dict(arrays)
    del broken["weights"]
    p.write_bytes(pickle.dumps(broken, protocol=2))
    with pytest.raises(ModelFileError, match="missing keys \\['weights'\\]"):
        load_smpl(p)
    wrong = dict(arrays, shapedirs=arrays["shapedirs"][:100])
    p.write_bytes(pickle.dumps(wrong, protocol=2))
    with pytest.raises(ModelFileError, match="shapedirs must be"):
        load_smpl(p)


def test_demr_npz_round_trip_and_errors(tmp_path):
    from tests.conftest import make_tiny_model

    d = make_tiny_model()
    d.j_regressor = sp.csr_matrix(d.j_regressor)
    d.to_npz(tmp_path / "m.npz", dtype=np.float64)
    e = BodyModelData.from_npz(tmp_path / "m.npz")
    np.testing.assert_array_equal(e.v_template, d.v_template)
    np.testing.assert_allclose(e.j_regressor.toarray(), d.j_regressor.toarray())
    z = dict(np.load(tmp_path / "m.npz"))
    z["weights"] = z["weights"][:, :2]
    np.savez(tmp_path / "bad.npz", **z)
    with pytest.raises(ModelFileError, match=r"weights must be \(12,4\)"):
        BodyModelData.from_npz(tmp_path / "bad.npz")
    del z["faces"]
    np.savez(tmp_path / "bad2.npz", **z)
    with pytest.raises(ModelFileError, match="missing key 'faces'"):
        BodyModelData.from_npz(tmp_path / "bad2.npz")
    (tmp_path / "trunc.npz").write_bytes((tmp_path / "m.npz").read_bytes()[:200])
    with pytest.raises(ModelFileError, match="trunc.npz"):
        load_model_file(tmp_path / "trunc.npz")


def test_missing_official_model_explains_how_to_get_it(tmp_path, monkeypatch):
    monkeypatch.delenv("DEMR_SMPL_MODEL", raising=False)
    monkeypatch.delenv("DEMR_SMAL_MODEL", raising=False)
    monkeypatch.setenv("DEMR_MODELS_DIR", str(tmp_path / "empty"))
    with pytest.raises(ModelNotFoundError) as exc:
        load_model("smpl")
    msg = str(exc.value)
    for part in ("smpl.is.tue.mpg.de", "DEMR_SMPL_MODEL", "DEMR_MODELS_DIR", "--model"):
        assert part in msg
    with pytest.raises(ModelNotFoundError, match="smal.is.tue.mpg.de"):
        load_model("smal")
    with pytest.raises(ModelNotFoundError, match="does not exist"):
        load_model(str(tmp_path / "nothere" / "SMPL_NEUTRAL.pkl"))
    monkeypatch.setenv("DEMR_SMAL_MODEL", str(tmp_path / "nope.pkl"))
    with pytest.raises(ModelNotFoundError, match="DEMR_SMAL_MODEL"):
        load_model("quadruped")


def test_resolution_order(tmp_path, monkeypatch):
    arrays = synthetic_smpl_arrays()
    user = tmp_path / "user"
    (user / "smpl").mkdir(parents=True)
    pickle_bytes = pickle.dumps(arrays, protocol=2)
    (user / "smpl" / "SMPL_NEUTRAL.pkl").write_bytes(pickle_bytes)
    env_file = tmp_path / "env" / "basicmodel_m_lbs_10_207_0_v1.1.0.pkl"
    env_file.parent.mkdir()
    env_file.write_bytes(pickle_bytes)
    monkeypatch.setenv("DEMR_MODELS_DIR", str(user))
    monkeypatch.delenv("DEMR_SMPL_MODEL", raising=False)
    assert resolve_model_path("smpl") == user / "smpl" / "SMPL_NEUTRAL.pkl"
    assert resolve_model_path("human") == user / "smpl" / "SMPL_NEUTRAL.pkl"
    monkeypatch.setenv("DEMR_SMPL_MODEL", str(env_file.parent))
    assert resolve_model_path("smpl") == env_file
    assert (
        resolve_model_path(str(user / "smpl" / "SMPL_NEUTRAL.pkl"))
        == user / "smpl" / "SMPL_NEUTRAL.pkl"
    )
    monkeypatch.delenv("DEMR_SMPL_MODEL")
    monkeypatch.setenv("DEMR_MODELS_DIR", str(tmp_path / "empty"))
    assert resolve_model_path("human").name == "demr_human.npz"
    assert resolve_model_path("quadruped").name == "demr_quadruped.npz"


def synthetic_smal(native_rot: np.ndarray, left_is_plus: bool, nj: int = 35, nv: int = 3889):
    """A stick SMAL skeleton (one vertex per joint + filler) in a chosen native frame."""
    j = np.zeros((35, 3))  # DeMR frame: Y up, head +Z, left +X
    side = 1.0 if left_is_plus else -1.0
    j[0] = [0, 0.5, 0]
    for k in range(1, 7):
        j[k] = [0, 0.5, 0.1 * k]
    for base, (x, z) in {
        7: (side * 0.1, 0.6),
        11: (-side * 0.1, 0.6),
        17: (side * 0.1, 0.0),
        21: (-side * 0.1, 0.0),
    }.items():
        for i in range(4):
            j[base + i] = [x, 0.4 - 0.13 * i, z]
    j[15], j[16] = [0, 0.7, 0.7], [0, 0.8, 0.8]
    for i in range(7):
        j[25 + i] = [0, 0.5, -0.1 * (i + 1)]
    j[32], j[33], j[34] = [0, 0.75, 0.9], [side * 0.05, 0.9, 0.8], [-side * 0.05, 0.9, 0.8]
    j = j[:nj] @ native_rot.T  # to the native frame
    rng = np.random.default_rng(0)
    v = np.concatenate([j, rng.normal(size=(nv - nj, 3)) * 0.1])
    jreg = sp.csc_matrix((np.ones(nj), (np.arange(nj), np.arange(nj))), shape=(nj, nv))
    w = np.zeros((nv, nj))
    w[np.arange(nv), np.minimum(np.arange(nv), nj - 1)] = 1
    kin = np.array([[4294967295] + list(SMAL_PARENTS[1:nj]), list(range(nj))])
    return dict(
        v_template=v,
        shapedirs=np.zeros((nv, 3, 41)),
        posedirs=np.zeros((nv, 3, 9 * (nj - 1))),
        J_regressor=jreg,
        weights=w,
        kintree_table=kin,
        f=np.array([[0, 1, 2]]),
    )


@pytest.mark.parametrize("left_is_plus", [True, False])
@pytest.mark.parametrize("nj", [33, 35])
def test_smal_frame_and_left_right_from_geometry(tmp_path, left_is_plus, nj):
    native = np.array([[0.0, 0, 1], [1, 0, 0], [0, 1, 0]])  # some axis permutation
    p = tmp_path / ("smal_CVPR2017.pkl" if nj == 33 else "my_smpl_00781_4_all.pkl")
    p.write_bytes(pickle.dumps(synthetic_smal(native, left_is_plus, nj=nj), protocol=2))
    d = load_smal(p)
    assert d.name == ("smal_cvpr2017" if nj == 33 else "smalst_35")
    np.testing.assert_allclose(d.frame_rotation, native.T, atol=1e-12)
    m = BodyModel(d, torch.float64)
    out = m(batch_size=1)
    kp = out.keypoints("stanford_extra24")[0]
    names = ("left_front_paw", "left_rear_top", "left_ear_base")
    from bodymodels.layouts import get_layout

    lay = get_layout("stanford_extra24")
    for n in names:
        li, ri = lay.index(n), lay.index(n.replace("left", "right"))
        if m.keypoint_defined("stanford_extra24")[li]:
            assert kp[li, 0] > kp[ri, 0], n
    head, root = out.joints[0, 16], out.joints[0, 0]
    assert head[2] > root[2]  # head toward +Z after the frame rotation
    assert m.keypoint_defined("stanford_extra24")[14].item() == (nj == 35)  # ear joints


def test_shared_smal_auxiliary_files():
    ref = shared_path("smal_reference")
    data = load_pickle(ref / "my_smpl_data_00781_4_all.pkl")
    assert data["cluster_means"].shape == (5, 41)
    assert len(data["cluster_cov"]) == 5 and all(
        np.asarray(c).shape == (41, 41) for c in data["cluster_cov"]
    )
    prior = load_pickle(ref / "walking_toy_symmetric_pose_prior_with_cov_35parts.pkl")
    assert prior["mean_pose"].shape == (105,)
    assert np.linalg.eigvalsh(prior["cov"]).min() > 0
    assert isinstance(prior["pic"], np.ndarray) and prior["pic"].shape == (105, 105)
    sym = load_pickle(ref / "symIdx.pkl")
    assert sym.shape == (3889,)


def test_pickle_bytes_io_not_needed():
    # load_pickle takes paths only; a BytesIO is rejected with a clear TypeError
    with pytest.raises(TypeError):
        load_pickle(io.BytesIO(b""))
