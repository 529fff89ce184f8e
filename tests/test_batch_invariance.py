"""Fits in float64 do not depend on the images batched with them (fit.py ``--dtype float64``).

The fitter's instances never interact (``fitting.fitter``'s module docstring): only rounding
differs between a batch of three and the same images one at a time. In float32 that grows
through the fit to ~0.01-0.1 rad of pose (the reason for ``RunConfig.dtype``); in float64 it
stays at the rounding level, so a fit alone and in a batch must agree to 1e-6 rad. A term that
mixed instances (a batch mean, a shared early stop) would break this.
"""

from __future__ import annotations

import pytest
import torch

from bodymodels import BodyModel, load_model
from fitting import BodyFitter
from fitting.defaults import model_priors
from fitting.run import RunConfig, run_fit
from fitting.synthetic import make_synthetic
from tests.conftest import fast_fit_config


def test_a_float64_quadruped_fit_is_the_same_alone_and_batched():
    model = BodyModel(load_model("builtin_quadruped"), torch.float64)
    shape, limits, pose = model_priors(model, None, None)
    cfg = fast_fit_config(10, 40, select_iterations=15, silhouette_iterations=15)
    fitter = BodyFitter(model, cfg, shape, limits, pose)
    syn = make_synthetic(model, "stanford_extra24", 3, seed=11, masks=True, limits=limits)
    batched = fitter.fit(syn.obs)
    for i in range(3):
        alone = fitter.fit(syn.obs.index([i]))
        torch.testing.assert_close(alone.params.pose[0], batched.params.pose[i], rtol=0, atol=1e-6)
        torch.testing.assert_close(
            alone.params.betas[0], batched.params.betas[i], rtol=0, atol=1e-6
        )
        assert alone.quality[0].posture == batched.quality[i].posture


def test_run_refuses_an_unknown_dtype(tmp_path):
    ann = tmp_path / "a.json"
    ann.write_text("[]")
    with pytest.raises(ValueError, match="dtype 'float16' is not one of"):
        run_fit(ann, tmp_path / "out", cfg=RunConfig(dtype="float16"), progress=False)


def test_pseudo_labelling_passes_its_dtype_to_the_fits():
    from fitting.pseudolabel.config import PseudoLabelConfig
    from fitting.pseudolabel.engine_local import _run_config

    assert _run_config(PseudoLabelConfig()).dtype == "float32"
    assert _run_config(PseudoLabelConfig(dtype="float64")).dtype == "float64"
