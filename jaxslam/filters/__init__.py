"""Gaussian filters. For now the EKF prediction step and dead reckoning (the EKF issue adds
update, localization, EKF-SLAM and the smoother)."""

from ._gaussian import Gaussian as Gaussian
from ._predict import dead_reckon as dead_reckon, predict as predict

__all__ = ["Gaussian", "dead_reckon", "predict"]
