"""Readers for the official SMPL and SMAL model files, without chumpy or the authors' code.

Supported: SMPL ``.pkl`` v1.0/v1.1 (neutral/female/male; chumpy-pickled, ``J_regressor`` as
scipy sparse) and SMPL-style ``.npz``; SMAL ``smal_CVPR2017.pkl`` (33 joints) and the SMALST
35-joint ``my_smpl_00781_4_all.pkl``. Pickles go through :mod:`bodymodels.safe_pickle`.
"""

from __future__ import annotations

import logging
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import scipy.sparse as sp

from bodymodels.data import BodyModelData, ModelFileError
from bodymodels.official_maps import SMAL_LR_SWAP, SMAL_MAPS, SMPL_MAPS, build_regressor
from bodymodels.safe_pickle import load_pickle
from bodymodels.skeletons import SMAL_JOINT_NAMES, SMAL_PARENTS, SMPL_JOINT_NAMES, SMPL_PARENTS

__all__ = ["load_model_file", "load_smpl", "load_smal", "read_raw_model"]

log = logging.getLogger(__name__)

SMPL_LICENCE = "SMPL Model licence (non-commercial research); https://smpl.is.tue.mpg.de"
SMAL_LICENCE = "SMAL Model licence (non-commercial research); https://smal.is.tue.mpg.de"

_REQUIRED = ("v_template", "shapedirs", "J_regressor", "weights", "kintree_table", "f")


def read_raw_model(path: str | Path) -> dict[str, Any]:
    """Read an official-style model file (``.pkl`` or ``.npz``) into a dict of arrays."""
    path = Path(path)
    if path.suffix == ".npz":
        try:
            with np.load(path, allow_pickle=False) as z:
                raw: Any = {k: z[k] for k in z.files}
        except (OSError, ValueError, EOFError) as exc:
            raise ModelFileError(f"{path}: not a readable .npz model file: {exc}") from exc
    else:
        raw = load_pickle(path)
    if not isinstance(raw, dict):
        raise ModelFileError(f"{path}: expected a dict of model arrays, got {type(raw).__name__}")
    missing = [k for k in _REQUIRED if k not in raw]
    if missing:
        raise ModelFileError(f"{path}: not a SMPL/SMAL model file: missing keys {missing}")
    return raw


def _common_arrays(raw: dict[str, Any], path: Path) -> dict[str, Any]:
    def arr(key: str, ndim: int) -> np.ndarray:
        a = np.asarray(raw[key], dtype=np.float64)
        if a.ndim != ndim:
            raise ModelFileError(f"{path}: {key!r} has shape {a.shape}, expected {ndim} dims")
        return a

    jreg = raw["J_regressor"]
    jreg = sp.csr_matrix(jreg) if sp.issparse(jreg) else np.asarray(jreg, dtype=np.float64)
    kin = np.asarray(raw["kintree_table"]).astype(np.int64)
    if kin.ndim != 2 or kin.shape[0] != 2:
        raise ModelFileError(f"{path}: kintree_table has shape {kin.shape}, expected (2,J)")
    parents = kin[0].copy()
    parents[0] = -1  # stored as uint32 max in the official files
    posedirs = raw.get("posedirs")
    return dict(
        v_template=arr("v_template", 2),
        shapedirs=arr("shapedirs", 3),
        j_regressor=jreg,
        weights=arr("weights", 2),
        parents=parents,
        faces=np.asarray(raw["f"]).astype(np.int64),
        posedirs=None if posedirs is None else np.asarray(posedirs, dtype=np.float64),
    )


def load_smpl(path: str | Path, raw: dict[str, Any] | None = None) -> BodyModelData:
    """Load an official SMPL ``.pkl``/``.npz`` (24 joints) into the common record
    (``raw``: the file's contents when already read)."""
    path = Path(path)
    a = _common_arrays(read_raw_model(path) if raw is None else raw, path)
    nj = len(a["parents"])
    if nj != 24:
        raise ModelFileError(
            f"{path}: {nj} joints; DeMR reads SMPL (24 joints). SMPL-H/SMPL-X files are not "
            "supported: use the SMPL body model file"
        )
    if tuple(a["parents"]) != SMPL_PARENTS:
        raise ModelFileError(f"{path}: kinematic tree differs from SMPL's")
    nv = a["v_template"].shape[0]
    stem = path.stem.lower()
    gender = next((g for g in ("female", "male", "neutral") if g in stem), "neutral")
    kp = {lay: build_regressor(m, lay, nj, nv) for lay, m in SMPL_MAPS.items()}
    return BodyModelData(
        name=f"smpl_{gender}", kind="smpl", body_class="human", joint_names=list(SMPL_JOINT_NAMES),
        keypoint_regressors=kp, licence=SMPL_LICENCE,
        provenance=f"official SMPL file {path.name}", source_path=str(path), **a,
    )  # fmt: skip


