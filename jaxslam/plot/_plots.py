"""Matplotlib figures for jaxslam results (NumPy/JAX arrays in, Axes out; never calls ``show``)."""

from __future__ import annotations

import pathlib

import numpy as np
from matplotlib.axes import Axes
from matplotlib.collections import LineCollection
from matplotlib.colors import to_rgb
from matplotlib.figure import Figure
from matplotlib.patches import Ellipse


def _axes(ax: Axes | None) -> Axes:
    if ax is not None:
        return ax
    import matplotlib.pyplot as plt  # only when the caller gives no Axes

    _, ax = plt.subplots(figsize=(6, 6))
    return ax


def _array(
    x, name: str, shape_tail: tuple[int, ...] | None = None, ndim: int | None = None
) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if ndim is not None and a.ndim != ndim:
        raise ValueError(f"{name} must have {ndim} dimensions, got shape {a.shape}")
    if shape_tail is not None and a.shape[a.ndim - len(shape_tail) :] != shape_tail:
        raise ValueError(
            f"{name} must have shape (..., {', '.join(map(str, shape_tail))}), got {a.shape}"
        )
    return a


def _mask(valid, n: int, name: str = "valid") -> np.ndarray:
    if valid is None:
        return np.ones(n, dtype=bool)
    v = np.asarray(valid)
    if v.shape != (n,) or v.dtype != np.bool_:
        raise ValueError(f"{name} must be a boolean mask of shape ({n},), got {v.shape} {v.dtype}")
    return v


def trajectories(
    estimate,
    truth=None,
    *,
    ax: Axes | None = None,
    labels: tuple[str, str] = ("estimate", "truth"),
    valid=None,
) -> Axes:
    """Plot an estimated trajectory (and the true one) in the x–y plane, equal axes, with a legend.

    Args:
        estimate: poses ``(num_poses, 3)`` as ``(x, y, θ)`` or positions ``(num_poses, 2)``, metres.
        truth: the reference, same layout (optional).
        ax: the Axes to draw on (a new figure when ``None``).
        labels: legend labels for estimate and truth.
        valid: boolean mask of the poses to draw (padding is skipped).

    Returns:
        The Axes.
    """
    ax = _axes(ax)
    est = _array(estimate, "estimate", ndim=2)
    if est.shape[1] not in (2, 3):
        raise ValueError(f"estimate must have shape (num_poses, 2 or 3), got {est.shape}")
    v = _mask(valid, est.shape[0])
    if truth is not None:
        tru = _array(truth, "truth", ndim=2)
        if tru.shape[0] != est.shape[0] and valid is not None:
            raise ValueError(
                f"truth must have {est.shape[0]} rows like estimate when valid is given, "
                f"got {tru.shape}"
            )
        tv = v if tru.shape[0] == est.shape[0] else np.ones(tru.shape[0], bool)
        ax.plot(tru[tv, 0], tru[tv, 1], "-", color="0.35", lw=1.5, label=labels[1])
    ax.plot(est[v, 0], est[v, 1], "-", color="C0", lw=1.2, label=labels[0])
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.legend(loc="best")
    return ax


def ellipse_axes(cov, n_sigma: float = 2.0) -> tuple[float, float, float]:
    """Geometry of the ``n_sigma`` ellipse ``{p : pᵀ Σ⁻¹ p = n²}`` of a 2×2 covariance ``Σ``.

    With ``Σ = V diag(λ₁, λ₂) Vᵀ``, ``λ₁ ≥ λ₂``, the semi-axes are ``n √λ₁`` and ``n √λ₂`` and the
    major axis points along ``v₁`` at angle ``atan2(v₁y, v₁x)``.

    Returns:
        ``(width, height, angle_degrees)`` as matplotlib's ``Ellipse`` takes them: full axis
        lengths (``2 n √λ``) and the major axis angle from +x, counter-clockwise, in degrees.

    Raises:
        ValueError: when ``cov`` is not a symmetric positive semi-definite 2×2 matrix.
    """
    c = _array(cov, "cov")
    if c.shape != (2, 2):
        raise ValueError(f"cov must have shape (2, 2), got {c.shape}")
    if not np.all(np.isfinite(c)) or not np.allclose(
        c, c.T, rtol=1e-9, atol=1e-12 * max(1.0, np.abs(c).max())
    ):
        raise ValueError("cov must be a finite symmetric 2x2 matrix")
    lam, V = np.linalg.eigh(0.5 * (c + c.T))
    if lam[0] < -1e-12 * max(1.0, lam[1]):
        raise ValueError(f"cov must be positive semi-definite, got eigenvalues {lam}")
    lam = np.clip(lam, 0.0, None)
    major = V[:, 1]
    angle = np.degrees(np.arctan2(major[1], major[0]))
    return (
        2.0 * n_sigma * float(np.sqrt(lam[1])),
        2.0 * n_sigma * float(np.sqrt(lam[0])),
        float(angle),
    )


