"""Discrete alternatives the prior and the image decide between: limb depth flips and postures.

Keypoints fix where a joint projects, not how far along its camera ray it lies, so a bone seen
in the image is ambiguous between two poses: the child joint in front of or behind the sphere's
centre (a forearm pointing towards or away from the camera, a shin bent towards or away from
it), both with exactly the same 2D joints. A local optimiser started on one side never crosses
to the other. :func:`limb_flip_candidates` builds, for each limb chain (shoulder–elbow–wrist,
hip–knee–ankle), the alternatives that move the middle and/or end joint to the other
intersection of its own camera ray with the sphere of its bone length about its parent joint
(exact under perspective; the bone turns by the smallest rotation that does it, so its twist
is kept), and :func:`choose_greedy` keeps, group by group, the alternative with the lowest
objective — the prior's and the joint limits' say, since the keypoints barely differ.

Quadrupeds: a sitting dog seen from the front and a standing dog seen end-on project alike, and
a fit started standing stays standing. :class:`Posture` is a start (root tilt and body pose,
e.g. ``priors.postures.posture_clusters``); :func:`posture_starts` crosses postures with the
yaw hypotheses, and :func:`prune_starts` keeps each posture's best yaws after the rigid stage.

Frames: the camera frame (+X right, +Y down, +Z forward, metres) for joints; local rotations
(N,J,3,3) in the model's native joint frames with the root (joint 0) in the camera frame, as
:meth:`fitting.state.FitState.rotations` gives them.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch

from bodymodels.model import BodyModel
from bodymodels.rotations import axis_angle_to_matrix, matrix_to_axis_angle

__all__ = [
    "LIMB_BONES",
    "LimbChain",
    "Posture",
    "choose_greedy",
    "default_postures",
    "posture_classes",
    "global_rotations",
    "limb_chains",
    "limb_flip_candidates",
    "posture_exclusion",
    "posture_runner_up",
    "posture_starts",
    "prune_starts",
    "rotation_between",
]

log = logging.getLogger(__name__)

#: Posture clusters of ``priors.postures.posture_clusters`` started beside the yaw hypotheses
#: by default ("stand" is left out: the yaw hypotheses start from the rest pose, standing).
DEFAULT_POSTURES = ("sit", "lie", "lie_lateral")
#: Posture-library entries also started by default (``ClassSettings.head_turn_starts``):
#: standing with the head turned 55 deg to either side (neck 35 + head 20), as a dog looks
#: back at the camera. They count as the stand posture when postures compete
#: (:func:`posture_classes`).
HEAD_TURN_STARTS = ("stand_head_left", "stand_head_right")

#: Bone types a limb flip can act on: the upper (first) or lower (second) bone of a chain.
LIMB_BONES = ("upper_arm", "forearm", "thigh", "shin")

#: Joint names of the human limb chains (SMPL-24 naming, also the built-in human's):
#: (kind, upper-bone joint, middle joint, end joint).
_HUMAN_CHAINS = (
    ("arm", "left_shoulder", "left_elbow", "left_wrist"),
    ("arm", "right_shoulder", "right_elbow", "right_wrist"),
    ("leg", "left_hip", "left_knee", "left_ankle"),
    ("leg", "right_hip", "right_knee", "right_ankle"),
)
_BONE_OF = {"arm": ("upper_arm", "forearm"), "leg": ("thigh", "shin")}
_PARALLEL_EPS = 1e-9  # |u x v| below this: u and v are (anti)parallel


@dataclass(frozen=True)
class LimbChain:
    """Three joints ``a -> b -> c`` of a limb (e.g. shoulder, elbow, wrist).

    ``a``'s local rotation places ``b`` (the upper bone), ``b``'s places ``c`` (the lower one).
    ``upper``/``lower`` name the bone types (:data:`LIMB_BONES`).
    """

    name: str
    a: int
    b: int
    c: int
    upper: str
    lower: str


@dataclass(frozen=True)
class Posture:
    """A posture start of the fitter.

    Attributes:
        name: e.g. ``"sit"``; recorded as ``FitQuality.posture`` when its start wins.
        root: (3,3) rotation of the body relative to upright standing, in the DeMR body frame
            (+X subject's left, +Y up, +Z forward), applied before the yaw hypothesis.
        pose: (J,3) local axis-angle of every joint, radians, in the model's joint frames; row
            0 (the root) is ignored (``root`` gives it).
    """

    name: str
    root: torch.Tensor
    pose: torch.Tensor


def default_postures(
    model: BodyModel, family: str = "dog", head_turns: bool = True
) -> list[Posture]:
    """The default posture starts of ``model``: for quadrupeds of the SMAL tree the
    :data:`DEFAULT_POSTURES` clusters of ``priors.postures.posture_clusters`` and, with
    ``head_turns``, the :data:`HEAD_TURN_STARTS` library entries (named ``"stand"``), in the
    model's joint frames; none for other bodies, or where ``priors.postures`` is not
    installed."""
    if model.body_class != "quadruped" or model.kind != "smal":
        return []
    try:
        from priors.postures import library_postures, posture_clusters
    except ModuleNotFoundError as exc:  # the posture library ships with priors.postures
        log.info("no posture starts: %s", exc)
        return []
    out = [p for p in posture_clusters(model, family) if p.name in DEFAULT_POSTURES]
    if head_turns:
        out += library_postures(model, HEAD_TURN_STARTS, family)
    return out


def posture_classes(postures: Sequence, rest: str = "stand") -> torch.Tensor:
    """(P+1,) long: the posture class of start group 0 (the yaw hypotheses, from the rest
    pose: ``rest``) and of each posture start (groups 1..P). Starts of one name share a class,
    so head-turned stand starts compete as the stand posture: the winner and the runner-up
    (:func:`posture_exclusion`, :func:`posture_runner_up`) are different postures."""
    names = [rest, *(p.name for p in postures)]
    first = {n: i for i, n in reversed(list(enumerate(names)))}
    return torch.tensor([first[n] for n in names], dtype=torch.long)


def limb_chains(model: BodyModel, bones: Sequence[str]) -> list[LimbChain]:
    """The model's limb chains (by SMPL joint names; none for a model without them) whose
    upper or lower bone type is in ``bones``. Unknown bone types are an error."""
    unknown = set(bones) - set(LIMB_BONES)
    if unknown:
        raise ValueError(f"unknown limb bone types {sorted(unknown)}; choose from {LIMB_BONES}")
    names = list(model.joint_names)
    out = []
    for kind, a, b, c in _HUMAN_CHAINS:
        if not {a, b, c} <= set(names):
            continue
        upper, lower = _BONE_OF[kind]
        if upper in bones or lower in bones:
            side = a.split("_", 1)[0]  # "left" / "right"
            idx = (names.index(a), names.index(b), names.index(c))
            out.append(LimbChain(f"{side}_{kind}", *idx, upper, lower))
    return out


def rotation_between(u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """(N,3,3) the smallest rotation taking the directions of ``u`` (N,3) to those of ``v``
    (N,3) (any lengths; for opposite directions a half turn about an axis perpendicular to
    ``u``)."""
    u = u / u.norm(dim=-1, keepdim=True)
    v = v / v.norm(dim=-1, keepdim=True)
    axis = torch.cross(u, v, dim=-1)
    s, c = axis.norm(dim=-1), (u * v).sum(-1)
    # a perpendicular axis for the antiparallel case: u x (the basis vector least along u)
    basis = torch.eye(3, dtype=u.dtype, device=u.device)[u.abs().argmin(-1)]
    perp = torch.cross(u, basis, dim=-1)
    perp = perp / perp.norm(dim=-1, keepdim=True)
    unit = torch.where(
        (s > _PARALLEL_EPS)[:, None], axis / s.clamp_min(_PARALLEL_EPS)[:, None], perp
    )
    return axis_angle_to_matrix(unit * torch.atan2(s, c)[:, None])


def global_rotations(rotmats: torch.Tensor, parents: Sequence[int], frame: torch.Tensor):
    """(N,J,3,3) world (camera-frame) rotation of every joint from local ``rotmats``
    (N,J,3,3), the root's composed with the model's native-frame rotation ``frame`` (3,3)."""
    g = [rotmats[:, 0] @ frame.to(rotmats)]
    for j in range(1, len(parents)):
        g.append(g[parents[j]] @ rotmats[:, j])
    return torch.stack(g, 1)


def _other_root(point: torch.Tensor, centre: torch.Tensor, length: torch.Tensor, side):
    """Points on the camera rays of ``point`` (N,3) at distance ``length`` (N,) from ``centre``
    (N,3): ``side`` (N,) +1 the far intersection, -1 the near one (the ray's closest point to
    the centre where the ray misses the sphere)."""
    d = point / point.norm(dim=-1, keepdim=True)
    m = (d * centre).sum(-1)
    disc = m * m - (centre * centre).sum(-1) + length * length
    return (m + side * disc.clamp_min(0).sqrt())[:, None] * d


def _side(point: torch.Tensor, centre: torch.Tensor) -> torch.Tensor:
    """(N,) +1 where ``point`` (N,3) lies beyond the foot of ``centre`` (N,3) on its ray."""
    d = point / point.norm(dim=-1, keepdim=True)
    return torch.where(point.norm(dim=-1) >= (d * centre).sum(-1), 1.0, -1.0).to(point)


def flip_chain(
    rotmats: torch.Tensor,
    glob: torch.Tensor,
    joints: torch.Tensor,
    parents: Sequence[int],
    chain: LimbChain,
    flip_upper: bool,
    flip_lower: bool,
) -> torch.Tensor:
    """Local rotations (N,J,3,3) with ``chain``'s middle and end joints moved along their
    camera rays (2D unchanged): the middle joint to the other side of the upper bone's sphere
    if ``flip_upper``, the end joint to the other side of the lower bone's (about the moved
    middle joint) if ``flip_lower``, else to the same side it was on. The end joint's world
    orientation stays, so its descendants (hand, foot) move with it without turning.

    Args:
        rotmats: (N,J,3,3) local rotations (root in the camera frame).
        glob: (N,J,3,3) their world rotations (:func:`global_rotations`).
        joints: (N,J,3) joint positions, camera frame, metres.
        parents: the kinematic tree.
        chain: the limb.
    """
    a, b, c = chain.a, chain.b, chain.c
    pa, pb, pc = joints[:, a], joints[:, b], joints[:, c]
    len_ab, len_bc = (pb - pa).norm(dim=-1), (pc - pb).norm(dim=-1)
    side_b, side_c = _side(pb, pa), _side(pc, pb)
    new_b = _other_root(pb, pa, len_ab, -side_b) if flip_upper else pb
    q1 = rotation_between(pb - pa, new_b - pa)
    new_c = _other_root(pc, new_b, len_bc, -side_c if flip_lower else side_c)
    q2 = rotation_between((q1 @ (pc - pb)[..., None])[..., 0], new_c - new_b)
    ga = q1 @ glob[:, a]
    gb = q2 @ q1 @ glob[:, b]
    out = rotmats.clone()
    out[:, a] = glob[:, parents[a]].transpose(-1, -2) @ ga
    out[:, b] = ga.transpose(-1, -2) @ gb
    out[:, c] = gb.transpose(-1, -2) @ glob[:, c]  # the hand / foot keeps its orientation
    return out


def limb_flip_candidates(
    rotmats: torch.Tensor,
    joints: torch.Tensor,
    model: BodyModel,
    chain: LimbChain,
    bones: Sequence[str],
) -> torch.Tensor:
    """(N,M,J-1,3) local axis-angle of the non-root joints for the ``M`` depth-flip
    alternatives of ``chain`` that ``bones`` allow: upper bone flipped, lower bone flipped,
    both (in that order, those enabled).

    Args:
        rotmats: (N,J,3,3) local rotations (root in the camera frame, model's joint frames).
        joints: (N,J,3) joints, camera frame, metres.
        model: the body model (tree and native frame).
        chain: the limb.
        bones: enabled bone types (:data:`LIMB_BONES`).
    """
    glob = global_rotations(rotmats, model.parents, model.frame_rotation)
    up, low = chain.upper in bones, chain.lower in bones
    states = [(True, False)] * up + [(False, True)] * low + [(True, True)] * (up and low)
    cands = [
        flip_chain(rotmats, glob, joints, model.parents, chain, fu, fl)[:, 1:] for fu, fl in states
    ]
    return matrix_to_axis_angle(torch.stack(cands, 1))


def choose_greedy(
    body_aa: torch.Tensor,
    e0: torch.Tensor,
    groups: Sequence[Callable[[torch.Tensor], torch.Tensor]],
    energy: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Greedy choice among discrete alternatives, group by group (e.g. limb by limb).

    Each group proposes ``M`` alternatives of every problem's pose; each problem takes the one
    with the lowest objective if it is below the current one, and the next group starts from
    the result.

    Args:
        body_aa: (N,J-1,3) current local axis-angle of the non-root joints.
        e0: (N,) their objective.
        groups: ``propose(body_aa (N,J-1,3)) -> (N,M,J-1,3)`` alternatives.
        energy: ``energy(body_aa (n,J-1,3), rows (n,) long) -> (n,)`` objective of problems
            ``rows`` with the given poses (everything else as is).

    Returns:
        the chosen poses (N,J-1,3), their objective (N,) and (N,G) bool: which group's
        alternative each problem took.
    """
    n = body_aa.shape[0]
    taken = torch.zeros(n, len(groups), dtype=torch.bool)
    for g, propose in enumerate(groups):
        cand = propose(body_aa)
        m = cand.shape[1]
        rows = torch.arange(n).repeat_interleave(m)
        e = energy(cand.reshape(n * m, *body_aa.shape[1:]), rows).reshape(n, m)
        e_best, best = e.min(-1)
        better = e_best < e0
        if better.any():
            idx = torch.nonzero(better).flatten()
            body_aa = body_aa.clone()
            body_aa[idx] = cand[idx, best[idx]]
            e0 = torch.where(better, e_best, e0)
            taken[idx, g] = True
    return body_aa, e0, taken


def posture_starts(
    postures: Sequence[Posture], yaws: torch.Tensor, num_joints: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Every posture at every yaw: root rotations (P*Y,3,3) ``yaw @ posture.root`` (camera
    frame) and local poses (P*Y,J-1,3), posture-major.

    Args:
        postures: the postures (:class:`Posture` or anything with ``root`` and ``pose``).
        yaws: (Y,3,3) the yaw hypotheses' root rotations (body frame -> camera frame).
        num_joints: ``J`` of the model (each posture's pose must be (J,3)).
    """
    roots, poses = [], []
    for p in postures:
        pose = torch.as_tensor(p.pose, dtype=yaws.dtype)
        if pose.shape != (num_joints, 3):
            raise ValueError(
                f"posture {p.name!r}: pose of shape {tuple(pose.shape)}, expected "
                f"({num_joints}, 3) local axis-angle"
            )
        roots.append(yaws @ torch.as_tensor(p.root, dtype=yaws.dtype))
        poses.append(pose[1:].expand(yaws.shape[0], -1, -1))
    return torch.cat(roots), torch.cat(poses)


def prune_starts(energy: torch.Tensor, group: torch.Tensor, keep: int) -> torch.Tensor:
    """(B,H') the start indices each instance keeps: every start of group 0 (the plain yaw
    hypotheses, and a learned start) and the ``keep`` lowest-``energy`` starts of each other
    group (a posture), in their original order.

    Args:
        energy: (B,H) objective of each instance's starts (e.g. after the rigid stage).
        group: (H,) long group of each start.
        keep: starts kept per other group.
    """
    cols = [torch.nonzero(group == 0).flatten().expand(energy.shape[0], -1)]
    for g in torch.unique(group[group > 0]).tolist():
        idx = torch.nonzero(group == g).flatten()
        k = min(keep, len(idx))
        best = energy[:, idx].topk(k, dim=-1, largest=False).indices
        cols.append(idx[best])
    return torch.cat(cols, 1).sort(-1).values


def _posture_scores(
    energy: torch.Tensor, mask_energy: torch.Tensor | None, group: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """(B,H) score of each problem (``energy`` plus ``mask_energy``) and (B,G) the best score
    of each posture group (+inf where an instance has none)."""
    score = energy if mask_energy is None else energy + mask_energy
    n_groups = int(group.max()) + 1
    best = torch.full((energy.shape[0], n_groups), float("inf"), dtype=score.dtype)
    return score, best.scatter_reduce(1, group, score, reduce="amin")


def posture_exclusion(
    energy: torch.Tensor, mask_energy: torch.Tensor | None, group: torch.Tensor
) -> torch.Tensor:
    """(B,H) 0 for the problems of the posture each instance goes on with, +inf for the others.

    The posture whose best problem has the lowest ``energy`` plus ``mask_energy`` wins: a
    sitting dog facing the camera and a standing dog seen end-on match the keypoints alike,
    their silhouettes less so.

    Args:
        energy: (B,H) objective (keypoints and priors) of each instance's problems.
        mask_energy: (B,H) weighted silhouette/outline energy (0 where an instance has no
            mask), or None.
        group: (B,H) long posture group of each problem.
    """
    score, best = _posture_scores(energy, mask_energy, group)
    winner = best.argmin(-1, keepdim=True)
    return torch.where(group == winner, 0.0, float("inf")).to(score)


def posture_runner_up(
    energy: torch.Tensor, mask_energy: torch.Tensor | None, group: torch.Tensor
) -> torch.Tensor:
    """(B,) the best problem of each instance's SECOND-best posture (scored as in
    :func:`posture_exclusion`), -1 where the instance has a single posture with a finite score.

    The selection stage ranks postures after a short fit; a sitting dog's sit start may still
    be behind a stand start turned end-on there and ahead once the pose has converged. Carried
    through the pose+shape stage beside the winner's problems, the runner-up can still win on
    the final objective.

    Args:
        energy: (B,H) objective of each instance's problems.
        mask_energy: (B,H) silhouette/outline energy, or None.
        group: (B,H) long posture group of each problem.
    """
    score, best = _posture_scores(energy, mask_energy, group)
    if best.shape[1] < 2:
        return torch.full((energy.shape[0],), -1, dtype=torch.long)
    second = best.topk(2, dim=-1, largest=False).indices[:, 1]
    masked = torch.where(group == second[:, None], score, torch.full_like(score, float("inf")))
    idx = masked.argmin(-1)
    ok = torch.isfinite(masked.gather(1, idx[:, None])[:, 0])
    return torch.where(ok, idx, torch.full_like(idx, -1))
