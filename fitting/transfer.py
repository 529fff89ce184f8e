"""Start parameters of one body model carried over to another.

The DeMR regressor predicts parameters of the models it was trained with (the built-in ones);
a fit may use others (official SMPL/SMAL files). What carries over is what the models share:
the DeMR body frame's orientation and position in the camera, and, between models of one
kinematic tree, each joint's rotation. Shape coefficients of different models are unrelated.
"""

from __future__ import annotations

import logging

import torch

from bodymodels.model import BodyModel
from bodymodels.rotations import axis_angle_to_matrix, matrix_to_axis_angle
from fitting.problem import BodyParams, Initialisation

__all__ = ["start_params", "transfer_params"]

log = logging.getLogger(__name__)
_told: set[tuple[str, str]] = set()  # (source, target) pairs already logged


def transfer_params(params: BodyParams, source: BodyModel, target: BodyModel) -> BodyParams:
    """``source``'s parameters as a start for ``target``.

    - Root orientation (the body frame in the camera frame) and focal length: kept.
    - Translation: moved so that the root joint stays where ``source`` put it (the two models'
      rest root joints differ).
    - Local rotations of the joints the two trees share (``target``'s parents over its first
      joints equal to ``source``'s: SMPL and the built-in human, SMAL's 33/35-joint trees and
      the built-in quadruped): rotated from ``source``'s joint frames into ``target``'s, i.e.
      ``R_t = F_tᵀ F_s R_s F_sᵀ F_t`` with ``F`` each model's native -> body frame rotation.
      Joints ``source`` lacks start at rest.
    - Shape: the mean (zeros).

    Args:
        params: (B rows) parameters of ``source`` (pose (B,J_s,3) axis-angle, camera frame).
        source, target: the body models.

    Raises:
        ValueError: the models are of different body classes, or their trees differ over the
            joints they share.
    """
    if source.body_class != target.body_class:
        raise ValueError(
            f"cannot start a {target.body_class} model ({target.name}) from "
            f"{source.body_class} parameters ({source.name})"
        )
    n = min(source.num_joints, target.num_joints)
    if source.parents[:n] != target.parents[:n]:
        raise ValueError(
            f"models {source.name} and {target.name} have different kinematic trees; "
            "their poses do not carry over"
        )
    dt = target.v_template.dtype
    b = params.betas.shape[0]
    rot = axis_angle_to_matrix(params.pose[:, 1:n].to(dt))  # (B,n-1,3,3), source joint frames
    fs, ft = source.frame_rotation.to(dt), target.frame_rotation.to(dt)
    m = ft.T @ fs
    pose = torch.zeros(b, target.num_joints, 3, dtype=dt)
    pose[:, 0] = params.pose[:, 0].to(dt)
    pose[:, 1:n] = matrix_to_axis_angle(m @ rot @ m.T)
    betas = torch.zeros(b, target.num_betas, dtype=dt)
    with torch.no_grad():
        root_s = source.rest_joints(params.betas.to(source.v_template.dtype))[:, 0].to(dt)
        root_t = target.rest_joints(betas)[:, 0]
    transl = params.transl.to(dt) + root_s - root_t
    return BodyParams(betas, pose, transl, params.focal.clone())


def start_params(init: BodyParams | Initialisation | None, model: BodyModel) -> BodyParams | None:
    """The start parameters an initialiser returned, for a fit with ``model``: an
    :class:`Initialisation` for another model is carried over (:func:`transfer_params`).

    Raises:
        ValueError: plain parameters whose shape coefficients or joints do not match ``model``.
    """
    if init is None:
        return None
    if isinstance(init, Initialisation):
        src = init.model
        if src is not None and (src.name != model.name or src.num_betas != model.num_betas):
            if (src.name, model.name) not in _told:
                _told.add((src.name, model.name))
                log.info(
                    "initialiser parameters of %s carried over to %s: orientation, position "
                    "and joint rotations; mean shape",
                    src.name,
                    model.name,
                )
            return transfer_params(init.params, src, model)
        init = init.params
    if init.betas.shape[-1] != model.num_betas or init.pose.shape[-2] != model.num_joints:
        raise ValueError(
            f"start parameters with {init.betas.shape[-1]} shape coefficients and "
            f"{init.pose.shape[-2]} joints do not fit model {model.name} ({model.num_betas}, "
            f"{model.num_joints}); return an Initialisation naming the model they are for"
        )
    return init
