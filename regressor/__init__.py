"""DeMR regressor: a shared ResNet with class-specific batch normalisation, SMPL- and
SMAL-style mesh heads and a class head (BMVC 2021); training, evaluation and the learned
initialisation of the fitter. See ``docs/regressor.md``.
"""

from regressor.initializer import DEFAULT_CHECKPOINT, RegressorInitializer, RegressorPrediction
from regressor.losses import DeMRLoss, LossConfig
from regressor.model import CSBN, DeMRNet, DeMROutput, ModelConfig

__all__ = [
    "CSBN",
    "DEFAULT_CHECKPOINT",
    "DeMRLoss",
    "DeMRNet",
    "DeMROutput",
    "LossConfig",
    "ModelConfig",
    "RegressorInitializer",
    "RegressorPrediction",
]
