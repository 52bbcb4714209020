"""jaxslam.grid beam model (Probabilistic Robotics §6.3): components, mixture, ray casting."""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jaxtyping import TypeCheckError
from scipy import integrate
from scipy.stats import norm

from jaxslam import grid, sim

Z_MAX = 8.0


def _params(**kw):
    base = dict(z_hit=0.7, z_short=0.15, z_max=0.05, z_rand=0.1, sigma_hit=0.2, lambda_short=0.6)
    base.update(kw)
    return grid.BeamModelParams(max_range=Z_MAX, **base)


def _numpy_mixture(z, zs, w, sigma, lam, z_max):
    """Thrun's Table 6.1 written out independently with SciPy (the mixed measure: a density below
    z_max, the probability w_max of the atom at z_max)."""
    w = np.asarray(w, float) / np.sum(w)
    z, zs = np.asarray(z, float), np.asarray(zs, float)
    eta = 1.0 / (norm.cdf(z_max, zs, sigma) - norm.cdf(0.0, zs, sigma))
    p_hit = eta * norm.pdf(z, zs, sigma)
    with np.errstate(divide="ignore", invalid="ignore"):
        p_short = np.where(z <= zs, lam * np.exp(-lam * z) / (1 - np.exp(-lam * zs)), 0.0)
    dens = w[0] * p_hit + w[1] * p_short + w[3] / z_max
    return np.where(z >= z_max, w[2], dens)


# --------------------------------------------------------------------------------------------
# components and mixture
# --------------------------------------------------------------------------------------------


# module level, z* and the weights as arguments: one compilation for all parametrizations
_components = jax.jit(grid.beam_component_log_densities)
_mixture = jax.jit(grid.beam_log_prob)


@pytest.mark.parametrize("zs", [0.05, 2.5, 7.9, Z_MAX])
def test_each_component_integrates_to_one(zs):
    p = _params()
    comp = lambda z: _components(z, jnp.full_like(z, zs), p)
    dens = lambda z, i: float(np.exp(np.asarray(comp(jnp.asarray([z])))[0, i]))
    opts = dict(limit=200, epsabs=1e-10, epsrel=1e-8)
    hit, _ = integrate.quad(lambda z: dens(z, 0), 0, Z_MAX, points=[zs], **opts)
    short, _ = integrate.quad(lambda z: dens(z, 1), 0, zs, **opts)
    rand, _ = integrate.quad(lambda z: dens(z, 3), 0, Z_MAX, **opts)
    assert hit == pytest.approx(1.0, abs=1e-6)
    assert short == pytest.approx(1.0, abs=1e-6)
    assert rand == pytest.approx(1.0, abs=1e-9)
    # supports: short is 0 beyond z*, everything but max is 0 past the range, max is the atom
    assert dens(min(zs + 0.3, Z_MAX - 0.01), 1) == 0.0 or zs + 0.3 > Z_MAX
    assert dens(Z_MAX + 0.5, 0) == dens(Z_MAX + 0.5, 1) == dens(Z_MAX + 0.5, 3) == 0.0
    assert dens(Z_MAX, 2) == 1.0 and dens(Z_MAX - 1e-9, 2) == 0.0 and dens(3.0, 2) == 0.0


@pytest.mark.parametrize("zs", [0.4, 5.0])
def test_mixture_is_a_probability_measure(zs):
    # unnormalised weights: the model divides by their sum
    p = _params(z_hit=1.4, z_short=0.3, z_max=0.1, z_rand=0.2)
    f = lambda z: _mixture(z, jnp.full_like(z, zs), p)
    dens = lambda z: float(np.exp(np.asarray(f(jnp.asarray([z])))[0]))
    area, _ = integrate.quad(dens, 0, Z_MAX, points=[zs], limit=200, epsabs=1e-10)
    atom = dens(Z_MAX)
    assert atom == pytest.approx(0.1 / 2.0, rel=1e-12)
    assert area + atom == pytest.approx(1.0, abs=1e-6)