def covariance_ellipse(
    mean, cov, *, n_sigma: float = 2.0, ax: Axes | None = None, **kwargs
) -> Axes:
    """Draw the ``n_sigma`` ellipse ``(p − μ)ᵀ Σ⁻¹ (p − μ) = n²`` of a 2×2 position covariance.

    Axes lengths and orientation come from the eigen-decomposition (:func:`ellipse_axes`). For a
    pose covariance pass its ``[:2, :2]`` block. ``kwargs`` go to ``matplotlib.patches.Ellipse``
    (default: unfilled, colour C1). Returns the Axes.
    """
    ax = _axes(ax)
    mu = _array(mean, "mean")
    if mu.shape not in ((2,), (3,)):
        raise ValueError(f"mean must have shape (2,) or (3,), got {mu.shape}")
    width, height, angle = ellipse_axes(cov, n_sigma)
    style = {"fill": False, "edgecolor": "C1", "lw": 1.2}
    style.update(kwargs)
    ax.add_patch(Ellipse((mu[0], mu[1]), width, height, angle=angle, **style))
    ax.update_datalim(
        [(mu[0] - width / 2, mu[1] - width / 2), (mu[0] + width / 2, mu[1] + width / 2)]
    )
    ax.autoscale_view()
    ax.set_aspect("equal", adjustable="datalim")
    return ax


def landmarks(
    estimate,
    truth=None,
    *,
    valid=None,
    ids=None,
    ax: Axes | None = None,
    labels: tuple[str, str] = ("estimated landmarks", "true landmarks"),
) -> Axes:
    """Scatter estimated landmarks (crosses) and true ones (circles), optionally annotated with ids.

    Args:
        estimate: ``(num_landmarks, 2)`` positions, metres. truth: the true positions (optional;
            any number of rows). valid: mask of the estimated slots to draw. ids: one label per
            estimated row (e.g. the source's landmark ids), drawn next to each valid landmark.
    """
    ax = _axes(ax)
    est = _array(estimate, "estimate", shape_tail=(2,), ndim=2)
    v = _mask(valid, est.shape[0])
    if truth is not None:
        tru = _array(truth, "truth", shape_tail=(2,), ndim=2)
        ax.scatter(tru[:, 0], tru[:, 1], s=40, facecolors="none", edgecolors="0.3", label=labels[1])
    ax.scatter(est[v, 0], est[v, 1], s=30, marker="x", color="C3", label=labels[0])
    if ids is not None:
        ids = list(np.asarray(ids).tolist())
        if len(ids) != est.shape[0]:
            raise ValueError(
                f"ids must have one entry per estimated landmark ({est.shape[0]}), got {len(ids)}"
            )
        for k in np.flatnonzero(v):
            ax.annotate(
                str(ids[k]),
                (est[k, 0], est[k, 1]),
                textcoords="offset points",
                xytext=(4, 4),
                fontsize=7,
            )
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.legend(loc="best")
    return ax


def pose_graph(
    poses, i, j, *, mask=None, ax: Axes | None = None, show_vertices: bool = True
) -> Axes:
    """Draw a pose graph: vertices, odometry edges (``|i − j| = 1``, grey) and loop closures (red).

    Args:
        poses: ``(num_poses, 3)`` (or ``(num_poses, 2)``) vertex positions, metres.
        i, j: ``(num_edges,)`` integer endpoint indices. mask: boolean mask of real edges (padding
            is skipped). show_vertices: also mark the vertices.
    """
    ax = _axes(ax)
    P = _array(poses, "poses", ndim=2)
    if P.shape[1] not in (2, 3):
        raise ValueError(f"poses must have shape (num_poses, 2 or 3), got {P.shape}")
    i = np.asarray(i)
    j = np.asarray(j)
    if (
        i.ndim != 1
        or j.shape != i.shape
        or not np.issubdtype(i.dtype, np.integer)
        or not np.issubdtype(j.dtype, np.integer)
    ):
        raise ValueError(
            "i and j must be 1-D integer arrays of equal length, "
            f"got {i.shape} {i.dtype} and {j.shape} {j.dtype}"
        )
    m = _mask(mask, i.shape[0], "mask")
    i, j = i[m], j[m]
    n = P.shape[0]
    if i.size and (i.min() < 0 or j.min() < 0 or i.max() >= n or j.max() >= n):
        raise ValueError(f"edge indices must lie in [0, {n})")
    odo = np.abs(i - j) == 1
    for sel, color, lw, label in ((odo, "0.5", 0.8, "odometry"), (~odo, "C3", 0.6, "loop closure")):
        segs = np.stack([P[i[sel], :2], P[j[sel], :2]], axis=1)
        ax.add_collection(
            LineCollection(segs, colors=color, linewidths=lw, label=f"{label} ({int(sel.sum())})")
        )
    if show_vertices:
        ax.plot(P[:, 0], P[:, 1], ".", ms=2, color="C0", label=f"poses ({n})")
    ax.autoscale_view()
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.legend(loc="best")
    return ax