def _smal_frame(rest_joints: np.ndarray) -> np.ndarray:
    """Rotation taking a SMAL file's rest frame into DeMR's (Y up, head +Z, left +X).

    Up is the normal of the plane of the four feet, pointing toward the spine; forward is from
    the root to the head. The result is snapped to the nearest axis permutation when within
    ~25 degrees of one.
    """
    lf, rf, lb, rb = (rest_joints[i] for i in (10, 14, 20, 24))
    up = np.cross((lf + rf) - (lb + rb), (lf + lb) - (rf + rb))
    up /= np.linalg.norm(up)
    if up.dot(rest_joints[0] - (lf + rf + lb + rb) / 4) < 0:
        up = -up
    fwd = rest_joints[16] - rest_joints[0]
    fwd -= fwd.dot(up) * up
    fwd /= np.linalg.norm(fwd)
    left = np.cross(up, fwd)
    rot = np.stack([left, up, fwd])  # rows: DeMR axes expressed in the native frame
    snapped = np.zeros_like(rot)
    for i in range(3):
        k = int(np.argmax(np.abs(rot[i])))
        snapped[i, k] = np.sign(rot[i, k])
    if np.all(np.abs(rot).max(1) > 0.9) and abs(np.linalg.det(snapped) - 1) < 1e-6:
        return snapped
    return rot


def load_smal(path: str | Path, raw: dict[str, Any] | None = None) -> BodyModelData:
    """Load an official SMAL ``.pkl`` (33 or 35 joints) into the common record.

    The file's rest frame is detected from its skeleton and recorded as ``frame_rotation``;
    left/right keypoint sources are assigned by geometry (see :mod:`bodymodels.official_maps`).
    """
    path = Path(path)
    a = _common_arrays(read_raw_model(path) if raw is None else raw, path)
    nj = len(a["parents"])
    if nj not in (33, 35) or tuple(a["parents"]) != SMAL_PARENTS[:nj]:
        raise ModelFileError(f"{path}: {nj} joints / kinematic tree differ from SMAL's 33 or 35")
    nv = a["v_template"].shape[0]
    rest = np.asarray(a["j_regressor"] @ a["v_template"])
    frame = _smal_frame(rest)
    x = rest @ frame.T  # rest joints in the DeMR frame
    swap = x[7, 0] < x[11, 0]  # the file's "LLeg1" lies on the animal's right
    if swap:
        log.info("%s: joints named 'L' lie on the animal's right; keypoint map swapped", path)
    table = {**{lft: rgt for lft, rgt in SMAL_LR_SWAP}, **{rgt: lft for lft, rgt in SMAL_LR_SWAP}}
    kp = {}
    for lay, mapping in SMAL_MAPS.items():
        m = {k: (table.get(v, v) if swap else v) for k, v in mapping.items()}
        kp[lay] = build_regressor(m, lay, nj, nv)
    name = "smal_cvpr2017" if nj == 33 else "smalst_35"
    return BodyModelData(
        name=name, kind="smal", body_class="quadruped", joint_names=list(SMAL_JOINT_NAMES[:nj]),
        keypoint_regressors=kp, family_names=["cat", "dog", "horse", "cow", "hippo"],
        frame_rotation=frame, licence=SMAL_LICENCE,
        provenance=f"official SMAL file {path.name}", source_path=str(path), **a,
    )  # fmt: skip


def load_model_file(path: str | Path) -> BodyModelData:
    """Load any supported model file, choosing the reader from its content.

    DeMR ``.npz`` files (with ``format_version``) go to :meth:`BodyModelData.from_npz`;
    official files are SMPL with 24 joints and SMAL with 33/35.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"model file {path} does not exist")
    if path.suffix == ".npz":
        try:
            with np.load(path, allow_pickle=False) as z:
                is_demr = "format_version" in z.files
        except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
            raise ModelFileError(f"{path}: not a readable .npz model file: {exc}") from exc
        if is_demr:
            return BodyModelData.from_npz(path)
    raw = read_raw_model(path)
    nj = np.asarray(raw["kintree_table"]).shape[-1]
    return load_smpl(path, raw) if nj == 24 else load_smal(path, raw)