def test_mixture_matches_independent_numpy(getkey):
    rng = np.random.default_rng(3)
    zs = rng.uniform(0.0, Z_MAX, 400)
    zs[:20] = Z_MAX  # expected: nothing in range
    z = np.concatenate([rng.uniform(0.0, Z_MAX, 380), np.full(10, Z_MAX), np.full(10, 9.5)])
    z[:5] = 0.0
    w = (0.6, 0.2, 0.08, 0.12)
    p = _params(z_hit=w[0], z_short=w[1], z_max=w[2], z_rand=w[3], sigma_hit=0.3, lambda_short=0.4)
    z[5] = -0.1  # a negative reading is impossible
    got = np.array(jax.jit(grid.beam_log_prob)(jnp.asarray(z), jnp.asarray(zs), p))
    assert got[5] == -np.inf
    z[5], got[5] = 1.0, np.nan
    want = np.log(_numpy_mixture(z, zs, w, 0.3, 0.4, Z_MAX))
    want[5] = np.nan
    np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-12)


def test_zero_weights_and_float32():
    p = _params(z_short=0.0, z_max=0.0)
    f = jax.jit(grid.beam_log_prob)
    lp = f(jnp.asarray([1.0, 3.0, Z_MAX]), jnp.asarray([1.0, 1.0, 1.0]), p)
    want = np.log(
        _numpy_mixture(
            np.array([1.0, 3.0]), np.array([1.0, 1.0]), (0.7, 0.0, 0.0, 0.1), 0.2, 0.6, Z_MAX
        )
    )
    np.testing.assert_allclose(np.asarray(lp)[:2], want, rtol=1e-10)
    assert np.asarray(lp)[2] == -np.inf  # no max-reading mass left
    g = jax.jit(
        jax.grad(
            lambda s: grid.beam_log_prob(
                jnp.asarray([1.0, 3.0]),
                jnp.asarray([1.0, 1.0]),
                eqx.tree_at(lambda q: q.sigma_hit, p, s),
            ).sum()
        )
    )
    assert np.isfinite(float(g(jnp.asarray(0.2))))
    p32 = jax.tree_util.tree_map(lambda a: a.astype(jnp.float32), _params())
    out = f(
        jnp.asarray([0.0, 2.0, Z_MAX], jnp.float32), jnp.asarray([0.0, 2.1, 3.0], jnp.float32), p32
    )
    assert out.dtype == jnp.float32 and np.all(np.isfinite(np.asarray(out)))


def test_params_validation():
    with pytest.raises(ValueError, match="sigma_hit"):
        _params(sigma_hit=0.0)
    with pytest.raises(ValueError, match="z_short"):
        _params(z_short=-0.1)
    with pytest.raises(ValueError, match="z_hit \\+ z_short \\+ z_rand"):
        _params(z_hit=0.0, z_short=0.0, z_rand=0.0)
    with pytest.raises(ValueError, match="max_range"):
        grid.BeamModelParams(max_range=-1.0)
    with pytest.raises(ValueError, match="lambda_short"):
        _params(lambda_short=0.0)


# --------------------------------------------------------------------------------------------
# ray casting and scan likelihood in a simulated world
# --------------------------------------------------------------------------------------------

RES = 0.1
SPEC = grid.GridSpec(origin=jnp.asarray([-0.5, -0.5]), resolution=RES, shape=(90, 110))


def _distance_to_walls(points, walls):
    a, b = walls[None, :, 0], walls[None, :, 1]
    p = points[:, None]
    t = np.clip(np.sum((p - a) * (b - a), -1) / np.sum((b - a) ** 2, -1), 0.0, 1.0)
    return np.min(np.linalg.norm(p - (a + t[..., None] * (b - a)), axis=-1), axis=1)


@pytest.fixture(scope="module")
def world():
    walls = sim.default_walls()
    raster = jax.jit(
        lambda w, o: sim.rasterize_walls(w, resolution=RES, origin=o, shape=SPEC.shape)
    )
    return walls, raster(walls, SPEC.origin)