def grid_extent(
    shape: tuple[int, int], origin, resolution: float
) -> tuple[float, float, float, float]:
    """``(x_min, x_max, y_min, y_max)`` covered by a grid of ``shape = (num_rows, num_cols)`` cells.

    Layout: ``grid[row, col]`` is the cell whose lower-left corner is at
    ``origin + (col, row) · resolution`` (row index grows with y, as in ROS ``map_server``'s
    origin convention), so ``x_max = x₀ + num_cols · r`` and ``y_max = y₀ + num_rows · r``.
    """
    o = _array(origin, "origin")
    if o.shape not in ((2,), (3,)):
        raise ValueError(
            "origin must be (x, y) or (x, y, θ) of the grid's lower-left corner, "
            f"got shape {o.shape}"
        )
    if not resolution > 0:
        raise ValueError(f"resolution must be positive (metres per cell), got {resolution}")
    rows, cols = shape
    return (
        float(o[0]),
        float(o[0] + cols * resolution),
        float(o[1]),
        float(o[1] + rows * resolution),
    )


def occupancy_grid(
    grid,
    *,
    origin=(0.0, 0.0),
    resolution: float,
    log_odds: bool = True,
    ax: Axes | None = None,
    colorbar: bool = False,
) -> Axes:
    """Show an occupancy grid as an image in world coordinates, y up.

    ``grid[row, col]`` covers ``[x₀ + col·r, x₀ + (col+1)·r) × [y₀ + row·r, y₀ + (row+1)·r)``
    (see :func:`grid_extent`); it is drawn with ``origin="lower"`` so row 0 is at the bottom.
    Log-odds ``l`` are shown as the probability ``p = 1 / (1 + e^{−l})``: occupied dark, free white,
    unknown (``l = 0``) mid grey.

    Args:
        grid: ``(num_rows, num_cols)`` log-odds (``log_odds=True``) or probabilities in [0, 1].
        origin: world ``(x, y)`` of the lower-left corner of cell ``[0, 0]``, metres.
        resolution: cell size in metres.
        colorbar: add a colour bar of the occupancy probability.
    """
    ax = _axes(ax)
    g = _array(grid, "grid", ndim=2)
    if log_odds:
        p = 1.0 / (1.0 + np.exp(-np.clip(g, -50.0, 50.0)))
    else:
        if np.any((g < 0) | (g > 1)):
            raise ValueError("grid must hold probabilities in [0, 1] when log_odds=False")
        p = g
    extent = grid_extent(g.shape, origin, resolution)
    im = ax.imshow(
        p, origin="lower", extent=extent, cmap="gray_r", vmin=0.0, vmax=1.0, interpolation="nearest"
    )
    if colorbar:
        ax.figure.colorbar(im, ax=ax, label="P(occupied)")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    return ax


def particles(
    poses, weights=None, *, ax: Axes | None = None, arrow_length: float | None = None
) -> Axes:
    """Draw particle poses as arrows along their headings, with weight shown as opacity.

    Args:
        poses: ``(num_particles, 3)`` as ``(x, y, θ)``.
        weights: ``(num_particles,)`` linear (not log) non-negative weights, normalised or not;
            opacity is ``0.15 + 0.85 w / max(w)``. Uniform when ``None``.
        arrow_length: arrow length in metres (default: 5% of the particle cloud's extent, ≥ 0.05).
    """
    ax = _axes(ax)
    P = _array(poses, "poses", shape_tail=(3,), ndim=2)
    n = P.shape[0]
    if weights is None:
        w = np.ones(n)
    else:
        w = _array(weights, "weights")
        if w.shape != (n,):
            raise ValueError(f"weights must have shape ({n},), got {w.shape}")
        if not np.all(np.isfinite(w)) or np.any(w < 0):
            raise ValueError("weights must be finite and non-negative (linear, not log, weights)")
    wmax = w.max() if n and w.max() > 0 else 1.0
    alpha = 0.15 + 0.85 * (w / wmax)
    if arrow_length is None:
        span = np.ptp(P[:, :2], axis=0).max() if n > 1 else 1.0
        arrow_length = max(0.05 * span, 0.05)
    colors = np.zeros((n, 4))
    colors[:, :3] = to_rgb("C2")
    colors[:, 3] = alpha
    u = arrow_length * np.cos(P[:, 2])
    v = arrow_length * np.sin(P[:, 2])
    ax.quiver(
        P[:, 0], P[:, 1], u, v, color=colors, angles="xy", scale_units="xy", scale=1.0, width=0.004
    )
    ax.scatter(P[:, 0], P[:, 1], s=6, c=colors)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    return ax


def save(fig: Figure, path, *, dpi: int = 120, close: bool = True) -> pathlib.Path:
    """Save a figure to ``path`` (format from the suffix), creating the parent directories.

    Closes the figure afterwards (``close=True``) so batch scripts do not accumulate figures.
    Returns the path.
    """
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi, bbox_inches="tight")
    if close:
        import matplotlib.pyplot as plt

        plt.close(fig)
    return path
