"""Converters between the DeMR body frame and SMAL's native frame (pure functions).

DeMR body frame (every DeMR model): metres, **+Y up, head toward +Z, animal's left +X**.

SMAL's native frame, as read from public code that uses the official files:

- ``benjiebob/SMALify`` ``smal_model/smal_basics.py`` (``align_smal_template_to_symmetry_axis``)
  treats the template's **Y** coordinate as the left/right symmetry axis (it zeroes ``v[:, 1]``
  on the mid-line vertices and mirrors ``y -> -y``), so SMAL's lateral axis is Y.
- A public AniMer-based tool (``capture/animer_infer.py``) lists the SMAL template's paw
  vertex groups with their positions: front paws at ``(+0.453, +-0.134, -0.458)``, rear paws at
  ``(-0.321, +-0.12, -0.512)``, with "left is +y" and "right is -y". So the head points to
  **+X** (front paws have the larger X), **+Z is up** (paws are 0.46-0.51 below the root at the
  origin) and the animal's **left is +Y**. That is a right-handed frame (X x Y = Z).

Hence ``p_smal = DEMR_TO_SMAL @ p_demr`` with ``x_smal = z_demr`` (forward), ``y_smal = x_demr``
(left), ``z_smal = y_demr`` (up): a proper rotation (a cyclic permutation of the axes, det +1).
SMAL's template also puts the root joint at the origin; these converters are pure rotations,
so subtract the root (or the ground offset) yourself when the origin matters.

Pose parameters are relative rotations and need no conversion except the root's (global)
orientation, which is conjugated: ``R_smal = P R_demr P^T`` with ``P = DEMR_TO_SMAL``. A root
rotation of a body expressed in the other frame's *rest* coordinates (the model's own rest
frame) is converted with the ``*_root_rotation`` functions below.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "DEMR_TO_SMAL",
    "SMAL_TO_DEMR",
    "demr_to_smal_points",
    "smal_to_demr_points",
    "demr_to_smal_root_rotation",
    "smal_to_demr_root_rotation",
]

#: (3,3) rotation taking DeMR body-frame coordinates to SMAL's native frame (column vectors).
DEMR_TO_SMAL = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
#: (3,3) inverse rotation, SMAL native frame to DeMR body frame.
SMAL_TO_DEMR = DEMR_TO_SMAL.T.copy()


def demr_to_smal_points(points: np.ndarray) -> np.ndarray:
    """Rotate points from the DeMR body frame to SMAL's native frame.

    Args:
        points: (..., 3) metres, DeMR body frame (+Y up, +Z forward, +X left).

    Returns:
        (..., 3) the same points in SMAL's frame (+Z up, +X forward, +Y left).
    """
    return np.asarray(points) @ DEMR_TO_SMAL.T


def smal_to_demr_points(points: np.ndarray) -> np.ndarray:
    """Rotate points from SMAL's native frame to the DeMR body frame.

    Args:
        points: (..., 3) metres, SMAL frame (+Z up, +X forward, +Y left).

    Returns:
        (..., 3) the same points in the DeMR body frame (+Y up, +Z forward, +X left).
    """
    return np.asarray(points) @ SMAL_TO_DEMR.T


def demr_to_smal_root_rotation(rot: np.ndarray) -> np.ndarray:
    """Root (global) rotation of a DeMR-frame body, expressed for a SMAL-frame body.

    A world rotation ``R`` applied to a body whose rest coordinates are DeMR-frame becomes
    ``P R P^T`` when both the body and the world are expressed in SMAL's frame.

    Args:
        rot: (..., 3, 3) rotation matrices acting on DeMR-frame column vectors.

    Returns:
        (..., 3, 3) rotation matrices acting on SMAL-frame column vectors.
    """
    return DEMR_TO_SMAL @ np.asarray(rot) @ SMAL_TO_DEMR


def smal_to_demr_root_rotation(rot: np.ndarray) -> np.ndarray:
    """Inverse of :func:`demr_to_smal_root_rotation`.

    Args:
        rot: (..., 3, 3) rotation matrices acting on SMAL-frame column vectors.

    Returns:
        (..., 3, 3) rotation matrices acting on DeMR-frame column vectors.
    """
    return SMAL_TO_DEMR @ np.asarray(rot) @ DEMR_TO_SMAL
