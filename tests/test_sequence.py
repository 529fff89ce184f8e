"""Sequences: one shape per sequence and temporal smoothness of the 3D joints."""

import dataclasses

import pytest
import torch

from bodymodels import BodyModel
from fitting import BodyFitter
from fitting.objective import sequence_triples, temporal_term
from fitting.problem import Observations
from fitting.synthetic import make_synthetic_sequence
from tests.conftest import fast_fit_config, make_tiny_keypoint_model

FAST = fast_fit_config(
    15, 30, yaw_hypotheses=4, select_iterations=10, silhouette_iterations=5, mimic_iterations=0,
    sequence_iterations=30,
)  # fmt: skip


@pytest.fixture(scope="module")
def tiny():
    return BodyModel(make_tiny_keypoint_model(), torch.float64)


def test_triples_follow_each_sequence_in_batch_order():
    ids = torch.tensor([0, 0, 1, 0, 1, 1, 0, 2, 2])
    got = {tuple(t) for t in sequence_triples(ids).tolist()}
    assert got == {(0, 1, 3), (1, 3, 6), (2, 4, 5)}  # sequence 2 has only two frames
    assert sequence_triples(torch.tensor([0, 1, 2])).shape == (0, 3)


def test_temporal_term_values_and_gradient():
    """Steady motion costs nothing; a bump costs its squared second difference, assigned to
    the middle frame; float64 gradcheck."""
    t = torch.arange(5, dtype=torch.float64)[:, None, None]
    steady = torch.tensor([[0.1, -0.2, 2.0], [0.0, 0.3, 1.0]], dtype=torch.float64) * t
    triples = sequence_triples(torch.zeros(5, dtype=torch.long))
    torch.testing.assert_close(temporal_term(steady, triples), torch.zeros(5, dtype=torch.float64))
    bump = steady.clone()
    bump[2, 0, 1] += 0.5  # one joint of frame 2 displaced by 0.5 m
    # rows 1 and 3 see +0.5, row 2 sees -1.0; the mean over 2 joints halves the squares
    want = torch.tensor([0.0, 0.125, 0.5, 0.125, 0.0], dtype=torch.float64)
    torch.testing.assert_close(temporal_term(bump, triples), want)
    x = torch.randn(6, 3, 3, dtype=torch.float64, requires_grad=True)
    tri = sequence_triples(torch.tensor([0, 0, 0, 1, 1, 1]))
    assert torch.autograd.gradcheck(lambda p: temporal_term(p, tri), (x,))


def test_sequence_ids_are_checked():
    kw = dict(
        layout="coco17", keypoints=torch.zeros(3, 17, 2), confidence=torch.ones(3, 17),
        image_size=torch.ones(3, 2), bbox=torch.ones(3, 4),
    )  # fmt: skip
    with pytest.raises(ValueError, match="sequence_ids"):
        Observations(**kw, sequence_ids=torch.zeros(2, dtype=torch.long))
    with pytest.raises(ValueError, match="sequence_ids"):
        Observations(**kw, sequence_ids=torch.zeros(3))
    assert Observations(**kw, sequence_ids=[0, 0, 1]).sequence_ids.dtype == torch.long


def test_sequence_shares_the_shape_and_smooths_the_joints(tiny):
    syn = make_synthetic_sequence(tiny, "coco17", 8, seed=2, noise_px=4.0)
    seq = BodyFitter(tiny, FAST).fit(syn.obs)
    alone = BodyFitter(tiny, FAST).fit(dataclasses.replace(syn.obs, sequence_ids=None))
    b = seq.params.betas
    assert torch.allclose(b, b[:1].expand_as(b), atol=0, rtol=0)  # one shape
    assert not torch.allclose(alone.params.betas, alone.params.betas[:1].expand_as(b))

    def accel(joints):
        return (joints[:-2] - 2 * joints[1:-1] + joints[2:]).norm(dim=-1).mean()

    true = accel(syn.joints)
    assert accel(seq.joints_3d) - true < 0.5 * (accel(alone.joints_3d) - true)
    assert all(q.status == "ok" for q in seq.quality)


def test_sequences_do_not_interact(tiny):
    """Two sequences fitted interleaved in one batch give what each gives alone."""
    a = make_synthetic_sequence(tiny, "coco17", 5, seed=3, noise_px=3.0)
    b = make_synthetic_sequence(tiny, "coco17", 5, seed=4, noise_px=3.0)
    order = torch.tensor([0, 5, 1, 6, 2, 7, 3, 8, 4, 9])  # a0 b0 a1 b1 ...

    def cat(field):
        return torch.cat([getattr(a.obs, field), getattr(b.obs, field)])[order]

    both = Observations(
        layout="coco17", keypoints=cat("keypoints"), confidence=cat("confidence"),
        image_size=cat("image_size"), bbox=cat("bbox"), focal=cat("focal"),
        masks=[(a.obs.masks + b.obs.masks)[i] for i in order.tolist()],
        sequence_ids=torch.tensor([0, 1] * 5),
    )  # fmt: skip
    fit_both = BodyFitter(tiny, FAST).fit(both)
    fit_a = BodyFitter(tiny, FAST).fit(a.obs)
    for field in ("betas", "pose", "transl"):
        torch.testing.assert_close(
            getattr(fit_both.params, field)[0::2], getattr(fit_a.params, field), atol=1e-8, rtol=0
        )
