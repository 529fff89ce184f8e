"""``BodyModel``: a thin ``nn.Module`` over the pure LBS functions, for every body model."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import torch
from torch import nn

from bodymodels.data import BodyModelData
from bodymodels.layouts import get_layout
from bodymodels.lbs import forward_kinematics, lbs, pose_features
from bodymodels.rotations import to_rotation_matrix

__all__ = ["BodyModel", "BodyModelOutput"]


@dataclass
class BodyModelOutput:
    """Posed body, metres, in the frame of ``transl`` (body frame rotated by the root pose).

    Attributes:
        vertices: (B,V,3) posed, translated vertices.
        joints: (B,J,3) posed, translated joints.
        model: the model that produced it (to regress keypoints lazily).
    """

    vertices: torch.Tensor
    joints: torch.Tensor
    model: BodyModel

    def keypoints(self, layout: str) -> torch.Tensor:
        """(B,K,3) 3D keypoints of ``layout``; undefined keypoints are zero (see
        :meth:`BodyModel.keypoint_defined`)."""
        return self.model.regress_keypoints(self.vertices, self.joints, layout)


class BodyModel(nn.Module):
    """Parametric body (SMPL, SMAL, or a built-in model) in one LBS implementation.

    Args:
        data: the model record.
        dtype: float32 or float64 buffers.
    """

    def __init__(self, data: BodyModelData, dtype: torch.dtype = torch.float32) -> None:
        super().__init__()
        self.data = data
        self.name = data.name
        self.kind = data.kind
        self.body_class = data.body_class
        self.joint_names = list(data.joint_names)
        self.parents = [int(p) for p in data.parents]

        def buf(name: str, arr: np.ndarray) -> None:
            self.register_buffer(
                name, torch.as_tensor(np.asarray(arr), dtype=dtype), persistent=False
            )

        buf("v_template", data.v_template)
        buf("shapedirs", data.shapedirs)
        buf("weights", data.weights)
        jreg = data.j_regressor.toarray() if sp.issparse(data.j_regressor) else data.j_regressor
        buf("j_regressor", jreg)
        # joints are linear in betas: J(beta) = J_reg v_template + (J_reg shapedirs) beta
        buf("j_template", jreg @ np.asarray(data.v_template, dtype=np.float64))
        buf("j_shapedirs", np.einsum("jv,vcs->jcs", jreg, np.asarray(data.shapedirs, np.float64)))
        if data.posedirs is not None:
            buf("posedirs", data.posedirs)
        else:
            self.posedirs = None
        frame = np.eye(3) if data.frame_rotation is None else np.asarray(data.frame_rotation)
        self._has_frame = not np.allclose(frame, np.eye(3))
        buf("frame_rotation", frame)
        self.register_buffer(
            "faces", torch.as_tensor(data.faces, dtype=torch.long), persistent=False
        )
        self._kp_layouts = sorted(data.keypoint_regressors)
        for lay, (jw, vw) in data.keypoint_regressors.items():
            buf(f"kp_{lay}_jw", jw)
            vw_t = torch.as_tensor(np.asarray(vw), dtype=dtype)
            self.register_buffer(f"kp_{lay}_vw", vw_t, persistent=False)
            self._register_keypoint_pairs(lay, np.asarray(vw, dtype=np.float64), data)

    def _register_keypoint_pairs(self, lay: str, vw: np.ndarray, data: BodyModelData) -> None:
        """Precompute the fast keypoint path of one layout ("keypoint-space skinning").

        A surface keypoint ``k = Σ_v w_kv x'_v`` of skinned vertices
        ``x'_v = Σ_j W_vj (R_j x_v + o_j)`` is ``Σ_j R_j M_kj + A_kj o_j`` with
        ``A_kj = Σ_v w_kv W_vj`` and ``M_kj = Σ_v w_kv W_vj x_v``, and ``M_kj`` is linear in the
        betas (and in the pose features when the model has pose correctives). Only the (k, j)
        pairs where some vertex of keypoint ``k`` is skinned to joint ``j`` are kept, so a
        keypoint costs a few 3x3 products instead of skinning its vertices. Exact: no
        approximation beyond floating point.
        """
        dtype = self.v_template.dtype
        w = np.asarray(data.weights, dtype=np.float64)  # (V,J)
        vids = np.flatnonzero(np.abs(vw).sum(0) > 0)
        wk = vw[:, vids]  # (K,V')
        ws = w[vids]  # (V',J)
        a = wk @ ws  # (K,J)
        touched = (np.abs(wk)[:, :, None] * (np.abs(ws)[None] > 0)).sum(1) > 0  # (K,J)
        kk, jj = np.nonzero(touched)
        coef = wk[kk] * ws[:, jj].T  # (P,V'): w_kv W_vj per pair
        tpl = np.asarray(data.v_template, dtype=np.float64)[vids]
        sdirs = np.asarray(data.shapedirs, dtype=np.float64)[vids]

        def buf(name: str, arr: np.ndarray, dt=dtype) -> None:
            self.register_buffer(
                f"kp_{lay}_{name}", torch.as_tensor(arr, dtype=dt), persistent=False
            )

        # homogeneous moments [M_kj; A_kj]: the 4th row is constant (shape/pose-independent)
        pad = lambda x: np.concatenate([x, np.zeros_like(x[:, :1])], axis=1)  # noqa: E731
        buf("pj", jj, torch.long)
        buf("vids", vids, torch.long)  # the vertices the layout's keypoints use
        buf("vwsub", wk)  # (K,V') their weights
        buf("pm0", np.concatenate([coef @ tpl, a[kk, jj][:, None]], axis=1))  # (P,4)
        buf("pmdirs", pad(np.einsum("pv,vcs->pcs", coef, sdirs)))  # (P,4,S)
        if data.posedirs is not None:
            pdirs = np.asarray(data.posedirs, dtype=np.float64)[vids]
            buf("pmpose", pad(np.einsum("pv,vcq->pcq", coef, pdirs)))  # (P,4,9(J-1))
        scatter = np.zeros((vw.shape[0], len(kk)))
        scatter[kk, np.arange(len(kk))] = 1.0
        buf("pscatter", scatter)  # (K,P)
        buf("rowsum", vw.sum(1))  # (K,) weight of the vertex part (translation)

    # ------------------------------------------------------------------ properties
    @property
    def num_joints(self) -> int:
        """``J``."""
        return len(self.parents)

    @property
    def num_betas(self) -> int:
        """``S``, the number of shape components."""
        return int(self.shapedirs.shape[-1])

    @property
    def num_vertices(self) -> int:
        """``V``."""
        return int(self.v_template.shape[0])

    @property
    def layouts(self) -> list[str]:
        """Keypoint layouts this model can regress."""
        return list(self._kp_layouts)

    def keypoint_defined(self, layout: str) -> torch.Tensor:
        """(K,) bool: keypoints of ``layout`` that this model defines."""
        jw, vw = self._kp_buffers(layout)
        return (jw.abs().sum(1) + vw.abs().sum(1)) > 0

    def _kp_buffers(self, layout: str) -> tuple[torch.Tensor, torch.Tensor]:
        if layout not in self._kp_layouts:
            get_layout(layout)  # raises for an unknown name
            raise KeyError(
                f"model {self.name!r} has no regressor for layout {layout!r}; "
                f"it has {self._kp_layouts}"
            )
        return getattr(self, f"kp_{layout}_jw"), getattr(self, f"kp_{layout}_vw")

    # ------------------------------------------------------------------ forward
    def forward(
        self,
        betas: torch.Tensor | None = None,
        pose: torch.Tensor | None = None,
        transl: torch.Tensor | None = None,
        batch_size: int | None = None,
        vertex_ids: torch.Tensor | None = None,
    ) -> BodyModelOutput:
        """Pose and shape the body.

        Args:
            betas: (B,S') shape coefficients, ``S' <= S``; zeros when omitted.
            pose: (B,J,3) axis-angle radians, (B,3J) flat, (B,J,6) 6D, or (B,J,3,3) matrices;
                joint 0 is the global orientation of the body frame. Identity when omitted.
            transl: (B,3) metres, added to every vertex and joint; zeros when omitted.
            batch_size: ``B`` when all of the above are omitted.
            vertex_ids: optional (V',) vertex indices: compute only these vertices (joints are
                exact either way); ``out.vertices`` is then (B,V',3).

        Returns:
            :class:`BodyModelOutput` with vertices (B,V,3) and joints (B,J,3).
        """
        betas, rotmats, transl = self._inputs(betas, pose, transl, batch_size)
        rest_joints = self.rest_joints(betas)
        sel = (lambda t: t) if vertex_ids is None else (lambda t: t[vertex_ids])
        verts, joints = lbs(
            betas, rotmats, sel(self.v_template), sel(self.shapedirs), None, sel(self.weights),
            self.parents, None if self.posedirs is None else sel(self.posedirs), rest_joints,
        )  # fmt: skip
        if transl is not None:
            verts = verts + transl[:, None]
            joints = joints + transl[:, None]
        return BodyModelOutput(verts, joints, self)

    def _inputs(self, betas, pose, transl, batch_size=None):
        """Defaults, pose conversion, frame rotation and batch checks shared by the paths."""
        ref = next((t for t in (betas, pose, transl) if t is not None), None)
        b = ref.shape[0] if ref is not None else (batch_size or 1)
        dtype, device = self.v_template.dtype, self.v_template.device
        if betas is None:
            betas = torch.zeros(b, self.num_betas, dtype=dtype, device=device)
        if pose is None:
            rotmats = torch.eye(3, dtype=dtype, device=device).expand(b, self.num_joints, 3, 3)
        else:
            rotmats = to_rotation_matrix(pose.to(dtype), self.num_joints)
        if self._has_frame:  # native rest frame -> DeMR body frame, composed into the root
            rotmats = torch.cat([(rotmats[:, :1] @ self.frame_rotation), rotmats[:, 1:]], dim=1)
        for name, t in (("betas", betas), ("pose", rotmats), ("transl", transl)):
            if t is not None and t.shape[0] != b:
                raise ValueError(f"{name} has batch size {t.shape[0]}, expected {b}")
        betas = betas.to(dtype)
        if betas.shape[-1] > self.num_betas:
            raise ValueError(
                f"betas have {betas.shape[-1]} components but the model has {self.num_betas}"
            )
        return betas, rotmats, None if transl is None else transl.to(dtype)

    def rest_joints(self, betas: torch.Tensor) -> torch.Tensor:
        """(B,S') betas -> (B,J,3) shaped rest joints (= ``J_regressor`` of the shaped mesh)."""
        s = betas.shape[-1]
        return self.j_template + torch.einsum("bs,jcs->bjc", betas, self.j_shapedirs[..., :s])

    def keypoints(
        self,
        layout: str,
        betas: torch.Tensor | None = None,
        pose: torch.Tensor | None = None,
        transl: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Fast path for keypoint-only fitting: skins only the vertices ``layout`` uses.

        Args: as :meth:`forward`.

        Returns:
            keypoints (B,K,3) and joints (B,J,3), identical to the full forward's.
        """
        jw, _ = self._kp_buffers(layout)
        get = lambda n: getattr(self, f"kp_{layout}_{n}", None)  # noqa: E731
        betas, rotmats, transl = self._inputs(betas, pose, transl)
        rest_joints = self.rest_joints(betas)
        joints, rel = forward_kinematics(rotmats, rest_joints, self.parents, homogeneous=False)
        s = betas.shape[-1]
        m = get("pm0") + torch.einsum("bs,pcs->bpc", betas, get("pmdirs")[..., :s])
        if get("pmpose") is not None:
            m = m + torch.einsum("bq,pcq->bpc", pose_features(rotmats), get("pmpose"))
        contrib = (rel[:, get("pj")] @ m[..., None])[..., 0]  # (B,P,3): T_j [M_kj; A_kj]
        kp = torch.einsum("kj,bjc->bkc", jw, joints)
        kp = kp + torch.einsum("kp,bpc->bkc", get("pscatter"), contrib)
        if transl is not None:
            joints = joints + transl[:, None]
            kp = kp + (jw.sum(1) + get("rowsum"))[:, None] * transl[:, None]
        return kp, joints

    def regress_keypoints(
        self, vertices: torch.Tensor, joints: torch.Tensor, layout: str
    ) -> torch.Tensor:
        """(B,V,3), (B,J,3) posed body -> (B,K,3) keypoints of ``layout`` (only the vertices
        the layout uses are read)."""
        jw, _ = self._kp_buffers(layout)
        vids, vw = getattr(self, f"kp_{layout}_vids"), getattr(self, f"kp_{layout}_vwsub")
        used = vertices.index_select(1, vids)
        return torch.einsum("kj,bjc->bkc", jw, joints) + torch.einsum("kv,bvc->bkc", vw, used)
