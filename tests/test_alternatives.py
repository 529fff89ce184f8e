"""Discrete alternatives: limb depth flips (exact geometry) and posture starts (recovery)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from bodymodels import BodyModel, load_model
from bodymodels.rotations import axis_angle_to_matrix
from fitting import BodyFitter, FitConfig
from fitting.alternatives import (
    LIMB_BONES,
    choose_greedy,
    global_rotations,
    limb_chains,
    limb_flip_candidates,
    posture_exclusion,
    posture_runner_up,
    posture_starts,
    prune_starts,
    rotation_between,
)
from fitting.defaults import default_priors
from fitting.fitter import yaw_hypotheses
from fitting.metrics import pa_mpvpe
from tests.posture_scenes import LIE_DEG, SIT_DEG, authored_posture, posture_scene, stand_sit_prior


@pytest.fixture(scope="module")
def human64():
    return BodyModel(load_model("builtin_human"), torch.float64)


def _scene(model, n=6, seed=0):
    gen = torch.Generator().manual_seed(seed)
    rot = axis_angle_to_matrix(torch.randn(n, model.num_joints, 3, generator=gen).double() * 0.5)
    transl = torch.tensor([0.2, -0.1, 4.0], dtype=torch.float64).expand(n, 3)
    return rot, transl, model(None, rot, transl).joints


def _proj(j):
    return j[..., :2] / j[..., 2:]


def _far_intersection_reference(point, centre, length):
    """Both ray parameters t (|t d - centre| = length, d = point/|point|) by numpy's roots."""
    d = point / np.linalg.norm(point)
    coeffs = [1.0, -2.0 * d @ centre, centre @ centre - length**2]
    return np.sort(np.roots(coeffs).real), d


