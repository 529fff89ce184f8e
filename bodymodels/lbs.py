"""Linear blend skinning as pure functions — the one LBS path of every DeMR body model.

Shapes: ``B`` batch, ``V`` vertices, ``J`` joints, ``S`` shape components, ``K`` keypoints.
All coordinates are metres in the model's body frame (+Y up, facing +Z, subject's left +X)
unless a global transform has been applied. Every function is differentiable in its tensor
inputs and works in float32 and float64.
"""

from __future__ import annotations

from functools import lru_cache

import torch

__all__ = [
    "blend_shapes",
    "pose_features",
    "regress_joints",
    "forward_kinematics",
    "kinematic_levels",
    "skin",
    "lbs",
]


def blend_shapes(betas: torch.Tensor, shapedirs: torch.Tensor) -> torch.Tensor:
    """Shape offsets.

    Args:
        betas: (B,S') shape coefficients; ``S' <= S`` uses the first ``S'`` components.
        shapedirs: (V,3,S) metres per unit coefficient.

    Returns:
        (B,V,3) vertex offsets, metres.
    """
    s = betas.shape[-1]
    if s > shapedirs.shape[-1]:
        raise ValueError(f"betas have {s} components but the model has {shapedirs.shape[-1]}")
    return torch.einsum("bs,vcs->bvc", betas, shapedirs[..., :s])


def pose_features(rotmats: torch.Tensor) -> torch.Tensor:
    """SMPL pose-corrective features ``(R_j - I)`` for joints 1..J-1, flattened.

    Args:
        rotmats: (B,J,3,3) local joint rotations.

    Returns:
        (B, 9(J-1)) features, row-major per joint.
    """
    eye = torch.eye(3, dtype=rotmats.dtype, device=rotmats.device)
    return (rotmats[:, 1:] - eye).reshape(rotmats.shape[0], -1)


def regress_joints(vertices: torch.Tensor, j_regressor: torch.Tensor) -> torch.Tensor:
    """Joints as linear combinations of vertices.

    Args:
        vertices: (B,V,3).
        j_regressor: (J,V) dense or sparse COO/CSR tensor.

    Returns:
        (B,J,3).
    """
    if j_regressor.is_sparse or j_regressor.layout == torch.sparse_csr:
        b, v, _ = vertices.shape
        flat = vertices.permute(1, 0, 2).reshape(v, b * 3)
        out = torch.sparse.mm(j_regressor, flat)
        return out.reshape(-1, b, 3).permute(1, 0, 2)
    return torch.einsum("jv,bvc->bjc", j_regressor, vertices)


def kinematic_levels(parents: tuple[int, ...]) -> list[tuple[list[int], list[int]]]:
    """Group joints by depth in the tree: ``[(joints, their parents), ...]`` from the root down.

    Joints of one level are independent given the level above, so forward kinematics runs one
    batched step per level instead of one per joint.
    """
    return _levels(tuple(int(p) for p in parents))


@lru_cache(maxsize=64)
def _levels(parents: tuple[int, ...]) -> list[tuple[list[int], list[int]]]:
    depth = [0] * len(parents)
    for j in range(1, len(parents)):
        depth[j] = depth[parents[j]] + 1
    out = []
    for d in range(1, max(depth, default=0) + 1):
        js = [j for j in range(len(parents)) if depth[j] == d]
        out.append((js, [parents[j] for j in js]))
    return out


#: Problems (batch x joints) up to which forward kinematics uses pointer jumping: few large
#: steps win while per-operation overhead dominates; level by level does less arithmetic.
JUMP_MAX_ELEMENTS = 4096


@lru_cache(maxsize=64)
def _jump_plan(parents: tuple[int, ...]) -> tuple[tuple[int, ...], ...]:
    """Ancestor index per joint for each pointer-jumping step; index ``J`` is the identity."""
    j = len(parents)
    depth = [0] * j
    for k in range(1, j):
        depth[k] = depth[parents[k]] + 1
    anc = [j if p < 0 else p for p in parents] + [j]
    plan = []
    reach = 1  # every joint holds its transform relative to its ancestor `reach` levels up
    while reach <= max(depth, default=0):
        plan.append(tuple(anc))
        anc = [anc[a] for a in anc]
        reach *= 2
    return tuple(plan)


@lru_cache(maxsize=64)
def _jump_index(parents: tuple[int, ...], device: torch.device) -> tuple[torch.Tensor, ...]:
    """:func:`_jump_plan` as index tensors on ``device`` (built once per tree and device)."""
    return tuple(torch.tensor(anc, device=device) for anc in _jump_plan(parents))


