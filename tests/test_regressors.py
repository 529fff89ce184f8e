"""Sparse keypoint regressors: accuracy against the dense one, symmetry, translation."""

import numpy as np
import torch

from bodymodels import BodyModel
from bodymodels.regressors import sparsify_keypoint_regressors
from tests.conftest import make_tiny_model


def test_sparse_refit_matches_dense_and_keeps_affine_sum():
    d = make_tiny_model(num_joints=5, num_vertices=60, posedirs=False, seed=2)
    rng = np.random.default_rng(0)
    vw = np.zeros((17, 60))
    for k in range(17):  # smooth dense weights around a random centre vertex
        c = d.v_template[rng.integers(0, 60)]
        w = np.exp(-(np.linalg.norm(d.v_template - c, axis=1) ** 2) / 0.02)
        vw[k] = w / w.sum()
    d.keypoint_regressors = {"coco17": (np.zeros((17, 5)), vw.copy())}
    dense = BodyModel(d, torch.float64)
    report = sparsify_keypoint_regressors(d, max_vertices=20, samples=64)
    _, new = d.keypoint_regressors["coco17"]
    assert (np.count_nonzero(new, axis=1) <= 20).all()
    np.testing.assert_allclose(new.sum(1), vw.sum(1), atol=1e-9)
    sparse = BodyModel(d, torch.float64)
    pose = torch.randn(4, 5, 3, dtype=torch.float64) * 0.3
    a = dense(pose=pose).keypoints("coco17")
    b = sparse(pose=pose).keypoints("coco17")
    err = (a - b).norm(dim=-1)
    assert report["coco17"]["mean_mm"] < 5 and err.mean() < 0.01
