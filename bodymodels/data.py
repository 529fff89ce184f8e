"""The model-data record shared by every body model, and its `.npz` serialisation.

See ``docs/model_format.md`` for the file layout. Frames and units: metres, body frame
+Y up, facing +Z, subject's left +X.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from bodymodels.atomic import atomic_savez

__all__ = ["BodyModelData", "ModelFileError", "FORMAT_VERSION"]

FORMAT_VERSION = 1


class ModelFileError(ValueError):
    """A model file is corrupt, incomplete or inconsistent; the message names the problem."""


@dataclass
class BodyModelData:
    """Arrays and metadata of one body model (numpy; float arrays as float64 or float32).

    Attributes:
        name: model identity, e.g. ``"demr_human_v1"`` or ``"smpl_neutral"``.
        kind: kinematic family, ``"smpl"`` (24-joint) or ``"smal"`` (33/35-joint).
        body_class: ``"human"`` or ``"quadruped"``.
        v_template: (V,3) rest vertices, metres, body frame.
        shapedirs: (V,3,S) shape basis, metres per unit beta.
        j_regressor: (J,V) joint regressor, dense ndarray or scipy.sparse matrix.
        weights: (V,J) skinning weights, rows sum to 1.
        parents: (J,) int parent indices, ``parents[0] == -1``.
        faces: (F,3) int triangle vertex indices, outward normals.
        joint_names: (J,) joint names.
        posedirs: optional (V,3,9(J-1)) pose-corrective basis.
        keypoint_regressors: layout name -> ``(joint_weights (K,J), vertex_weights (K,V))``.
        family_names: quadruped families this model's shape space covers, in label order.
        frame_rotation: optional (3,3) rotation taking the file's native rest frame into the
            DeMR body frame; :class:`~bodymodels.model.BodyModel` composes it into the root
            rotation so zero pose gives a body in the DeMR frame (identity for built-ins).
        licence: licence of the model content.
        provenance: where the data comes from.
        source_path: the file it was loaded from, if any.
    """

    name: str
    kind: str
    body_class: str
    v_template: np.ndarray
    shapedirs: np.ndarray
    j_regressor: np.ndarray | sp.spmatrix
    weights: np.ndarray
    parents: np.ndarray
    faces: np.ndarray
    joint_names: list[str]
    posedirs: np.ndarray | None = None
    keypoint_regressors: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    family_names: list[str] = field(default_factory=list)
    frame_rotation: np.ndarray | None = None
    licence: str = ""
    provenance: str = ""
    source_path: str | None = None

    def __post_init__(self) -> None:
        self.validate()

    # ---------------------------------------------------------------- sizes
    @property
    def num_vertices(self) -> int:
        """``V``."""
        return int(self.v_template.shape[0])

    @property
    def num_joints(self) -> int:
        """``J``."""
        return int(len(self.parents))

    @property
    def num_betas(self) -> int:
        """``S``."""
        return int(self.shapedirs.shape[-1])

    # ---------------------------------------------------------------- checks
    def validate(self) -> None:
        """Check shapes and consistency; raise :class:`ModelFileError` naming what is wrong."""
        where = f"model {self.name!r}" + (f" ({self.source_path})" if self.source_path else "")

        def bad(msg: str) -> ModelFileError:
            return ModelFileError(f"{where}: {msg}")

        v = self.v_template
        if v.ndim != 2 or v.shape[1] != 3:
            raise bad(f"v_template must be (V,3), got {v.shape}")
        nv = v.shape[0]
        if self.shapedirs.ndim != 3 or self.shapedirs.shape[:2] != (nv, 3):
            raise bad(f"shapedirs must be ({nv},3,S), got {self.shapedirs.shape}")
        parents = np.asarray(self.parents)
        nj = len(parents)
        if (
            nj == 0
            or parents[0] != -1
            or any(parents[j] >= j or parents[j] < 0 for j in range(1, nj))
        ):
            raise bad("parents must start with -1 and satisfy 0 <= parents[j] < j")
        if tuple(self.j_regressor.shape) != (nj, nv):
            raise bad(f"J_regressor must be ({nj},{nv}), got {tuple(self.j_regressor.shape)}")
        if self.weights.shape != (nv, nj):
            raise bad(f"weights must be ({nv},{nj}), got {self.weights.shape}")
        f = self.faces
        if f.ndim != 2 or f.shape[1] != 3 or (f.size and (f.min() < 0 or f.max() >= nv)):
            raise bad(f"faces must be (F,3) indices into {nv} vertices")
        if len(self.joint_names) != nj:
            raise bad(f"{len(self.joint_names)} joint names for {nj} joints")
        if self.posedirs is not None and self.posedirs.shape != (nv, 3, 9 * (nj - 1)):
            raise bad(f"posedirs must be ({nv},3,{9 * (nj - 1)}), got {self.posedirs.shape}")
        for lay, (jw, vw) in self.keypoint_regressors.items():
            if jw.ndim != 2 or jw.shape[1] != nj or vw.shape != (jw.shape[0], nv):
                raise bad(
                    f"keypoint regressor {lay!r}: joint weights {jw.shape} / vertex weights "
                    f"{vw.shape} do not match (K,{nj}) / (K,{nv})"
                )
        if self.frame_rotation is not None:
            r = np.asarray(self.frame_rotation, dtype=np.float64)
            if r.shape != (3, 3) or not np.allclose(r @ r.T, np.eye(3), atol=1e-5):
                raise bad("frame_rotation must be a (3,3) rotation matrix")
        for arr_name in ("v_template", "shapedirs", "weights"):
            if not np.all(np.isfinite(getattr(self, arr_name))):
                raise bad(f"{arr_name} contains NaN or inf")

    def keypoint_defined(self, layout: str) -> np.ndarray:
        """(K,) bool: which keypoints of ``layout`` this model defines (non-zero weights)."""
        jw, vw = self.keypoint_regressors[layout]
        return (np.abs(jw).sum(1) + np.abs(vw).sum(1)) > 0

    # ---------------------------------------------------------------- npz io
    @classmethod
    def from_npz(cls, path: str | Path) -> BodyModelData:
        """Load the DeMR `.npz` format (``docs/model_format.md``)."""
        path = Path(path)
        try:
            z = np.load(path, allow_pickle=False)
            keys = set(z.files)
        except (OSError, ValueError, EOFError) as exc:
            raise ModelFileError(f"{path}: not a readable .npz model file: {exc}") from exc
        return cls.from_arrays(z, keys, str(path))

    @classmethod
    def from_arrays(cls, z, keys: set[str] | None = None, where: str = "<arrays>") -> BodyModelData:
        """Build the record from a mapping with the `.npz` format's keys (e.g. a builder's dict)."""
        keys = set(z.keys() if keys is None else keys)
        path = where

        def get(key: str) -> np.ndarray:
            if key not in keys:
                raise ModelFileError(f"{path}: missing key {key!r} (see docs/model_format.md)")
            try:
                return np.asarray(z[key])
            except Exception as exc:  # zipfile errors on a truncated member
                raise ModelFileError(f"{path}: cannot read {key!r}: {exc}") from exc

        version = int(get("format_version"))
        if version != FORMAT_VERSION:
            raise ModelFileError(f"{path}: format_version {version}, expected {FORMAT_VERSION}")
        if "J_regressor" in keys:
            jreg: np.ndarray | sp.spmatrix = get("J_regressor")
        else:
            jreg = sp.csr_matrix(
                (get("J_regressor_data"), get("J_regressor_indices"), get("J_regressor_indptr")),
                shape=tuple(int(s) for s in get("J_regressor_shape")),
            )
        kp = {}
        for lay in [str(s) for s in get("kp_layouts")] if "kp_layouts" in keys else []:
            kp[lay] = (get(f"kp_{lay}_joint_weights"), get(f"kp_{lay}_vertex_weights"))
        return cls(
            name=str(get("name")),
            kind=str(get("kind")),
            body_class=str(get("body_class")),
            v_template=get("v_template"),
            shapedirs=get("shapedirs"),
            j_regressor=jreg,
            weights=get("weights"),
            parents=get("parents").astype(np.int64),
            faces=get("faces").astype(np.int64),
            joint_names=[str(s) for s in get("joint_names")],
            posedirs=get("posedirs") if "posedirs" in keys else None,
            keypoint_regressors=kp,
            family_names=[str(s) for s in get("family_names")] if "family_names" in keys else [],
            frame_rotation=get("frame_rotation") if "frame_rotation" in keys else None,
            licence=str(get("licence")) if "licence" in keys else "",
            provenance=str(get("provenance")) if "provenance" in keys else "",
            source_path=None if path == "<arrays>" else str(path),
        )

    def to_npz(self, path: str | Path, dtype: type = np.float32) -> None:
        """Write the DeMR `.npz` format atomically (temp file + rename)."""
        path = Path(path)
        arrays: dict[str, np.ndarray] = {
            "format_version": np.array(FORMAT_VERSION),
            "name": np.array(self.name),
            "kind": np.array(self.kind),
            "body_class": np.array(self.body_class),
            "v_template": self.v_template.astype(dtype),
            "shapedirs": self.shapedirs.astype(dtype),
            "weights": self.weights.astype(dtype),
            "parents": np.asarray(self.parents, dtype=np.int64),
            "faces": np.asarray(self.faces, dtype=np.int64),
            "joint_names": np.array(self.joint_names),
            "kp_layouts": np.array(sorted(self.keypoint_regressors), dtype=str),
            "family_names": np.array(self.family_names, dtype=str),
            "licence": np.array(self.licence),
            "provenance": np.array(self.provenance),
        }
        if sp.issparse(self.j_regressor):
            csr = sp.csr_matrix(self.j_regressor)
            arrays.update(
                J_regressor_data=csr.data.astype(dtype),
                J_regressor_indices=csr.indices.astype(np.int64),
                J_regressor_indptr=csr.indptr.astype(np.int64),
                J_regressor_shape=np.array(csr.shape, dtype=np.int64),
            )
        else:
            arrays["J_regressor"] = np.asarray(self.j_regressor, dtype=dtype)
        if self.posedirs is not None:
            arrays["posedirs"] = self.posedirs.astype(dtype)
        if self.frame_rotation is not None:
            arrays["frame_rotation"] = np.asarray(self.frame_rotation, dtype=np.float64)
        for lay, (jw, vw) in self.keypoint_regressors.items():
            arrays[f"kp_{lay}_joint_weights"] = jw.astype(dtype)
            arrays[f"kp_{lay}_vertex_weights"] = vw.astype(dtype)
        atomic_savez(path, arrays)
