"""Split-and-merge line extraction: TLS fit vs the closed form, the walls of a simulated room,
outlier handling, bad input, and a real Intel scan (with JAXSLAM_DATA)."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxslam import features, geometry, io, sim

# A 6 m x 4 m room [-2, 4] x [-1.5, 2.5]; the lines (rho, alpha) of its walls in the world frame.
ROOM = np.array(
    [
        [[-2.0, -1.5], [4.0, -1.5]],
        [[4.0, -1.5], [4.0, 2.5]],
        [[4.0, 2.5], [-2.0, 2.5]],
        [[-2.0, 2.5], [-2.0, -1.5]],
    ]
)
ROOM_LINES = {(1.5, -math.pi / 2), (4.0, 0.0), (2.5, math.pi / 2), (2.0, -math.pi)}
CORNERS = np.array([[-2.0, -1.5], [4.0, -1.5], [4.0, 2.5], [-2.0, 2.5]])


def _room_scan(pose, n=360, noise=0.005, seed=0):
    """A 360° scan of the room (raycast_segments), as world-frame points."""
    fov = 2 * math.pi * (n - 1) / n
    pose = jnp.asarray(pose)
    r = np.asarray(sim.raycast_segments(pose, ROOM, n_beams=n, fov=fov, max_range=20.0))
    r = r + noise * np.random.default_rng(seed).normal(size=n)
    pts, ok = features.scan_to_points(r, np.asarray(sim.beam_angles(n, fov)))
    world = np.asarray(jax.vmap(lambda q: geometry.transform_from(pose, q))(jnp.asarray(pts)))
    return world, ok


def _match_room(seg, rho_tol, alpha_tol):
    assert seg.num_segments == 4
    for rho, alpha in ROOM_LINES:
        da = np.abs(np.asarray(geometry.angle_diff(jnp.asarray(seg.alpha), alpha)))
        k = int(np.argmin(da + np.abs(seg.rho - rho)))
        assert da[k] < alpha_tol and abs(seg.rho[k] - rho) < rho_tol, (
            rho,
            alpha,
            seg.rho,
            seg.alpha,
        )


def test_fit_line_matches_closed_form():
    """Independent oracle: α = ½ atan2(−2 Sxy, Syy − Sxx), ρ = x̄ cos α + ȳ sin α (Arras 1997)."""
    rng = np.random.default_rng(1)
    for _ in range(20):
        a0, r0 = rng.uniform(-math.pi, math.pi), rng.uniform(0.5, 5)
        n = np.array([math.cos(a0), math.sin(a0)])
        s = rng.uniform(-2, 2, 30)
        p = r0 * n + s[:, None] * np.array([-n[1], n[0]]) + 0.01 * rng.normal(size=(30, 2))
        rho, alpha, rms, mx = features.fit_line(p)
        q = p - p.mean(0)
        a = 0.5 * math.atan2(-2 * np.sum(q[:, 0] * q[:, 1]), np.sum(q[:, 1] ** 2 - q[:, 0] ** 2))
        r = p[:, 0].mean() * math.cos(a) + p[:, 1].mean() * math.sin(a)
        if r < 0:
            a, r = a + math.pi, -r
        assert abs(rho - r) < 1e-10
        assert abs((alpha - a + math.pi) % (2 * math.pi) - math.pi) < 1e-10
        res = p @ np.array([math.cos(a), math.sin(a)]) - r
        assert abs(rms - np.sqrt(np.mean(res**2))) < 1e-12 and abs(mx - np.abs(res).max()) < 1e-12
        assert -math.pi <= alpha < math.pi and rho >= 0


@pytest.mark.parametrize("pose", [(0.3, 0.2, 0.4), (-1.0, 1.5, -2.0)])
def test_room_walls_recovered(pose):
    """Noise σ = 5 mm: 4 segments (wrap joins the wall where the 360° scan starts), ρ within
    1 cm and α within 0.5° of the walls; every endpoint lies on its wall (within 2 cm) and each
    segment covers at least 85 % of its wall's length (the beams are 1° apart: up to ~30 cm
    between points near a far corner seen at grazing incidence)."""
    pts, ok = _room_scan(pose)
    seg = features.split_and_merge(pts, ok, wrap=True)
    _match_room(seg, 0.01, math.radians(0.5))
    assert np.all(seg.rms < 0.01)
    for k in range(4):
        a, b = seg.endpoints[k]

        # the wall whose segment is closest to both endpoints
        def dist(p, w):
            d = w[1] - w[0]
            t = np.clip((p - w[0]) @ d / (d @ d), 0, 1)
            return np.linalg.norm(p - (w[0] + t * d))

        w = min(ROOM, key=lambda w: dist(a, w) + dist(b, w))
        assert dist(a, w) < 0.02 and dist(b, w) < 0.02
        assert seg.length[k] > 0.85 * np.linalg.norm(w[1] - w[0])
    assert (seg.labels >= 0).mean() > 0.95
    # Without wrap the wall cut by the scan's start stays in two pieces.
    assert features.split_and_merge(pts, ok, wrap=False).num_segments == 5


def test_outlier_handling():
    """Spikes (5 points pulled 20-40 cm in) and invalid beams: with outlier_distance the walls are
    still found to 1 cm / 0.5°, and the spikes are left unexplained."""
    pts, ok = _room_scan((0.3, 0.2, 0.4), seed=2)
    rng = np.random.default_rng(3)
    spikes = np.array([30, 95, 150, 222, 300])
    pts = pts.copy()
    pts[spikes] *= 1 - rng.uniform(0.1, 0.15, (5, 1))
    ok = ok.copy()
    ok[[10, 11, 200]] = False
    seg = features.split_and_merge(pts, ok, wrap=True, outlier_distance=0.03, max_gap=None)
    _match_room(seg, 0.01, math.radians(0.5))
    assert np.all(seg.labels[spikes] == -1) and np.all(seg.labels[[10, 11, 200]] == -1)


def test_split_l_shape():
    """Two perpendicular lines meeting at (1, 1): split at the corner, no merge."""
    t = np.linspace(0, 1, 21)
    p = np.vstack([np.stack([t, np.ones_like(t)], 1), np.stack([np.ones(20), 1 - t[1:]], 1)])
    seg = features.split_and_merge(p, split_distance=0.01, max_gap=None)
    assert seg.num_segments == 2
    np.testing.assert_allclose(sorted(seg.rho), [1.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(sorted(seg.alpha), [0.0, math.pi / 2], atol=1e-12)
    assert seg.num_points.sum() == len(p)


def test_scan_to_points_and_bad_input():
    pts, ok = features.scan_to_points(
        [1.0, 2.0, 50.0, 0.0], [0.0, math.pi / 2, 0.0, 0.0], max_range=50.0
    )
    np.testing.assert_allclose(pts[:2], [[1.0, 0.0], [0.0, 2.0]], atol=1e-15)
    assert ok.tolist() == [True, True, False, False]
    with pytest.raises(ValueError, match="ranges and angles"):
        features.scan_to_points([1.0, 2.0], [0.0])
    p = np.zeros((10, 2))
    with pytest.raises(ValueError, match="split_distance"):
        features.split_and_merge(p, split_distance=0.0)
    with pytest.raises(ValueError, match="min_points"):
        features.split_and_merge(p, min_points=1)
    with pytest.raises(ValueError, match="valid"):
        features.split_and_merge(p, np.ones(3, bool))
    with pytest.raises(ValueError, match="points"):
        features.split_and_merge(np.zeros((4, 3)))
    with pytest.raises(ValueError, match="coincide"):
        features.fit_line(np.ones((3, 2)))
    assert features.split_and_merge(p).num_segments == 0  # all points coincide: nothing to fit


def test_real_intel_scans(datasets):
    """Ten Intel scans (every 90th FLASER, 180 beams, max-range beams dropped), split 5 cm, at
    least 8 points a segment. Measured: 72 % of valid points on a line (22-97 % per scan; clutter
    and short wall pieces are left out), median segment RMS 6.5 mm, max 1.6 cm, 95 % of point
    residuals below 1.5 cm. Residuals are recomputed here from (ρ, α)."""
    log = io.read_carmen(datasets / "laser" / "intel-corrected.log.gz")
    f = log.front
    res, rms, explained, total = [], [], 0, 0
    for i in range(0, 900, 90):
        pts, ok = features.scan_to_points(f.ranges[i], f.angles[i], max_range=f.max_range[i])
        seg = features.split_and_merge(pts, ok, split_distance=0.05, min_points=8)
        assert seg.num_segments >= 2
        for k in range(seg.num_segments):
            q = pts[seg.labels == k]
            assert len(q) == seg.num_points[k] >= 8
            r = np.abs(q @ np.array([math.cos(seg.alpha[k]), math.sin(seg.alpha[k])]) - seg.rho[k])
            res.append(r)
            rms.append(np.sqrt(np.mean(r**2)))
        explained += int((seg.labels >= 0).sum())
        total += int(ok.sum())
    res = np.concatenate(res)
    assert explained / total > 0.65
    assert np.median(rms) < 0.01 and max(rms) < 0.025
    assert np.percentile(res, 95) < 0.025


def test_plot_lines():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pts, ok = _room_scan((0.3, 0.2, 0.4))
    seg = features.split_and_merge(pts, ok, wrap=True)
    fig, ax = plt.subplots()
    features.plot_lines(seg, pts, ok, ax=ax)
    lines = ax.get_lines()
    assert len(lines) == 2 + seg.num_segments
    np.testing.assert_allclose(lines[2].get_xydata(), seg.endpoints[0])
    plt.close(fig)
