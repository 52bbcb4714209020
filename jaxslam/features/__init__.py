"""Geometric features of laser scans: split-and-merge line extraction (host NumPy)."""

from ._lines import (
    LineSegments as LineSegments,
    fit_line as fit_line,
    plot_lines as plot_lines,
    scan_to_points as scan_to_points,
    split_and_merge as split_and_merge,
)

__all__ = ["LineSegments", "fit_line", "plot_lines", "scan_to_points", "split_and_merge"]
