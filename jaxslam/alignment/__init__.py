"""Point-set alignment with unknown correspondence: RANSAC over 2-pair SE(2) hypotheses."""

from ._ransac import (
    RansacResult as RansacResult,
    plot_alignment as plot_alignment,
    ransac_align as ransac_align,
    ransac_success_prob as ransac_success_prob,
    ransac_trials as ransac_trials,
)

__all__ = ["RansacResult", "plot_alignment", "ransac_align", "ransac_success_prob", "ransac_trials"]
