"""Stand-ins for the licence-restricted official SMPL/SMAL files, written from the built-in models.

The official files cannot be shipped or downloaded here, so the tests of the official-model
paths write files with the official layout instead: a protocol-2 pickle of ``v_template``,
``shapedirs``, ``posedirs`` (zeros), a sparse ``J_regressor``, ``weights``, ``kintree_table``
(the root's parent stored as uint32 max) and ``f``, with

- the official vertex counts (SMPL 6890, SMAL 3889): the built-in mesh padded with unused
  copies of one vertex (no face, no joint-regressor weight uses them);
- the vertices reordered so that every vertex id of :mod:`bodymodels.official_maps` (SMPLify-X's
  nose 332, SMALify's ear tips 150/2124, ...) holds the built-in vertex nearest to the built-in's
  own keypoint of that name, so the official maps put keypoints where the built-in model does;
- for SMAL, SMAL's native rest frame (head +X, left +Y, up +Z), which the loader has to detect.

Such a file goes through exactly the code an official file does (``load_model_file`` /
``DEMR_SMPL_MODEL`` / ``DEMR_SMAL_MODEL``, the official keypoint maps, the SMPL/SMAL joint-limit
tables in the file's frame, frame-aware part moves).
"""

from __future__ import annotations

import pickle
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.sparse as sp
import torch

from bodymodels import load_model
from bodymodels.layouts import get_layout
from bodymodels.official_maps import SMAL_MAPS, SMPL_MAPS
from priors.io import default_shape_prior
from priors.joint_limits import SMAL_NATIVE_TO_BODY

__all__ = ["OfficialLike", "write_official_like", "write_smal_data_like"]

_OFFICIAL_VERTICES = {"smpl": 6890, "smal": 3889}
_ROOT_PARENT = 4294967295  # how the official files store the root's parent (uint32 max)


@dataclass
class OfficialLike:
    """A written stand-in file.

    Attributes:
        path: the pickle.
        position: (V_builtin,) int: the file's index of each built-in vertex.
        frame: (3,3) rotation taking the file's rest frame to DeMR's body frame
            (``body = frame @ native``); identity for SMPL.
    """

    path: Path
    position: np.ndarray
    frame: np.ndarray


def write_official_like(kind: str, path: str | Path, smal_joints: int = 35) -> OfficialLike:
    """Write the built-in human (``kind="smpl"``) or quadruped (``"smal"``) in the official
    file layout (see the module docstring) to ``path``. ``smal_joints=33``: the 33-joint tree
    of ``smal_CVPR2017.pkl`` (no ear joints: their skinning goes to their parent, the head)."""
    d = load_model("builtin_human" if kind == "smpl" else "builtin_quadruped")
    maps = SMPL_MAPS if kind == "smpl" else SMAL_MAPS
    v = np.asarray(d.v_template, dtype=np.float64)
    nv, n_off = len(v), _OFFICIAL_VERTICES[kind]
    jreg = d.j_regressor.toarray() if sp.issparse(d.j_regressor) else np.asarray(d.j_regressor)
    rest_joints = jreg @ v

    # order[i]: the built-in vertex at file index i; nv stands for the padding copy
    order = np.concatenate([np.arange(nv), np.full(n_off - nv, nv)])
    position = np.arange(nv)
    placed: set[int] = set()
    for lay, mapping in maps.items():
        if lay not in d.keypoint_regressors:
            continue
        jw, vw = d.keypoint_regressors[lay]
        for k, name in enumerate(get_layout(lay).names):
            src = mapping.get(name)
            if src is None or src[0] != "v" or src[1] in placed:
                continue
            target = np.asarray(jw[k]) @ rest_joints + np.asarray(vw[k]) @ v
            u = int(np.argmin(np.linalg.norm(v - target, axis=1)))
            if int(position[u]) in placed:  # that vertex already serves another official id
                continue
            t, s = src[1], int(position[u])
            order[t], order[s] = order[s], order[t]
            if order[s] < nv:
                position[order[s]] = s
            position[u] = t
            placed.add(t)

    def take(a: np.ndarray) -> np.ndarray:  # rows in file order, the padding copying vertex 0
        return np.concatenate([a, a[:1]])[order]

    frame = np.eye(3) if kind == "smpl" else np.asarray(SMAL_NATIVE_TO_BODY, dtype=np.float64)
    # body = frame @ native  ->  native rows = body rows @ frame
    shapedirs = np.einsum("ij,vis->vjs", frame, np.asarray(d.shapedirs, dtype=np.float64))
    jreg_file = np.concatenate([jreg, np.zeros((len(jreg), 1))], axis=1)[:, order]
    weights = np.asarray(d.weights, dtype=np.float64)
    nj = len(d.parents)
    if kind == "smal" and smal_joints != nj:
        if smal_joints != 33 or nj != 35:
            raise ValueError(f"SMAL stand-ins have 35 or 33 joints, not {smal_joints}")
        weights = weights.copy()
        for j in (33, 34):  # the ears' skinning goes to their parent
            weights[:, d.parents[j]] += weights[:, j]
        weights, jreg_file, nj = weights[:, :33], jreg_file[:33], 33
    raw = {
        "v_template": take(v) @ frame,
        "shapedirs": take(shapedirs),
        "posedirs": np.zeros((n_off, 3, 9 * (nj - 1))),
        "J_regressor": sp.csc_matrix(jreg_file),
        "weights": take(weights),
        "kintree_table": np.array(
            [[_ROOT_PARENT, *np.asarray(d.parents)[1:nj]], list(range(nj))], dtype=np.int64
        ),
        "f": position[np.asarray(d.faces)].astype(np.uint32),
    }
    path = Path(path)
    path.write_bytes(pickle.dumps(raw, protocol=2))
    return OfficialLike(path, position, frame)


def write_smal_data_like(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Write a SMAL-release-style data file (``cluster_means`` (C,S), ``cluster_cov`` C x (S,S))
    holding the built-in quadruped's shipped families as single Gaussians (each mixture's
    mean and covariance), in the official family order (cat, dog, horse, cow). Returns them."""
    prior = default_shape_prior("demr_quadruped_v1", dtype=torch.float64)
    assert prior.class_names == ["cat", "dog", "horse", "cow"], prior.class_names
    means, covs = prior._moments()
    raw = {"cluster_means": means, "cluster_cov": [c for c in covs]}
    Path(path).write_bytes(pickle.dumps(raw, protocol=2))
    return means, covs


def main(argv: list[str] | None = None) -> int:
    """``python -m tests.official_like DIR``: write the stand-ins (SMPL, SMALST 35-joint with
    its data file, SMAL CVPR2017 33-joint with its data file) into DIR, e.g. for
    ``bench/bench_fit.py --human-model DIR/SMPL_NEUTRAL.pkl --quadruped-model
    DIR/my_smpl_00781_4_all.pkl``."""
    import argparse

    ap = argparse.ArgumentParser(prog="python -m tests.official_like", description=main.__doc__)
    ap.add_argument("folder")
    folder = Path(ap.parse_args(argv).folder)
    folder.mkdir(parents=True, exist_ok=True)
    write_official_like("smpl", folder / "SMPL_NEUTRAL.pkl")
    write_official_like("smal", folder / "my_smpl_00781_4_all.pkl")
    write_smal_data_like(folder / "my_smpl_data_00781_4_all.pkl")
    write_official_like("smal", folder / "smal_CVPR2017.pkl", smal_joints=33)
    write_smal_data_like(folder / "smal_CVPR2017_data.pkl")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
