"""Tests of jaxslam.plot: every function writes a non-empty PNG; geometry checks on known cases."""

import matplotlib

matplotlib.use("Agg")

import jax.numpy as jnp  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from matplotlib.patches import Ellipse  # noqa: E402

from jaxslam import plot  # noqa: E402


@pytest.fixture(autouse=True)
def _close_figures():
    yield
    plt.close("all")


def _circle(n=12):
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.stack([np.cos(a), np.sin(a), a + np.pi / 2], 1)


def _png_ok(path):
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 1000


def test_every_plot_writes_png(tmp_path):
    truth = _circle()
    est = jnp.asarray(truth + 0.05)
    fig, axes = plt.subplots(2, 3, figsize=(9, 6))
    ax = plot.trajectories(est, truth, ax=axes[0, 0])
    assert ax is axes[0, 0] and [t.get_text() for t in ax.get_legend().get_texts()] == [
        "truth",
        "estimate",
    ]
    assert (
        plot.covariance_ellipse(est[0], jnp.diag(jnp.array([0.04, 0.01])), ax=axes[0, 1])
        is axes[0, 1]
    )
    lm = np.array([[0.0, 0.0], [1.0, 2.0], [np.nan, np.nan]])
    ax = plot.landmarks(
        lm, lm[:2] + 0.1, valid=np.array([True, True, False]), ids=[6, 7, 8], ax=axes[0, 2]
    )
    assert [t.get_text() for t in ax.texts] == ["6", "7"]
    i = np.array([0, 1, 2, 3, 0, 5])
    j = np.array([1, 2, 3, 4, 6, 0])
    ax = plot.pose_graph(truth, i, j, mask=np.array([True] * 5 + [False]), ax=axes[1, 0])
    segs = [np.asarray(c.get_segments()) for c in ax.collections]
    assert [len(s) for s in segs] == [4, 1]  # 4 odometry, 1 loop closure (the masked edge dropped)
    plot.occupancy_grid(
        np.zeros((4, 5)), origin=(-1.0, -2.0), resolution=0.5, ax=axes[1, 1], colorbar=True
    )
    plot.particles(est, jnp.linspace(0.0, 1.0, 12), ax=axes[1, 2])
    out = plot.save(fig, tmp_path / "new" / "dir" / "all.png")
    assert out.exists()
    _png_ok(out)


def test_functions_without_ax_create_figures(tmp_path):
    for k, ax in enumerate(
        [
            plot.trajectories(_circle()[:, :2]),
            plot.covariance_ellipse(np.zeros(2), np.eye(2)),
            plot.landmarks(np.ones((3, 2))),
            plot.pose_graph(_circle(), np.array([0, 1]), np.array([1, 5])),
            plot.occupancy_grid(np.full((3, 3), 0.5), resolution=1.0, log_odds=False),
            plot.particles(_circle()),
        ]
    ):
        _png_ok(plot.save(ax.figure, tmp_path / f"f{k}.png"))


def test_ellipse_geometry_known_case():
    # Σ = R(30°) diag(4, 1) R(30°)ᵀ: 2-sigma semi-axes 2·2 = 4 and 2·1 = 2, major axis at 30°.
    phi = np.radians(30.0)
    R = np.array([[np.cos(phi), -np.sin(phi)], [np.sin(phi), np.cos(phi)]])
    cov = R @ np.diag([4.0, 1.0]) @ R.T
    width, height, angle = plot.ellipse_axes(cov, n_sigma=2.0)
    np.testing.assert_allclose([width, height], [8.0, 4.0], rtol=1e-12)
    assert abs(((angle - 30.0) + 90.0) % 180.0 - 90.0) < 1e-9  # an axis direction is mod 180°
    # The drawn patch: every boundary point p satisfies (p − μ)ᵀ Σ⁻¹ (p − μ) = n².
    mu = np.array([1.0, -2.0])
    ax = plot.covariance_ellipse(mu, cov, n_sigma=2.0)
    (patch,) = [p for p in ax.patches if isinstance(p, Ellipse)]
    # The patch maps the unit circle onto the drawn ellipse (the path's Bézier control points are
    # off the curve, so sample the circle itself).
    t = np.linspace(0, 2 * np.pi, 50)
    pts = patch.get_patch_transform().transform(np.stack([np.cos(t), np.sin(t)], 1))
    d = pts - mu
    m = np.einsum("ki,ij,kj->k", d, np.linalg.inv(cov), d)
    np.testing.assert_allclose(m, 4.0, rtol=1e-10)
    # Axis-aligned case: the major axis along y.
    w2, h2, a2 = plot.ellipse_axes(np.diag([1.0, 9.0]), n_sigma=1.0)
    np.testing.assert_allclose([w2, h2], [6.0, 2.0])
    assert abs(((a2 - 90.0) + 90.0) % 180.0 - 90.0) < 1e-9


def test_ellipse_rejects_bad_covariance():
    with pytest.raises(ValueError, match="positive semi-definite"):
        plot.ellipse_axes(np.diag([1.0, -1.0]))
    with pytest.raises(ValueError, match="symmetric"):
        plot.ellipse_axes(np.array([[1.0, 0.5], [0.0, 1.0]]))
    with pytest.raises(ValueError, match="cov"):
        plot.ellipse_axes(np.eye(3))


def test_occupancy_image_extent_and_orientation():
    # 4 rows x 5 columns of 0.5 m cells with the lower-left corner at (-1, -2).
    g = np.full((4, 5), -5.0)
    g[0, 4] = 5.0  # row 0 (bottom), last column: the cell [1.0, 1.5) x [-2.0, -1.5)
    ax = plot.occupancy_grid(g, origin=(-1.0, -2.0), resolution=0.5)
    (im,) = ax.get_images()
    np.testing.assert_allclose(im.get_extent(), [-1.0, 1.5, -2.0, 0.0])
    assert im.origin == "lower"
    # The probability image, and the occupied cell found at its world coordinates (y up).
    arr = np.asarray(im.get_array())
    np.testing.assert_allclose(arr[0, 4], 1.0 / (1.0 + np.exp(-5.0)))
    x, y = 1.25, -1.75
    col = int((x - (-1.0)) // 0.5)
    row = int((y - (-2.0)) // 0.5)
    assert (row, col) == (0, 4) and arr[row, col] > 0.99
    assert plot.grid_extent((4, 5), (-1.0, -2.0, 0.0), 0.5) == (-1.0, 1.5, -2.0, 0.0)
    with pytest.raises(ValueError, match="resolution"):
        plot.occupancy_grid(g, resolution=0.0)
    with pytest.raises(ValueError, match="probabilities"):
        plot.occupancy_grid(g, resolution=1.0, log_odds=False)


def test_particles_alpha_follows_weights_and_bad_input():
    P = _circle(4)
    ax = plot.particles(P, np.array([0.0, 1.0, 2.0, 4.0]))
    alphas = ax.collections[-1].get_facecolors()[:, 3]
    np.testing.assert_allclose(alphas, 0.15 + 0.85 * np.array([0.0, 0.25, 0.5, 1.0]))
    with pytest.raises(ValueError, match="weights"):
        plot.particles(P, np.array([1.0, -1.0, 0.0, 0.0]))
    with pytest.raises(ValueError, match="poses"):
        plot.particles(P[:, :2])
    with pytest.raises(ValueError, match="indices"):
        plot.pose_graph(P, np.array([0]), np.array([9]))
