"""Linear blend skinning as pure functions — the one LBS path of every DeMR body model.

Shapes: ``B`` batch, ``V`` vertices, ``J`` joints, ``S`` shape components, ``K`` keypoints.
All coordinates are metres in the model's body frame (+Y up, facing +Z, subject's left +X)
unless a global transform has been applied. Every function is differentiable in its tensor
inputs and works in float32 and float64.
"""

from __future__ import annotations

from functools import lru_cache

import torch

from bodymodels.closed_form import closed_form_applies

__all__ = [
    "blend_shapes",
    "pose_features",
    "regress_joints",
    "forward_kinematics",
    "reference_forward_kinematics",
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

    The values are those of :func:`reference_forward_kinematics` bit for bit; the gradient is
    computed in closed form (:class:`_ForwardKinematics`, a handful of batched operations
    instead of an autograd graph over every composition step). Second derivatives
    (``create_graph=True``) go through the reference by autograd.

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
    parents = _tree_tuple(parents, method)
    if closed_form_applies(rotmats, rest_joints):
        world_t, top = _ForwardKinematics.apply(rotmats, rest_joints, parents, method)
    else:
        world_t, _, top = _compose(rotmats, rest_joints, parents, method)
    return world_t, _homogeneous(top) if homogeneous else top


def reference_forward_kinematics(
    rotmats: torch.Tensor,
    rest_joints: torch.Tensor,
    parents: list[int] | torch.Tensor,
    method: str = "auto",
    homogeneous: bool = True,
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`forward_kinematics` differentiated by plain autograd (the reference its closed-form
    gradient is tested against; arguments and returns as there)."""
    parents = _tree_tuple(parents, method)
    world_t, _, top = _compose(rotmats, rest_joints, parents, method)
    return world_t, _homogeneous(top) if homogeneous else top


def _tree_tuple(parents: list[int] | torch.Tensor, method: str) -> tuple[int, ...]:
    """``parents`` as a tuple of ints, after checking ``method``."""
    if method not in ("auto", "jump", "levels"):
        raise ValueError(f"method must be 'auto', 'jump' or 'levels', not {method!r}")
    return tuple(int(p) for p in (parents.tolist() if torch.is_tensor(parents) else parents))


def _homogeneous(top: torch.Tensor) -> torch.Tensor:
    """(B,J,3,4) -> (B,J,4,4) with the bottom row ``[0, 0, 0, 1]``."""
    bottom = top.new_tensor([0.0, 0.0, 0.0, 1.0]).expand(*top.shape[:2], 1, 4)
    return torch.cat([top, bottom], dim=-2)


def _compose(
    rotmats: torch.Tensor, rest_joints: torch.Tensor, parents: tuple[int, ...], method: str
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """World translations (B,J,3), world rotations (B,J,3,3) and the (B,J,3,4) skinning
    transforms ``[R_w | t_w - R_w j_rest]`` (see :func:`forward_kinematics`)."""
    b, j = rest_joints.shape[:2]
    if method == "auto":
        method = "jump" if b * j <= JUMP_MAX_ELEMENTS else "levels"
    rel = torch.cat([rest_joints[:, :1], rest_joints[:, 1:] - rest_joints[:, parents[1:]]], 1)
    if method == "jump":
        eye = torch.eye(3, dtype=rotmats.dtype, device=rotmats.device).expand(b, 1, 3, 3)
        world_r = torch.cat([rotmats, eye], dim=1)
        world_t = torch.cat([rel, rel.new_zeros(b, 1, 3)], dim=1)
        for idx in _jump_index(parents, rotmats.device):
            ar, at = world_r[:, idx], world_t[:, idx]
            world_t = (ar @ world_t[..., None])[..., 0] + at
            world_r = ar @ world_r
        world_r, world_t = world_r[:, :j], world_t[:, :j]
    else:
        world_r = rotmats.new_empty(b, j, 3, 3)
        world_t = rest_joints.new_empty(b, j, 3)
        world_r[:, 0] = rotmats[:, 0]
        world_t[:, 0] = rest_joints[:, 0]
        for js, ps in kinematic_levels(parents):
            pr = world_r[:, ps]
            world_r[:, js] = pr @ rotmats[:, js]
            world_t[:, js] = (pr @ rel[:, js, :, None])[..., 0] + world_t[:, ps]
    # the transform acting on rest-pose coordinates: x -> R_w x + (t_w - R_w j_rest)
    offset = world_t - (world_r @ rest_joints[..., None])[..., 0]
    return world_t, world_r, torch.cat([world_r, offset[..., None]], dim=-1)


#: Largest ``|R^T R - I|`` entry, in machine epsilons of the dtype, up to which the local
#: rotations count as orthonormal for the closed-form gradient (rounding of a rotation built in
#: float32 or float64 stays within a few epsilons).
ORTHONORMAL_TOL_EPS = 1000.0


@lru_cache(maxsize=64)
def _tree_matrices(
    parents: tuple[int, ...], dtype: torch.dtype, device: torch.device
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(J,J) subtree indicator ``D[j, d] = 1`` when ``d`` is ``j`` or below it, (J,J) child
    indicator ``C[p, c] = 1`` when ``parents[c] == p``, and (J,) parent index with the root's
    pointing at an appended identity (index ``J``)."""
    j = len(parents)
    sub = torch.eye(j, dtype=dtype)
    child = torch.zeros(j, j, dtype=dtype)
    for d in range(j - 1, 0, -1):  # parents[d] < d: every subtree is complete when it is read
        sub[parents[d]] += sub[d]
        child[parents[d], d] = 1.0
    par = torch.tensor([j if p < 0 else p for p in parents])
    return sub.to(device), child.to(device), par.to(device)


class _ForwardKinematics(torch.autograd.Function):
    """Forward kinematics with its gradient in closed form.

    With world rotations ``W_j``, world translations ``t_j``, local rotations ``R_j`` (``W_j =
    W_p R_j``, ``p`` the parent, ``W_p = I`` for the root) and the total gradients ``G_d`` on
    ``W_d`` and ``g_d`` on ``t_d`` (the offset output ``t - W j_rest`` folded in), perturbing
    ``R_j`` by ``δ`` moves every ``W_d`` below it by ``W_p δ W_j^T W_d`` and every ``t_d`` by
    ``W_p δ W_j^T (t_d - t_j)``, so::

        dL/dR_j   = W_p^T [ Σ_{d ⪰ j} (G_d W_d^T + g_d t_d^T) - (Σ_{d ⪰ j} g_d) t_j^T ] W_j
        dL/drel_j = W_p^T Σ_{d ⪰ j} g_d,          rel_j = j_rest,j - j_rest,p

    where ``d ⪰ j`` runs over ``j``'s subtree: one (J,J) product with the subtree indicator
    for all joints at once, instead of a graph over every composition step. This uses
    ``W_j^{-1} = W_j^T``: samples whose ``R^T R`` is further than ``ORTHONORMAL_TOL_EPS``
    machine epsilons from ``I`` (not rotations) are differentiated by the reference instead,
    sample by sample, so the others' gradients do not depend on them.
    """

    @staticmethod
    def forward(ctx, rotmats, rest_joints, parents, method):  # noqa: D102
        world_t, world_r, top = _compose(rotmats, rest_joints, parents, method)
        ctx.parents, ctx.method = parents, method
        ctx.save_for_backward(rotmats, rest_joints, world_r, world_t)
        return world_t, top

    @staticmethod
    def backward(ctx, grad_t, grad_top):  # noqa: D102
        rotmats, rest, world_r, world_t = ctx.saved_tensors
        if torch.is_grad_enabled():  # second derivatives (create_graph): the reference's
            return _reference_backward(ctx, rotmats, rest, grad_t, grad_top)
        b, j = rest.shape[:2]
        sub, child, par = _tree_matrices(ctx.parents, world_r.dtype, world_r.device)
        g_rot = grad_top[..., :3] if grad_top is not None else torch.zeros_like(world_r)
        g_off = grad_top[..., 3] if grad_top is not None else torch.zeros_like(world_t)
        g = g_off if grad_t is None else grad_t + g_off
        g_rot = g_rot - g_off[..., :, None] * rest[..., None, :]
        a = g_rot @ world_r.transpose(-1, -2) + g[..., :, None] * world_t[..., None, :]
        s = torch.einsum("jd,bdf->bjf", sub, torch.cat([a.reshape(b, j, 9), g], dim=-1))
        s_a, s_g = s[..., :9].reshape(b, j, 3, 3), s[..., 9:]
        eye = torch.eye(3, dtype=world_r.dtype, device=world_r.device).expand(b, 1, 3, 3)
        w_par_t = torch.cat([world_r, eye], dim=1)[:, par].transpose(-1, -2)  # W_p^T
        d_rot = d_rest = None
        if ctx.needs_input_grad[0]:
            d_rot = w_par_t @ (s_a - s_g[..., :, None] * world_t[..., None, :]) @ world_r
        if ctx.needs_input_grad[1]:
            g_rel = (w_par_t @ s_g[..., None])[..., 0]
            d_rel_direct = (world_r.transpose(-1, -2) @ g_off[..., None])[..., 0]
            d_rest = g_rel - torch.einsum("pc,bcx->bpx", child, g_rel) - d_rel_direct
        rows = _not_rotations(rotmats)
        if rows.numel():  # samples whose matrices are not rotations: the reference's
            sel = [None if t is None else t.index_select(0, rows) for t in (grad_t, grad_top)]
            leaves = [
                x[rows].detach().requires_grad_(need)
                for x, need in zip((rotmats, rest), ctx.needs_input_grad[:2], strict=True)
            ]
            ref = _reference_backward(ctx, *leaves, *sel)
            d_rot = None if d_rot is None else d_rot.index_copy(0, rows, ref[0])
            d_rest = None if d_rest is None else d_rest.index_copy(0, rows, ref[1])
        return d_rot, d_rest, None, None


def _not_rotations(rotmats: torch.Tensor) -> torch.Tensor:
    """(n,) the samples of (B,J,3,3) ``rotmats`` with an entry of ``R^T R - I`` beyond
    ``ORTHONORMAL_TOL_EPS`` machine epsilons."""
    gram = rotmats.transpose(-1, -2) @ rotmats
    gram = gram - torch.eye(3, dtype=gram.dtype, device=gram.device)
    tol = ORTHONORMAL_TOL_EPS * torch.finfo(rotmats.dtype).eps
    return torch.nonzero(gram.abs().flatten(1).amax(1) > tol).squeeze(1)


def _reference_backward(ctx, rotmats, rest, grad_t, grad_top):
    """Gradients of :func:`_compose` by autograd, with a graph (for second derivatives)."""
    with torch.enable_grad():
        world_t, _, top = _compose(rotmats, rest, ctx.parents, ctx.method)
        outs, grads = zip(
            *[(o, g) for o, g in ((world_t, grad_t), (top, grad_top)) if g is not None],
            strict=True,
        )
        ins = [x for x, need in zip((rotmats, rest), ctx.needs_input_grad[:2], strict=True) if need]
        got = iter(torch.autograd.grad(outs, ins, grads, create_graph=True, allow_unused=True))
    return (
        next(got) if ctx.needs_input_grad[0] else None,
        next(got) if ctx.needs_input_grad[1] else None,
        None,
        None,
    )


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
