"""Grid localization in a known map: the histogram (discrete Bayes) filter in 1D and 2D.

Particle-filter localization lives with FastSLAM and EKF localization in :mod:`jaxslam.filters`.
"""

from ._histogram import (
    HistogramRun as HistogramRun,
    histogram_filter as histogram_filter,
    match_likelihood as match_likelihood,
    move as move,
    sense as sense,
)

__all__ = ["HistogramRun", "histogram_filter", "match_likelihood", "move", "sense"]
