"""DeMR foundation: body-model data, LBS, rotations, loaders and keypoint layouts.

The one body-model layer used by :mod:`priors`, :mod:`fitting` and :mod:`regressor`.
"""

from bodymodels.data import BodyModelData, ModelFileError
from bodymodels.layouts import LAYOUTS, KeypointLayout, get_layout
from bodymodels.model import BodyModel, BodyModelOutput
from bodymodels.resolve import ModelNotFoundError, load_model, resolve_model_path

__all__ = [
    "BodyModel",
    "BodyModelData",
    "BodyModelOutput",
    "KeypointLayout",
    "LAYOUTS",
    "ModelFileError",
    "ModelNotFoundError",
    "get_layout",
    "load_model",
    "resolve_model_path",
]
