import math

import pytest
import torch

from bodymodels import rotations as R


@pytest.fixture(autouse=True)
def _float64():
    old = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(old)


def random_aa(n: int, max_angle: float = math.pi - 1e-3, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    axis = torch.nn.functional.normalize(torch.randn(n, 3, generator=g), dim=-1)
    return axis * torch.rand(n, 1, generator=g) * max_angle


def test_convention_right_handed_column_vectors():
    # +90 degrees about +Z takes +X to +Y when acting on column vectors
    m = R.axis_angle_to_matrix(torch.tensor([0.0, 0.0, math.pi / 2]))
    assert torch.allclose(
        m @ torch.tensor([1.0, 0.0, 0.0]), torch.tensor([0.0, 1.0, 0.0]), atol=1e-12
    )


def test_axis_angle_round_trip_and_orthonormal():
    aa = random_aa(500)
    m = R.axis_angle_to_matrix(aa)
    eye = torch.eye(3).expand(500, 3, 3)
    assert torch.allclose(m @ m.transpose(1, 2), eye, atol=1e-12)
    assert torch.allclose(torch.linalg.det(m), torch.ones(500), atol=1e-12)
    assert torch.allclose(R.matrix_to_axis_angle(m), aa, atol=1e-9)


def test_identity_and_tiny_angles():
    z = torch.zeros(2, 3)
    assert torch.allclose(R.axis_angle_to_matrix(z), torch.eye(3).expand(2, 3, 3))
    assert torch.allclose(R.matrix_to_axis_angle(torch.eye(3)[None]), torch.zeros(1, 3))
    tiny = torch.tensor([[1e-7, -2e-7, 3e-8]])
    assert torch.allclose(R.matrix_to_axis_angle(R.axis_angle_to_matrix(tiny)), tiny, atol=1e-13)


def test_gradient_finite_at_zero():
    aa = torch.zeros(1, 3, requires_grad=True)
    R.axis_angle_to_matrix(aa).sum().backward()
    assert torch.isfinite(aa.grad).all()
    assert torch.autograd.gradcheck(
        R.axis_angle_to_matrix, (torch.full((2, 3), 1e-6, requires_grad=True),)
    )


@pytest.mark.parametrize(
    "axis", [[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0], [1.0, 1.0, 0], [1, -2.0, 3]]
)
def test_angle_pi(axis):
    a = torch.nn.functional.normalize(torch.tensor([axis]), dim=-1) * math.pi
    m = R.axis_angle_to_matrix(a)
    back = R.matrix_to_axis_angle(m)
    assert torch.allclose(back.norm(dim=-1), torch.tensor([math.pi]), atol=1e-6)
    assert torch.allclose(R.axis_angle_to_matrix(back), m, atol=1e-6)  # axis sign may flip


def test_rot6d_round_trip_and_columns():
    m = R.axis_angle_to_matrix(random_aa(100, seed=1))
    d6 = R.matrix_to_rot6d(m)
    assert torch.equal(d6[:, :3], m[:, :, 0]) and torch.equal(d6[:, 3:], m[:, :, 1])
    assert torch.allclose(R.rot6d_to_matrix(d6), m, atol=1e-12)
    # arbitrary 6D vectors decode to rotations
    q = R.rot6d_to_matrix(torch.randn(50, 6))
    assert torch.allclose(q @ q.transpose(1, 2), torch.eye(3).expand(50, 3, 3), atol=1e-12)


def test_quaternion_round_trip():
    m = R.axis_angle_to_matrix(random_aa(200, seed=2))
    q = R.matrix_to_quaternion(m)
    assert (q[:, 0] >= 0).all()
    assert torch.allclose(R.quaternion_to_matrix(q), m, atol=1e-12)


def test_to_rotation_matrix_formats():
    aa = random_aa(8).reshape(2, 4, 3)
    m = R.axis_angle_to_matrix(aa)
    for p in (aa, aa.reshape(2, 12), R.matrix_to_rot6d(m), m):
        assert torch.allclose(R.to_rotation_matrix(p, 4), m, atol=1e-12)
    with pytest.raises(ValueError, match="axis-angle"):
        R.to_rotation_matrix(torch.zeros(2, 5, 3), 4)


@pytest.mark.parametrize("scale", [1e-7, 1e-4, 3e-3, 0.05, 0.099, 0.101, 0.5, 2.0, 3.1])
def test_rodrigues_closed_form_gradient_equals_autograd(scale):
    """axis_angle_to_matrix's hand-written gradient (_Rodrigues, the right Jacobian of SO(3))
    equals the reference's autograd gradient at angles on both sides of the small-angle and
    series switches; the values are bit-identical (float32 too); gradcheck on tiny inputs."""
    g = torch.Generator().manual_seed(int(scale * 1e7) % 1000)
    r = scale * torch.nn.functional.normalize(torch.randn(40, 3, generator=g), dim=-1)
    r = (r * torch.rand(40, 1, generator=g).add(0.5)).requires_grad_(True)
    up = torch.randn(40, 3, 3, generator=g)
    fast, slow = R.axis_angle_to_matrix(r), R.reference_axis_angle_to_matrix(r)
    assert torch.equal(fast, slow)
    (g_fast,) = torch.autograd.grad((fast * up).sum(), r)
    (g_slow,) = torch.autograd.grad((slow * up).sum(), r)
    # the reference's own rounding: (θ cos θ - sin θ)/θ² cancels, ~eps/θ² relative in a term
    # that is O(θ) of the whole
    torch.testing.assert_close(g_fast, g_slow, rtol=1e-10, atol=1e-10)
    assert torch.autograd.gradcheck(R.axis_angle_to_matrix, (r[:4],))
    r32 = r.detach().float().requires_grad_(True)
    assert torch.equal(R.axis_angle_to_matrix(r32), R.reference_axis_angle_to_matrix(r32))


def test_rodrigues_second_derivatives_and_no_grad_path():
    r = random_aa(3, seed=4).requires_grad_(True)
    assert torch.autograd.gradgradcheck(R.axis_angle_to_matrix, (r,))
    with torch.no_grad():
        assert torch.equal(R.axis_angle_to_matrix(r), R.reference_axis_angle_to_matrix(r))
