"""Register a body model to meshes in its own topology (vertex-to-vertex least squares).

For each target mesh (same vertex count and order as the model), find betas, joint rotations
and translation minimising the mean squared vertex distance:

1. global rigid init: Kabsch/Procrustes rotation + translation between the model's zero-pose,
   zero-shape vertices and the target (converted to root rotation and ``transl``);
2. L-BFGS on root rotation + translation, then + betas, then + all joint rotations
   (optionally with a tiny L2 on non-root rotations);
3. Levenberg–Marquardt (damped Gauss–Newton, forward-mode Jacobian) per mesh, which converges
   where first-order steps crawl (many small joints, e.g. a tail, make the problem stiff).

Batched: meshes are registered together, one independent problem per batch row.
"""

from __future__ import annotations

import logging
import math
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from bodymodels.model import BodyModel
from bodymodels.rotations import matrix_to_axis_angle
from priors.config import RegistrationConfig

__all__ = ["RegistrationResult", "procrustes", "register_meshes", "read_mesh_vertices"]

log = logging.getLogger(__name__)


@dataclass
class RegistrationResult:
    """Fitted parameters per target mesh (numpy float64).

    Attributes:
        betas: (B,S) shape parameters.
        pose: (B,J,3) axis-angle joint rotations, radians (joint 0 = global rotation).
        transl: (B,3) translation, metres.
        rmse: (B,) root-mean-square vertex distance after fitting, metres.
    """

    betas: np.ndarray
    pose: np.ndarray
    transl: np.ndarray
    rmse: np.ndarray


