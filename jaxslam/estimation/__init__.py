"""Recursive estimation: robust on-line mean and variance with rejection of unlikely samples."""

from ._recursive import (
    RobustTrace as RobustTrace,
    RunningStats as RunningStats,
    init_stats as init_stats,
    robust_mean_var as robust_mean_var,
    update_stats as update_stats,
)

__all__ = ["RobustTrace", "RunningStats", "init_stats", "robust_mean_var", "update_stats"]
