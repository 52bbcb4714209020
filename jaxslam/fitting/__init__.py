"""Noise-parameter fitting by gradient descent through the estimators."""

from ._fit import (
    FitResult as FitResult,
    LocalizationNoise as LocalizationNoise,
    gradient_descent as gradient_descent,
    localization_nll as localization_nll,
    minimise as minimise,
)

__all__ = ["FitResult", "LocalizationNoise", "gradient_descent", "localization_nll", "minimise"]