def procrustes(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rigid least-squares alignment ``dst ~ R src + t`` (Kabsch; no scale, no reflection).

    Args:
        src: (V,3) source points.
        dst: (V,3) corresponding target points.

    Returns:
        (R (3,3) proper rotation, t (3,)).
    """
    cs, cd = src.mean(0), dst.mean(0)
    h = (src - cs).T @ (dst - cd)
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T))
    r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return r, cd - r @ cs


def read_mesh_vertices(path: str | Path) -> np.ndarray:
    """(V,3) float64 vertices of an ``.obj``/``.ply`` file in file order (trimesh, unprocessed)."""
    import trimesh

    mesh = trimesh.load(str(path), process=False, force="mesh")
    v = np.asarray(mesh.vertices, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
        raise ValueError(f"{path}: no vertices read")
    return v


def _lbfgs(params: list[torch.Tensor], closure_loss, steps: int) -> None:
    if steps <= 0:
        return
    opt = torch.optim.LBFGS(
        params, lr=1.0, max_iter=steps, history_size=20, line_search_fn="strong_wolfe",
        tolerance_grad=1e-12, tolerance_change=1e-15,
    )  # fmt: skip

    def closure():
        opt.zero_grad()
        loss = closure_loss()
        loss.backward()
        return loss

    opt.step(closure)


def _levenberg_marquardt(
    m: BodyModel,
    target: torch.Tensor,
    betas: torch.Tensor,
    pose: torch.Tensor,
    transl: torch.Tensor,
    cfg: RegistrationConfig,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Damped Gauss-Newton on one mesh: (S,), (J,3), (3,) -> refined (S,), (J,3), (3,).

    Residuals: vertex offsets / sqrt(V) (so the cost is the mean squared vertex distance) and
    ``sqrt(pose_reg)`` times the non-root rotations. The Jacobian comes from forward-mode AD
    (one pass per parameter, vectorised).
    """
    s, j = betas.numel(), pose.shape[0]
    scale = 1.0 / math.sqrt(target.shape[0])
    reg = math.sqrt(cfg.pose_reg)

    def unpack(p: torch.Tensor):
        return p[:s], p[s : s + 3 * j].reshape(j, 3), p[s + 3 * j :]

    def resid(p: torch.Tensor) -> torch.Tensor:
        b_, q_, t_ = unpack(p)
        v = m(b_[None], q_[None], t_[None]).vertices[0]
        r = ((v - target) * scale).reshape(-1)
        return torch.cat([r, reg * q_[1:].reshape(-1)])

    def with_aux(p: torch.Tensor):
        r = resid(p)
        return r, r

    p = torch.cat([betas, pose.reshape(-1), transl])
    lam = 1e-3
    eye = torch.eye(p.numel(), dtype=p.dtype, device=p.device)
    for _ in range(cfg.lm_steps):
        with warnings.catch_warnings():  # torch's forward-AD set-up uses deprecated jit.script
            warnings.filterwarnings(
                "ignore", "`torch.jit.script` is deprecated", DeprecationWarning
            )
            jac, r = torch.func.jacfwd(with_aux, has_aux=True)(p)
        cost = r @ r
        if cost < 1e-20:  # RMSE below 1e-10 m: converged to the precision of the data
            break
        h, g = jac.T @ jac, jac.T @ r
        improved = False
        while lam < 1e10:
            step = torch.linalg.solve(h + lam * (torch.diag(torch.diag(h)) + 1e-12 * eye), -g)
            r_new = resid(p + step)
            if r_new @ r_new < cost:
                p, lam, improved = p + step, max(lam / 3, 1e-12), True
                break
            lam *= 4
        if not improved or (cost - r_new @ r_new) <= 1e-14 * cost:
            break
    return unpack(p)


def register_meshes(
    model: BodyModel, targets: np.ndarray, config: RegistrationConfig | None = None
) -> RegistrationResult:
    """Fit ``model`` to target meshes in its topology.

    Args:
        model: the body model (its vertex order defines the correspondence).
        targets: (B,V,3) target vertices, metres, any rigid placement.
        config: iteration counts and regularisation.

    Returns:
        :class:`RegistrationResult` per target.
    """
    cfg = config or RegistrationConfig()
    targets = np.asarray(targets, dtype=np.float64)
    if targets.ndim != 3 or targets.shape[1:] != (model.num_vertices, 3):
        raise ValueError(
            f"targets must be (B,{model.num_vertices},3) in the model's topology, "
            f"got {targets.shape}"
        )
    if not np.all(np.isfinite(targets)):
        raise ValueError("target vertices contain NaN or inf")
    out = [
        _register_batch(model, targets[i : i + cfg.batch_size], cfg)
        for i in range(0, len(targets), cfg.batch_size)
    ]
    return RegistrationResult(*(np.concatenate([getattr(o, k) for o in out]) for k in
                                ("betas", "pose", "transl", "rmse")))  # fmt: skip


def _register_batch(model: BodyModel, targets: np.ndarray, cfg: RegistrationConfig):
    dtype = torch.float64 if cfg.float64 else torch.float32
    m = model if model.v_template.dtype == dtype else BodyModel(model.data, dtype=dtype)
    dev = model.v_template.device
    m = m.to(dev)
    b, j, s = len(targets), m.num_joints, m.num_betas
    with torch.no_grad():
        rest = m(batch_size=1)
    rest_v = rest.vertices[0].double().cpu().numpy()
    root0 = rest.joints[0, 0].double().cpu().numpy()
    rots, trans = [], []
    for t in targets:
        r, tr = procrustes(rest_v, t)
        rots.append(r)
        trans.append(tr + r @ root0 - root0)  # rotation about the root joint, as in FK
    tgt = torch.as_tensor(targets, dtype=dtype, device=dev)
    pose = torch.zeros(b, j, 3, dtype=dtype, device=dev)
    pose[:, 0] = matrix_to_axis_angle(torch.as_tensor(np.stack(rots), dtype=dtype, device=dev))
    root = pose[:, :1].clone().requires_grad_(True)
    body = pose[:, 1:].clone().requires_grad_(True)
    betas = torch.zeros(b, s, dtype=dtype, device=dev, requires_grad=True)
    transl = torch.as_tensor(np.stack(trans), dtype=dtype, device=dev).requires_grad_(True)

    def loss() -> torch.Tensor:
        v = m(betas, torch.cat([root, body], 1), transl).vertices
        data = ((v - tgt) ** 2).sum(-1).mean(-1).sum()
        return data + cfg.pose_reg * (body**2).sum()

    _lbfgs([root, transl], loss, cfg.rigid_steps)
    _lbfgs([root, transl, betas], loss, cfg.shape_steps)
    _lbfgs([root, body, transl, betas], loss, cfg.full_steps)
    if cfg.lm_steps > 0:
        with torch.no_grad():
            for i in range(b):
                betas[i], pose_i, transl[i] = _levenberg_marquardt(
                    m, tgt[i], betas[i], torch.cat([root[i], body[i]]), transl[i], cfg
                )
                root[i], body[i] = pose_i[:1], pose_i[1:]
    with torch.no_grad():
        v = m(betas, torch.cat([root, body], 1), transl).vertices
        rmse = ((v - tgt) ** 2).sum(-1).mean(-1).sqrt()

    def np64(t: torch.Tensor) -> np.ndarray:
        return t.detach().double().cpu().numpy()

    return RegistrationResult(
        np64(betas), np64(torch.cat([root, body], 1)), np64(transl), np64(rmse)
    )