def forward_kinematics(
    rotmats: torch.Tensor,
    rest_joints: torch.Tensor,
    parents: list[int] | torch.Tensor,
    method: str = "auto",
    homogeneous: bool = True,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Compose local joint rotations along the kinematic tree.

    Args:
        rotmats: (B,J,3,3) rotation of each joint relative to its parent (joint 0: global).
        rest_joints: (B,J,3) joint locations in the rest pose, metres.
        parents: (J,) parent index per joint, ``parents[0] == -1`` and ``parents[j] < j``.
        method: ``"levels"`` (one batched step per tree level), ``"jump"`` (pointer jumping:
            every joint composes with its ancestor ``2^k`` levels up, ``ceil(log2(depth+1))``
            steps) or ``"auto"`` (jumping for small batches, see ``JUMP_MAX_ELEMENTS``). The
            results agree to floating-point rounding.
        homogeneous: return 4x4 transforms (True) or only their top (B,J,3,4) rows, which
            is all skinning needs and saves building the constant bottom row.

    Returns:
        posed_joints: (B,J,3) joint locations after posing.
        rel_transforms: (B,J,4,4) transforms mapping rest-pose points to posed points for
            each joint's rigid part (``G_j · G_j(rest)^{-1}``), as used by skinning;
            (B,J,3,4) with ``homogeneous=False``.
    """
    parents = [int(p) for p in (parents.tolist() if torch.is_tensor(parents) else parents)]
    b, j = rest_joints.shape[:2]
    if method == "auto":
        method = "jump" if b * j <= JUMP_MAX_ELEMENTS else "levels"
    rel = torch.cat([rest_joints[:, :1], rest_joints[:, 1:] - rest_joints[:, parents[1:]]], 1)
    if method == "jump":
        eye = torch.eye(3, dtype=rotmats.dtype, device=rotmats.device).expand(b, 1, 3, 3)
        world_r = torch.cat([rotmats, eye], dim=1)
        world_t = torch.cat([rel, rel.new_zeros(b, 1, 3)], dim=1)
        for idx in _jump_index(tuple(parents), rotmats.device):
            ar, at = world_r[:, idx], world_t[:, idx]
            world_t = (ar @ world_t[..., None])[..., 0] + at
            world_r = ar @ world_r
        world_r, world_t = world_r[:, :j], world_t[:, :j]
    elif method == "levels":
        world_r = rotmats.new_empty(b, j, 3, 3)
        world_t = rest_joints.new_empty(b, j, 3)
        world_r[:, 0] = rotmats[:, 0]
        world_t[:, 0] = rest_joints[:, 0]
        for js, ps in kinematic_levels(tuple(parents)):
            pr = world_r[:, ps]
            world_r[:, js] = pr @ rotmats[:, js]
            world_t[:, js] = (pr @ rel[:, js, :, None])[..., 0] + world_t[:, ps]
    else:
        raise ValueError(f"method must be 'auto', 'jump' or 'levels', not {method!r}")
    # the transform acting on rest-pose coordinates: x -> R_w x + (t_w - R_w j_rest)
    offset = world_t - (world_r @ rest_joints[..., None])[..., 0]
    top = torch.cat([world_r, offset[..., None]], dim=-1)
    if not homogeneous:
        return world_t, top
    bottom = top.new_tensor([0.0, 0.0, 0.0, 1.0]).expand(b, j, 1, 4)
    return world_t, torch.cat([top, bottom], dim=-2)


def skin(
    vertices: torch.Tensor, weights: torch.Tensor, rel_transforms: torch.Tensor
) -> torch.Tensor:
    """Linear blend skinning of rest-pose vertices.

    Args:
        vertices: (B,V,3) rest-pose (shaped, pose-corrected) vertices.
        weights: (V,J) skinning weights, rows summing to 1.
        rel_transforms: (B,J,4,4) from :func:`forward_kinematics`.

    Returns:
        (B,V,3) posed vertices.
    """
    t = torch.einsum("vj,bjmn->bvmn", weights, rel_transforms[:, :, :3, :])  # (B,V,3,4)
    return torch.einsum("bvmn,bvn->bvm", t[..., :3], vertices) + t[..., 3]


def lbs(
    betas: torch.Tensor,
    rotmats: torch.Tensor,
    v_template: torch.Tensor,
    shapedirs: torch.Tensor,
    j_regressor: torch.Tensor | None,
    weights: torch.Tensor,
    parents: list[int] | torch.Tensor,
    posedirs: torch.Tensor | None = None,
    rest_joints: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Full SMPL-style body: shape blend, joint regression, pose correctives, FK, skinning.

    Args:
        betas: (B,S') shape coefficients.
        rotmats: (B,J,3,3) local joint rotations (joint 0 = global orientation).
        v_template: (V,3) template vertices, metres.
        shapedirs: (V,3,S) shape basis.
        j_regressor: (J,V) joint regressor (dense or sparse).
        weights: (V,J) skinning weights.
        parents: (J,) kinematic tree.
        posedirs: optional (V,3,9(J-1)) pose-corrective basis.
        rest_joints: optional (B,J,3) shaped rest joints; when given, ``j_regressor`` is unused
            and the vertex arrays may be any subset of the mesh (rows of ``v_template``,
            ``shapedirs``, ``weights``, ``posedirs`` taken together).

    Returns:
        vertices: (B,V,3) posed vertices (no translation applied).
        joints: (B,J,3) posed joints.
    """
    v_shaped = v_template[None] + blend_shapes(betas, shapedirs)
    if rest_joints is None:
        rest_joints = regress_joints(v_shaped, j_regressor)
    if posedirs is not None:
        v_shaped = v_shaped + torch.einsum("bp,vcp->bvc", pose_features(rotmats), posedirs)
    joints, rel = forward_kinematics(rotmats, rest_joints, parents)
    return skin(v_shaped, weights, rel), joints