def test_rotation_between_maps_directions_minimally():
    gen = torch.Generator().manual_seed(1)
    u = torch.randn(50, 3, generator=gen, dtype=torch.float64)
    v = torch.randn(50, 3, generator=gen, dtype=torch.float64) * 3
    v[0] = -u[0] * 2  # antiparallel
    v[1] = u[1]  # parallel
    r = rotation_between(u, v)
    un, vn = u / u.norm(dim=-1, keepdim=True), v / v.norm(dim=-1, keepdim=True)
    assert torch.allclose((r @ un[..., None])[..., 0], vn, atol=1e-10)
    assert torch.allclose(r.transpose(-1, -2) @ r, torch.eye(3, dtype=r.dtype).expand_as(r))
    # the smallest rotation: its angle is the angle between the directions
    angle = torch.arccos(((r.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1))
    assert torch.allclose(angle, torch.arccos((un * vn).sum(-1).clamp(-1, 1)), atol=1e-6)


def test_limb_flips_keep_projection_bone_lengths_and_match_reference(human64):
    model = human64
    rot, transl, joints = _scene(model)
    chains = limb_chains(model, LIMB_BONES)
    assert [c.name for c in chains] == ["left_arm", "right_arm", "left_leg", "right_leg"]
    assert limb_chains(model, ("forearm",))[0].upper == "upper_arm"
    with pytest.raises(ValueError, match="unknown limb bone"):
        limb_chains(model, ("tail",))
    for chain in chains:
        cand = limb_flip_candidates(rot, joints, model, chain, LIMB_BONES)  # upper, lower, both
        assert cand.shape == (rot.shape[0], 3, model.num_joints - 1, 3)
        for k, (upper, lower) in enumerate(((True, False), (False, True), (True, True))):
            r2 = torch.cat([rot[:, :1], axis_angle_to_matrix(cand[:, k])], 1)
            j2 = model(None, r2, transl).joints
            for i in range(rot.shape[0]):
                a, b, c = (joints[i, x].numpy() for x in (chain.a, chain.b, chain.c))
                nb, nc = j2[i, chain.b].numpy(), j2[i, chain.c].numpy()
                ts, d = _far_intersection_reference(b, a, np.linalg.norm(b - a))
                t_now = np.linalg.norm(b)
                t_want = ts[np.argmax(np.abs(ts - t_now))] if upper else t_now
                np.testing.assert_allclose(nb, t_want * d, atol=1e-9)
                # the end joint on its own ray at its bone length from the moved middle joint,
                # on the other side of that sphere iff the lower bone flips
                tc, dc = _far_intersection_reference(c, nb, np.linalg.norm(c - b))
                if np.iscomplexobj(np.roots([1.0, -2.0 * dc @ nb, nb @ nb - (c - b) @ (c - b)])):
                    continue  # the ray misses the sphere: no exact alternative
                was_far = np.linalg.norm(c) >= dc @ b
                far = was_far != lower
                np.testing.assert_allclose(nc, (tc[1] if far else tc[0]) * dc, atol=1e-9)
            # the projections of the chain's joints and every other joint outside it stay
            moved = {chain.b, chain.c} | {
                j for j in range(model.num_joints) if _descends(model.parents, j, chain.c)
            }
            keep = [j for j in range(model.num_joints) if j not in moved]
            assert torch.allclose(j2[:, keep], joints[:, keep], atol=1e-12)
            for x in (chain.a, chain.b):
                assert torch.allclose(_proj(j2[:, x]), _proj(joints[:, x]), atol=1e-12)
            # bone lengths unchanged; the end joint's world orientation unchanged
            g1 = global_rotations(rot, model.parents, model.frame_rotation)
            g2 = global_rotations(r2, model.parents, model.frame_rotation)
            assert torch.allclose(g2[:, chain.c], g1[:, chain.c], atol=1e-10)
            for p, q in ((chain.a, chain.b), (chain.b, chain.c)):
                lp = (j2[:, q] - j2[:, p]).norm(dim=-1)
                assert torch.allclose(lp, (joints[:, q] - joints[:, p]).norm(dim=-1))


def _descends(parents, j, ancestor):
    while j >= 0:
        if parents[j] == ancestor:
            return True
        j = parents[j]
    return False


def test_lower_flip_twice_is_identity(human64):
    model = human64
    rot, transl, joints = _scene(model, seed=3)
    chain = limb_chains(model, ("shin",))[0]
    once = limb_flip_candidates(rot, joints, model, chain, ("shin",))[:, 0]
    r1 = torch.cat([rot[:, :1], axis_angle_to_matrix(once)], 1)
    twice = limb_flip_candidates(r1, model(None, r1, transl).joints, model, chain, ("shin",))
    r2 = torch.cat([rot[:, :1], axis_angle_to_matrix(twice[:, 0])], 1)
    assert torch.allclose(r2, rot, atol=1e-9)


def test_choose_greedy_takes_only_improvements_group_by_group():
    x = torch.tensor([[[1.0, 0, 0]], [[2.0, 0, 0]], [[0.1, 0, 0]]])  # (N=3,J-1=1,3)

    def energy(body, rows):
        return body[:, 0, 0].abs()

    groups = [
        lambda b: torch.stack([b * 0.5, b * 3.0], 1),  # halving helps every row
        lambda b: torch.stack([b - 0.25], 1),  # helps rows 0, 1; row 2 would go to |-0.2|
    ]
    e0 = x[:, 0, 0].abs()
    body, e, taken = choose_greedy(x, e0, groups, energy)
    np.testing.assert_allclose(body[:, 0, 0].numpy(), [0.25, 0.75, 0.05])
    np.testing.assert_allclose(e.numpy(), [0.25, 0.75, 0.05])
    assert taken.tolist() == [[True, True], [True, True], [True, False]]


def test_prune_starts_and_posture_exclusion():
    group = torch.tensor([0, 0, 1, 1, 1, 2, 2, 2])
    energy = torch.tensor([[5.0, 4, 3, 1, 2, 9, 7, 8]])
    keep = prune_starts(energy, group, 2)
    assert keep.tolist() == [[0, 1, 3, 4, 6, 7]]
    e = torch.tensor([[1.0, 2.0, 0.5, 3.0], [1.0, 2.0, 0.5, 3.0]])
    g = torch.tensor([[0, 0, 1, 1], [0, 0, 1, 1]])
    mask = torch.tensor([[0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
    ex = posture_exclusion(e, mask, g)
    assert ex[0].tolist() == [float("inf"), float("inf"), 0.0, 0.0]  # posture 1 best: 0.5
    assert ex[1].tolist() == [0.0, 0.0, float("inf"), float("inf")]  # the mask decides


def test_posture_runner_up_is_the_best_problem_of_the_second_best_posture():
    e = torch.tensor([[1.0, 2.0, 0.5, 3.0, 4.0], [1.0, 2.0, 0.5, 3.0, 4.0]])
    g = torch.tensor([[0, 0, 1, 1, 2], [0, 0, 1, 1, 2]])
    mask = torch.tensor([[0.0, 0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0, -3.9]])
    # row 0: posture 1 wins (0.5), posture 0 second (its best: problem 0)
    # row 1: the mask makes posture 2 win (0.1), posture 1 second (problem 2)
    assert posture_runner_up(e, mask, g).tolist() == [0, 2]
    assert posture_runner_up(e, None, g).tolist() == [0, 0]
    one = torch.zeros_like(g)
    assert posture_runner_up(e, None, one).tolist() == [-1, -1]  # a single posture
    inf = e.clone()
    inf[:, 2:] = float("inf")  # only posture 0 has a finite score
    assert posture_runner_up(inf, None, g).tolist() == [-1, -1]


def test_the_runner_up_posture_goes_through_the_pose_stage():
    """With posture starts, the pose+shape stage fits one more problem per instance when the
    runner-up posture is carried on, and none when it is off."""
    from fitting.synthetic import make_synthetic
    from tests.conftest import fast_fit_config

    model = BodyModel(load_model("builtin_quadruped"), torch.float32)
    shape_prior, limits = default_priors(model)
    sit = authored_posture(model, "sit", SIT_DEG)
    lie = authored_posture(model, "lie", LIE_DEG)
    cfg = fast_fit_config(3, 5, yaw_hypotheses=4, silhouette_iterations=0, select_iterations=3)
    syn = make_synthetic(model, "stanford_extra24", 2, seed=2, masks=False, limits=limits)
    rows = {}
    for on in (True, False):
        quad = dataclasses.replace(cfg.quadruped, posture_runner_up=on)
        c = dataclasses.replace(cfg, quadruped=quad)
        fitter = BodyFitter(model, c, shape_prior, limits, postures=[sit, lie])
        seen = []
        orig = fitter._optimise

        def spy(st, tg, names, lr, iters, *a, _orig=orig, _seen=seen, **k):
            _seen.append((st.x.shape[0], iters))
            return _orig(st, tg, names, lr, iters, *a, **k)

        fitter._optimise = spy
        out = fitter.fit(syn.obs)
        assert all(q.status == "ok" for q in out.quality)
        rows[on] = [n for n, it in seen if it == c.quadruped.pose_iterations]
    assert len(rows[True]) == len(rows[False]) == 1
    assert rows[True][0] == rows[False][0] + 2  # one more problem for each of 2 instances


def test_posture_starts_compose_yaw_and_posture():
    model = BodyModel(load_model("builtin_quadruped"), torch.float64)
    sit = authored_posture(model, "sit", SIT_DEG)
    yaws = yaw_hypotheses(4, torch.float64)
    roots, body = posture_starts([sit], yaws, model.num_joints)
    assert torch.allclose(roots, yaws @ sit.root)
    assert torch.allclose(body, sit.pose[1:].expand(4, -1, -1))
    with pytest.raises(ValueError, match="expected"):
        posture_starts([dataclasses.replace(sit, pose=sit.pose[:5])], yaws, model.num_joints)


def test_posture_starts_recover_sitting_dog_from_its_render():
    """A sitting dog seen from the front (10° from above), keypoints and mask: with the sit/lie
    posture starts the fit sits and lands near the truth; with the yaw hypotheses only it stays
    a standing dog and is further off. The pose prior is a stand/sit leg mixture (a posture
    prior's stand-in: the L2 prior charges any sitting pose more than a standing one)."""
    torch.set_num_threads(1)
    model = BodyModel(load_model("builtin_quadruped"), torch.float32)
    shape_prior, limits = default_priors(model)
    sit = authored_posture(model, "sit", SIT_DEG)
    lie = authored_posture(model, "lie", LIE_DEG)
    syn = posture_scene(model, sit, 0.0, seed=3)
    with torch.no_grad():
        rest = model(torch.zeros(1, model.num_betas)).vertices
    length = float(rest[..., 2].amax() - rest[..., 2].amin())
    prior = stand_sit_prior(model, sit)
    errors, names = [], []
    for starts in ([sit, lie], ()):
        fitter = BodyFitter(model, FitConfig(), shape_prior, limits, prior, postures=starts)
        out = fitter.fit(syn.obs)
        p = out.params
        with torch.no_grad():
            v = model(p.betas.float(), p.pose.float(), p.transl.float()).vertices
        errors.append(float(pa_mpvpe(v.double(), syn.vertices)[0]) / length * 100)
        names.append(out.quality[0].posture)
    assert names == ["sit", "stand"]
    assert errors[0] < 3.5, errors  # % of body length (bench_fit's synthetic mean: 2.8%)
    assert errors[1] > errors[0] + 1.0, errors


def test_posture_record_names_the_winning_start():
    """With a learned start, yaw hypotheses and posture starts, the record's hypothesis index
    and posture name agree (start order: init, yaws, posture-major yaws)."""
    from fitting.synthetic import make_synthetic
    from tests.conftest import fast_fit_config

    model = BodyModel(load_model("builtin_quadruped"), torch.float32)
    shape_prior, limits = default_priors(model)
    sit = authored_posture(model, "sit", SIT_DEG)
    cfg = fast_fit_config(3, 5, yaw_hypotheses=4, silhouette_iterations=0, select_iterations=3)
    syn = make_synthetic(model, "stanford_extra24", 2, seed=2, masks=False, limits=limits)
    fitter = BodyFitter(model, cfg, shape_prior, limits, postures=[sit])
    names = ["init"] + ["stand"] * 4 + ["sit"] * 4
    out = fitter.fit(syn.obs, init=syn.truth)
    for q in out.quality:
        assert q.status == "ok" and q.posture == names[q.hypothesis]
    out = fitter.fit(syn.obs)
    assert all(q.posture == names[1:][q.hypothesis] for q in out.quality)
    off = dataclasses.replace(cfg, quadruped=dataclasses.replace(cfg.quadruped, posture_yaws=0))
    out = BodyFitter(model, off, shape_prior, limits, postures=[sit]).fit(syn.obs)
    assert all(q.posture == "stand" and q.hypothesis < 4 for q in out.quality)


def test_default_postures_only_for_smal_quadrupeds():
    from fitting.alternatives import DEFAULT_POSTURES, default_postures

    human = BodyModel(load_model("builtin_human"), torch.float32)
    assert default_postures(human) == [] and BodyFitter(human).postures == []
    quad = BodyModel(load_model("builtin_quadruped"), torch.float32)
    got = default_postures(quad)
    assert [p.name for p in got] == [*DEFAULT_POSTURES, "stand", "stand"]  # + head turns
    assert [p.name for p in default_postures(quad, head_turns=False)] == list(DEFAULT_POSTURES)
    for p in got:
        assert tuple(torch.as_tensor(p.pose).shape) == (quad.num_joints, 3)
    assert [p.name for p in BodyFitter(quad).postures] == [p.name for p in got]
    assert BodyFitter(quad, postures=()).postures == []
    cfg = FitConfig()
    cfg.quadruped = dataclasses.replace(cfg.quadruped, head_turn_starts=False)
    assert len(BodyFitter(quad, cfg).postures) == len(DEFAULT_POSTURES)


def test_head_turn_starts_turn_the_head_and_compete_as_the_stand_posture():
    """The head-turned stand starts bend the neck and head to either side by the library's
    35 + 20 deg (inside the anatomical ranges, mostly lateral bending read back in the neck's
    joint frame), with the rest of the body at rest; they share the stand posture's class, so
    the posture that goes on and the runner-up are two different postures, never two
    stands."""
    from fitting.alternatives import default_postures, posture_classes, posture_runner_up
    from priors.anatomical_limits import AnatomicalJointLimits

    quad = BodyModel(load_model("builtin_quadruped"), torch.float64)
    _, limits = default_priors(quad)
    assert isinstance(limits, AnatomicalJointLimits)
    limits = limits.double()
    starts = default_postures(quad)
    left, right = starts[-2:]
    names = quad.joint_names
    for p, sign in ((left, 1.0), (right, -1.0)):
        pose = torch.as_tensor(p.pose, dtype=torch.float64)[None]
        t = torch.rad2deg(limits.angles(pose))[0]
        assert float(limits(pose)) == 0.0  # inside every range
        turn = torch.rad2deg(pose[0].norm(dim=-1))  # rotation angle of each joint
        assert abs(float(turn[names.index("Neck")]) - 35.0) < 1e-6
        assert abs(float(turn[names.index("Head")]) - 20.0) < 1e-6
        assert sign * float(t[names.index("Neck"), 1]) > 20.0  # mostly lateral, to its side
        moved = torch.nonzero(pose[0].norm(dim=-1) > 1e-9).flatten().tolist()
        assert {names[j] for j in moved} == {"Neck", "Head"}
    cls = posture_classes(starts)
    assert cls.tolist() == [0, 1, 2, 3, 0, 0]
    # one instance: best a head-left stand (class 0), then a straight stand, then a sit
    energy = torch.tensor([[0.5, 0.9, 2.0, 3.0, 0.1]])
    group = torch.tensor([[0, 1, 2, 3, 4]])  # start groups: stand, sit, lie, lateral, head-left
    assert int(posture_runner_up(energy, None, cls[group])[0]) == 1  # the sit, not a stand
    assert int(posture_runner_up(energy, None, group)[0]) == 0  # by group: a second stand


@pytest.mark.parametrize("refine", [0, 5])
def test_limb_flips_never_raise_a_keypoint_only_fit_objective(refine):
    """Flips after the pose+shape stage (scored as flipped, or after a short refinement) are
    taken only when they lower the objective: a keypoint-only fit with them ends at most at
    the objective of the same fit without."""
    from fitting.synthetic import make_synthetic
    from tests.conftest import fast_fit_config

    model = BodyModel(load_model("builtin_human"), torch.float32)
    shape_prior, limits = default_priors(model)
    syn = make_synthetic(model, "coco17", 3, seed=5, masks=False, limits=limits)
    cfg = fast_fit_config(10, 20, silhouette_iterations=0, select_iterations=10)
    flips = dict(limb_flips=LIMB_BONES, limb_flip_stage="final", limb_flip_refine=refine)
    on = dataclasses.replace(cfg, human=dataclasses.replace(cfg.human, **flips))
    cfg = dataclasses.replace(cfg, human=dataclasses.replace(cfg.human, limb_flips=()))
    off = BodyFitter(model, cfg, shape_prior, limits).fit(syn.obs)
    with_flips = BodyFitter(model, on, shape_prior, limits).fit(syn.obs)
    for a, b in zip(off.quality, with_flips.quality, strict=True):
        assert b.loss <= a.loss + 1e-6
    with pytest.raises(ValueError, match="limb_flip_stage"):
        bad = dataclasses.replace(cfg, human=dataclasses.replace(cfg.human, limb_flip_stage="x"))
        BodyFitter(model, bad)
