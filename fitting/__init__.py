"""DeMR fitting: cameras, silhouette rendering, objective terms and the staged optimiser."""

from fitting.config import FitConfig, LossWeights
from fitting.fitter import BodyFitter, FitOutput
from fitting.problem import BodyParams, FitQuality, Observations

__all__ = [
    "BodyFitter",
    "BodyParams",
    "FitConfig",
    "FitOutput",
    "FitQuality",
    "LossWeights",
    "Observations",
]
