"""Anatomical joint limits of the SMAL-35 tree (priors.anatomical_limits)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from bodymodels import BodyModel, load_model
from bodymodels.rotations import (
    axis_angle_to_euler_xyz,
    axis_angle_to_matrix,
    euler_xyz_to_matrix,
    matrix_to_axis_angle,
    matrix_to_euler_xyz,
    swing_twist,
)
from priors.anatomy import LABRADOR_GONIOMETRY
from priors.joint_limits import joint_limits_for_model
from tests.official_like import write_official_like

D = math.radians
MIRROR = torch.diag(torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64))  # body frame: x -> -x


@pytest.fixture(scope="module")
def builtin():
    model = BodyModel(load_model("builtin_quadruped"), torch.float64)
    return model, joint_limits_for_model(model, torch.float64)


def _joint_pose(lim, names, joint: str, angles_deg) -> torch.Tensor:
    """(1,J,3) pose with ``joint`` at the given joint-coordinate angles (degrees)."""
    j = names.index(joint)
    f = lim.frames[j]
    r = f @ euler_xyz_to_matrix(torch.tensor([D(a) for a in angles_deg], dtype=f.dtype)) @ f.T
    pose = torch.zeros(1, len(names), 3, dtype=torch.float64)
    pose[0, j] = matrix_to_axis_angle(r)
    return pose


def test_euler_and_swing_twist_round_trip():
    g = torch.Generator().manual_seed(0)
    a = (torch.rand(50, 3, generator=g, dtype=torch.float64) * 2 - 1) * torch.tensor(
        [3.0, 1.4, 3.0], dtype=torch.float64
    )
    r = euler_xyz_to_matrix(a)
    torch.testing.assert_close(matrix_to_euler_xyz(r), a)
    # intrinsic x-y-z: the last rotation (about z) leaves the third column at Rx(a) Ry(b) e_z
    sa, ca, sb, cb = a[:, 0].sin(), a[:, 0].cos(), a[:, 1].sin(), a[:, 1].cos()
    torch.testing.assert_close(r[:, :, 2], torch.stack([sb, -sa * cb, ca * cb], -1))
    # the direct axis-angle path equals the matrix path, small angles included
    aa = torch.cat([matrix_to_axis_angle(r), torch.tensor([[0.0, 0, 0], [1e-6, -2e-5, 3e-6]],
                    dtype=torch.float64)])  # fmt: skip
    torch.testing.assert_close(
        axis_angle_to_euler_xyz(aa), matrix_to_euler_xyz(axis_angle_to_matrix(aa))
    )
    u = torch.nn.functional.normalize(torch.tensor([0.3, -0.2, 1.0], dtype=torch.float64), dim=0)
    swing, twist = swing_twist(r, u)
    torch.testing.assert_close((swing @ u), torch.zeros(50, dtype=torch.float64))
    rebuilt = axis_angle_to_matrix(swing) @ axis_angle_to_matrix(twist[:, None] * u)
    torch.testing.assert_close(rebuilt, r)


def test_rest_angles_and_flexion_direction_follow_anatomy(builtin):
    model, lim = builtin
    names = model.joint_names
    # the standing rest skeleton: every joint angle between 60 and 200 deg, sides equal
    for left in ("LLeg1", "LLeg2", "LLeg3", "LLegBack1", "LLegBack2", "LLegBack3"):
        right = "R" + left[1:]
        assert 60 < lim.rest_angles[left] < 200
        assert lim.rest_angles[left] == pytest.approx(lim.rest_angles[right], abs=1e-9)
    # elbow flexion (within range: cost 0) brings the paw forward and up; stifle flexion
    # takes the hock backward and up
    rest = model(pose=torch.zeros(1, 35, 3, dtype=torch.float64)).joints[0]
    cases = (("LLeg2", -1, "LFoot", +1), ("LLegBack2", +1, "LLegBack3", -1))
    for joint, sign, tip, forward in cases:
        pose = _joint_pose(lim, names, joint, (sign * 40.0, 0, 0))
        assert lim(pose).item() == 0.0
        moved = model(pose=pose).joints[0, names.index(tip)] - rest[names.index(tip)]
        assert moved[1] > 0.01 and forward * moved[2] > 0.01


def test_hinge_flexed_in_range_is_free_and_abducted_costs(builtin):
    model, lim = builtin
    names = model.joint_names
    flex_max = lim.rest_angles["LLeg2"] - LABRADOR_GONIOMETRY["elbow"][0]  # ~124 deg
    for flex in (30.0, 60.0, flex_max - 2):  # elbow flexion is a negative lateral rotation
        assert lim(_joint_pose(lim, names, "LLeg2", (-flex, 0, 0))).item() == 0.0
    # 120 deg of flexion with 4 deg of abduction and no twist stays inside the hinge ranges;
    # in the joint frame its axis-angle vector reads (-119.9, 2.4, -4.2) deg: a box on
    # axis-angle would see a twist that is not there (why the limits use joint angles)
    bent = _joint_pose(lim, names, "LLeg2", (-120.0, 4.0, 0))
    assert lim(bent).item() == 0.0
    f = lim.frames[names.index("LLeg2")]
    aa = [math.degrees(float(x)) for x in f.T @ bent[0, names.index("LLeg2")]]
    assert aa[1] == pytest.approx(2.42, abs=0.01) and aa[2] == pytest.approx(-4.19, abs=0.01)
    abducted = _joint_pose(lim, names, "LLeg2", (-60.0, 20.0, 0))
    v = lim.violations(abducted)[0, names.index("LLeg2")]
    assert lim(abducted).item() > 0
    assert math.degrees(float(v[1])) == pytest.approx(15.0, abs=1e-6)  # 20 - 5 deg allowed
    over = _joint_pose(lim, names, "LLeg2", (-(flex_max + 10.0), 0, 0))
    assert math.degrees(float(lim.violations(over)[0, names.index("LLeg2"), 0])) == (
        pytest.approx(-10.0, abs=1e-6)
    )


def test_left_right_mirror_symmetry(builtin):
    model, lim = builtin
    names = model.joint_names
    g = torch.Generator().manual_seed(3)
    left = [j for j, n in enumerate(names) if n.startswith("L")]
    right = [names.index("R" + names[j][1:]) for j in left]
    pose = torch.zeros(4, 35, 3, dtype=torch.float64)
    pose[:, left] = torch.randn(4, len(left), 3, generator=g, dtype=torch.float64) * 0.6
    rot = MIRROR @ axis_angle_to_matrix(pose[:, left]) @ MIRROR
    mirrored = torch.zeros_like(pose)
    mirrored[:, right] = matrix_to_axis_angle(rot)
    v, vm = lim.violations(pose), lim.violations(mirrored)
    assert v[:, left].abs().sum() > 0.1  # the random poses do violate limits
    torch.testing.assert_close(vm[:, right], v[:, left])


def test_same_physical_pose_on_builtin_and_official_frames(builtin, tmp_path):
    model, lim = builtin
    written = write_official_like("smal", tmp_path / "my_smpl_00781_4_all.pkl")
    off = BodyModel(load_model(str(written.path)), torch.float64)
    lim_off = joint_limits_for_model(off, torch.float64)
    assert lim_off.rest_angles == pytest.approx(lim.rest_angles, abs=1e-6)
    frame = torch.as_tensor(written.frame, dtype=torch.float64)  # body = frame @ native
    names = model.joint_names
    for angles in ((-60.0, 0, 0), (-140.0, 0, 0), (-60.0, 20.0, 0), (-30.0, 0, 12.0)):
        pose = _joint_pose(lim, names, "LLeg2", angles)
        pose[0, names.index("LLegBack2")] = pose[0, names.index("LLeg2")]
        native = matrix_to_axis_angle(frame.T @ axis_angle_to_matrix(pose) @ frame)
        torch.testing.assert_close(lim_off.violations(native), lim.violations(pose))
        inside = lim(pose).item() == 0
        assert (lim_off(native).item() == 0) == inside
    # 60 deg of elbow flexion is inside, 140 deg outside, on both
    assert lim(_joint_pose(lim, names, "LLeg2", (-60.0, 0, 0))).item() == 0
    assert lim(_joint_pose(lim, names, "LLeg2", (-140.0, 0, 0))).item() > 0


def test_clamp_and_gradient(builtin):
    model, lim = builtin
    g = torch.Generator().manual_seed(5)
    pose = torch.randn(2, 35, 3, generator=g, dtype=torch.float64) * 0.5
    pose[:, 0] = 0
    clamped = lim.clamp(pose)
    assert lim(pose).min() > 0 and lim(clamped).max() < 1e-20
    inside = lim.clamp(clamped)
    torch.testing.assert_close(inside, clamped)
    small = pose[:1].clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda p: lim(p), (small,), eps=1e-6, atol=1e-5)


def test_old_smalst_table_stays_available(builtin):
    model, _ = builtin
    old = joint_limits_for_model(model, torch.float64, table="smalst")
    assert old.to_table.shape == (3, 3) and old(torch.zeros(1, 35, 3, dtype=torch.float64)) == 0
    with pytest.raises(ValueError, match="unknown joint-limit table"):
        joint_limits_for_model(model, torch.float64, table="nope")
    assert np.isfinite(old.lower.numpy()).all()


def test_33_joint_smal_has_no_ear_limits(builtin, tmp_path):
    _, lim = builtin
    written = write_official_like("smal", tmp_path / "smal_CVPR2017.pkl", smal_joints=33)
    off = BodyModel(load_model(str(written.path)), torch.float64)
    lim33 = joint_limits_for_model(off, torch.float64)
    assert lim33.num_joints == 33 and "LEar" not in lim33.joint_names
    torch.testing.assert_close(lim33.lower, lim.lower[:33])  # same ranges, ears dropped
    assert lim33(torch.zeros(1, 33, 3, dtype=torch.float64)).item() == 0.0


def test_part_moves_stay_inside_the_anatomical_ranges(builtin):
    # fitting.parts spreads its tail and ear alternatives to stay inside the joint limits
    from fitting.parts import part_moves

    model, lim = builtin
    for part in part_moves(model):
        for rot in part.rotations:
            pose = torch.zeros(1, 35, 3, dtype=torch.float64)
            pose[0, part.joints] = matrix_to_axis_angle(rot.double())
            assert lim(pose).item() == 0.0, (part.name, lim.report(pose))


@pytest.mark.parametrize("model_file", ["builtin", "official"])
def test_energy_from_matrices_equals_the_axis_angle_path(builtin, tmp_path, model_file):
    """The fitter's fast path (angles read from rotation matrices it already has) gives the
    same energy and gradient as the axis-angle path, mirrored joint frames included."""
    from fitting.prior_terms import FitPriors

    model, lim = builtin
    if model_file == "official":
        written = write_official_like("smal", tmp_path / "my_smpl_00781_4_all.pkl")
        model = BodyModel(load_model(str(written.path)), torch.float64)
        lim = joint_limits_for_model(model, torch.float64)
    pr = FitPriors(model, joint_limits=lim)
    gen = torch.Generator().manual_seed(7)
    body = torch.randn(4, model.num_joints - 1, 3, generator=gen, dtype=torch.float64) * 0.9
    body.requires_grad_(True)
    slow = pr.limit_energy(body)
    fast = pr.limit_energy(body, axis_angle_to_matrix(body))
    assert float(slow.detach().min()) > 0.01  # these poses do violate the limits
    torch.testing.assert_close(fast, slow, rtol=1e-10, atol=1e-12)
    (g_slow,) = torch.autograd.grad(slow.sum(), body)
    (g_fast,) = torch.autograd.grad(pr.limit_energy(body, axis_angle_to_matrix(body)).sum(), body)
    torch.testing.assert_close(g_fast, g_slow, rtol=1e-9, atol=1e-11)
    small = body[:1, :6].detach().clone().requires_grad_(True)

    def energy(b):
        full = torch.cat([b, body[:1, 6:].detach()], 1)
        return pr.limit_energy(full, axis_angle_to_matrix(full))

    assert torch.autograd.gradcheck(energy, (small,))


def test_closed_form_matrix_limit_gradient_equals_autograd(builtin):
    """energy_from_matrices's hand-written gradient (_MatrixLimitEnergy) equals autograd's
    through angles_from_matrices (reference_energy_from_matrices), on rotations far beyond
    the ranges and, by gradcheck, on perturbed matrices that are not rotations (every
    derivative, not only the tangent ones)."""
    _, lim = builtin
    gen = torch.Generator().manual_seed(9)
    aa = torch.randn(5, lim.num_joints, 3, generator=gen, dtype=torch.float64) * 1.2
    rot = axis_angle_to_matrix(aa).requires_grad_(True)
    fast, slow = lim.energy_from_matrices(rot), lim.reference_energy_from_matrices(rot)
    assert float(fast.detach().min()) > 0.1
    torch.testing.assert_close(fast, slow, rtol=1e-12, atol=1e-12)
    (g_fast,) = torch.autograd.grad(fast.sum(), rot)
    (g_slow,) = torch.autograd.grad(slow.sum(), rot)
    torch.testing.assert_close(g_fast, g_slow, rtol=1e-10, atol=1e-10)
    skew = (rot.detach() + 0.05 * torch.randn(rot.shape, generator=gen, dtype=torch.float64))[:2]
    assert torch.autograd.gradcheck(lim.energy_from_matrices, (skew.requires_grad_(),))
    # float32 rotations against float64 bounds (a bench's mix): the reference's promotions
    r32 = rot.detach().float().requires_grad_(True)
    fast, slow = lim.energy_from_matrices(r32), lim.reference_energy_from_matrices(r32)
    assert fast.dtype == slow.dtype
    torch.testing.assert_close(fast, slow)
    (g_fast,) = torch.autograd.grad(fast.sum(), r32)
    (g_slow,) = torch.autograd.grad(slow.sum(), r32)
    assert g_fast.dtype == torch.float32
    torch.testing.assert_close(g_fast, g_slow, rtol=1e-4, atol=1e-4)
