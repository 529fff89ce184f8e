"""Default priors for a body model: the shipped class-selective shape prior and joint limits."""

from __future__ import annotations

import logging

from bodymodels.model import BodyModel

__all__ = ["default_priors"]

log = logging.getLogger(__name__)


def default_priors(model: BodyModel):
    """(shape_prior or None, joint_limits or None) for ``model``.

    The quadruped uses the family prior shipped for its model (``priors/data``); humans and
    models without a shipped prior use a standard normal over betas (None). Joint limits come
    from the model's kinematic family (SMPL or SMAL tables).
    """
    from priors.io import default_shape_prior
    from priors.joint_limits import joint_limits_for_model

    shape = None
    if model.body_class == "quadruped":
        try:
            shape = default_shape_prior(model.name, dtype=model.v_template.dtype)
        except FileNotFoundError as exc:
            log.warning("%s; using a standard normal shape prior", exc)
        if shape is not None and shape.dim != model.num_betas:
            shape = shape.truncated(model.num_betas)
    try:
        limits = joint_limits_for_model(model, dtype=model.v_template.dtype)
    except ValueError as exc:
        log.warning("%s; fitting without joint limits", exc)
        limits = None
    return shape, limits