def test_expected_ranges_match_exact_ray_casting(world):
    walls, occ = world
    rng = np.random.default_rng(0)
    angles = jnp.asarray(np.sort(rng.uniform(-np.pi, np.pi, 40)))  # uneven angles
    both = jax.jit(
        lambda x: (
            grid.expected_ranges(occ, SPEC, x, angles, max_range=Z_MAX),
            jax.vmap(lambda a: sim.ray_segment_distance(x[:2], x[2] + a, walls, Z_MAX))(angles),
        )
    )
    for pose in ([1.0, 1.0, 0.3], [7.5, 4.0, 2.5], [4.5, 6.0, -1.0]):
        pose = jnp.asarray(pose)
        got, exact = (np.asarray(v) for v in both(pose))
        # never longer than the exact range plus one sampling step (resolution / 2); the sample
        # it stops at lies in an occupied cell, i.e. within a cell diagonal of some wall (a
        # grazing beam may stop early by RES / sin(incidence), so no lower bound on the range)
        assert np.all(got <= exact + RES / 2 + 1e-9)
        hit = got < Z_MAX
        phi = np.asarray(pose[2] + angles)
        ends = np.asarray(pose[:2])[None] + got[:, None] * np.stack([np.cos(phi), np.sin(phi)], 1)
        assert _distance_to_walls(ends[hit], np.asarray(walls)).max() <= RES * math.sqrt(2) + 1e-9
        assert np.median(np.abs(got - exact)) < RES
    with pytest.raises(ValueError, match="occupied"):
        grid.expected_ranges(occ[:, :-1], SPEC, jnp.zeros(3), angles, max_range=Z_MAX)


def test_true_pose_scores_highest_and_sigma_gradient(world, getkey):
    walls, occ = world
    pose = jnp.asarray([2.0, 1.5, 0.4])
    n = 31
    angles = sim.beam_angles(n, jnp.pi)

    @jax.jit
    def simulate(key):  # eager op-by-op dispatch is slow: one jitted call
        exact = sim.raycast_segments(pose, walls, n_beams=n, fov=jnp.pi, max_range=Z_MAX)
        z = jnp.clip(exact + 0.03 * jax.random.normal(key, (n,)), 0.0, Z_MAX)
        z = z.at[3].set(Z_MAX).at[7].set(0.6)  # a dropout and a short reading
        return z, z.at[2].set(jnp.nan).at[5].set(-1.0)

    z, zb = simulate(getkey())
    p = _params()
    d = np.array(
        [
            [0, 0, 0],
            [0.2, 0, 0],
            [-0.2, 0, 0],
            [0, 0.2, 0],
            [0, -0.2, 0],
            [0, 0, 0.08],
            [0, 0, -0.08],
            [0.1, 0.1, 0.04],
        ]
    )
    keep = np.ones(n, bool)
    keep[[2, 5, 11]] = False
    h = 1e-5

    @jax.jit
    def everything(z, zb, sig):
        lp = lambda x, zz, aa, s, **kw: grid.beam_model_log_prob(
            occ, SPEC, x, zz, aa, eqx.tree_at(lambda q: q.sigma_hit, p, s), **kw
        )
        scores = jax.vmap(lambda x: lp(x, z, angles, sig))(pose[None] + jnp.asarray(d))
        g = jax.grad(lambda s: lp(pose, z, angles, s))(sig)
        # the same sum from the per-beam mixture at the ray-cast ranges
        zs = grid.expected_ranges(occ, SPEC, pose, angles, max_range=Z_MAX)
        f = lambda s: grid.beam_log_prob(z, zs, eqx.tree_at(lambda q: q.sigma_hit, p, s))
        fd = (f(sig + h).sum() - f(sig - h).sum()) / (2 * h)
        masked = lp(pose, zb, angles, sig, valid=jnp.asarray(keep))
        sub = f(sig)[keep].sum()
        return scores, g, fd, masked, sub

    s, g, fd, lp_masked, lp_sub = (np.asarray(v) for v in everything(z, zb, jnp.asarray(0.2)))
    assert np.all(np.isfinite(s))
    assert np.all(s[0] > s[1:] + 1.0), s
    # gradient w.r.t. sigma_hit is finite and equals a central difference
    assert np.isfinite(g) and float(g) == pytest.approx(float(fd), rel=1e-6)
    # masks: NaN / negative ranges and valid=False beams contribute 0
    assert float(lp_masked) == pytest.approx(float(lp_sub), rel=1e-12)
    with pytest.raises((ValueError, TypeCheckError), match="valid"):
        grid.beam_model_log_prob(occ, SPEC, pose, z, angles, p, valid=jnp.ones(3, bool))
    with pytest.raises((ValueError, TypeCheckError), match="ranges and angles|'ranges'"):
        grid.beam_model_log_prob(occ, SPEC, pose, z[:-1], angles, p)
