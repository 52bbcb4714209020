"""Tests of jaxslam.models: motion/observation models and Gaussian noise helpers.

Oracles are independent of the code under test: hand-derived Jacobians, Probabilistic Robotics'
closed forms (Thrun et al., Tables 5.3 and 7.3), finite differences, NumPy linear algebra and gtsam.
"""

import contextlib
import dataclasses
import functools
import math
import re
from collections.abc import Callable

import equinox as eqx
import gtsam
import jax
import jax.numpy as jnp
import jax.random as jr
import jaxtyping
import numpy as np
import pytest
from helpers import finite_difference_jacobian, tree_allclose
from hypothesis import given, settings, strategies as st
from jax.test_util import check_grads

from jaxslam import geometry, models

PI = math.pi


@contextlib.contextmanager
def _bad_input(param, match):
    """Expect our ValueError matching ``match``; or, when the suite runs with jaxtyping's runtime
    checks (``--jaxtyping-packages=jaxslam,...``), its TypeCheckError naming the parameter."""
    with pytest.raises((ValueError, jaxtyping.TypeCheckError)) as info:
        yield
    if isinstance(info.value, jaxtyping.TypeCheckError):
        assert f"parameter '{param}'" in str(info.value)
    else:
        assert re.search(match, str(info.value)), str(info.value)


# ----------------------------------------------------------------------------- random points


def _pose(key, theta=None):
    k1, k2 = jr.split(key)
    t = jr.uniform(k2, (), minval=-PI, maxval=PI) if theta is None else jnp.asarray(theta)
    return jnp.concatenate([2.0 * jr.normal(k1, (2,)), t[None]])


def _landmark_near(key, x, rmin=0.5, rmax=5.0):
    k1, k2 = jr.split(key)
    r = jr.uniform(k1, (), minval=rmin, maxval=rmax)
    a = jr.uniform(k2, (), minval=-PI, maxval=PI)
    return x[:2] + r * jnp.stack([jnp.cos(a), jnp.sin(a)])


def _spd(key, n, cond=10.0):
    """A random SPD matrix with eigenvalues log-spaced in [1, cond]."""
    q, _ = jnp.linalg.qr(jr.normal(key, (n, n)))
    return q @ jnp.diag(jnp.logspace(0.0, math.log10(cond), n)) @ q.T


# ----------------------------------------------------------------------------- motion: Jacobians

_jacobians = jax.jit(models.jacobians, static_argnums=0)


def test_distance_turn_jacobians_hand_derived(getkey):
    for _ in range(5):
        x = _pose(getkey())
        u = jnp.array([jr.uniform(getkey(), (), minval=0.1, maxval=2.0), 0.3 * jr.normal(getkey())])
        A, W = _jacobians(models.distance_turn_motion, x, u, jnp.zeros(2))
        th, ud = float(x[2]), float(u[0])
        s, c = math.sin(th), math.cos(th)
        A_hand = np.array([[1, 0, -ud * s], [0, 1, ud * c], [0, 0, 1]])
        W_hand = np.array([[c, -ud * s], [s, ud * c], [0, 1]])
        np.testing.assert_allclose(A, A_hand, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(W, W_hand, rtol=1e-12, atol=1e-12)


def _thrun_velocity(x, v, w, dt):
    """Probabilistic Robotics Table 5.3 mean, G_t, and Table 7.3 V_t (columns d/dv, d/dω)."""
    th = x[2]
    r = v / w
    s0, c0, s1, c1 = math.sin(th), math.cos(th), math.sin(th + w * dt), math.cos(th + w * dt)
    mean = np.array([x[0] - r * s0 + r * s1, x[1] + r * c0 - r * c1, th + w * dt])
    G = np.array([[1, 0, -r * c0 + r * c1], [0, 1, -r * s0 + r * s1], [0, 0, 1]])
    V = np.array(
        [
            [(-s0 + s1) / w, v * (s0 - s1) / w**2 + v * c1 * dt / w],
            [(c0 - c1) / w, -v * (c0 - c1) / w**2 + v * s1 * dt / w],
            [0, dt],
        ]
    )
    return mean, G, V


def test_velocity_motion_matches_thrun_table_5_3(getkey):
    for _ in range(5):
        x = np.asarray(_pose(getkey()))
        v = float(jr.uniform(getkey(), (), minval=0.2, maxval=2.0))
        w = float(jr.uniform(getkey(), (), minval=0.2, maxval=1.5)) * (1 if _ % 2 else -1)
        dt = 0.3
        u = jnp.array([v, w, dt])
        mean, G, V = _thrun_velocity(x, v, w, dt)
        out = models.velocity_motion(x, u, jnp.zeros(2))
        np.testing.assert_allclose(out[:2], mean[:2], rtol=1e-12, atol=1e-12)
        assert abs(float(geometry.angle_diff(out[2], mean[2]))) < 1e-12
        A, W = _jacobians(models.velocity_motion, x, u, jnp.zeros(2))
        np.testing.assert_allclose(A, G, rtol=1e-10, atol=1e-12)
        # w = (w_d, w_θ) perturbs d = v dt and φ = ω dt, so d/dw = (d/dv, d/dω) / dt.
        np.testing.assert_allclose(W, V / dt, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("omega", [0.7, 1e-3, 1e-6, 1e-9, 0.0, -1e-9])
def test_velocity_jacobian_finite_differences(omega, getkey):
    x = _pose(getkey())
    u = jnp.array([1.3, omega, 0.2])
    w0 = jnp.zeros(2)
    A, W = _jacobians(models.velocity_motion, x, u, w0)
    # Differences of the unwrapped heading: compare positions, and θ through angle_diff.
    f_x = lambda xx: _unwrap(models.velocity_motion(xx, u, w0), x[2])
    f_w = lambda ww: _unwrap(models.velocity_motion(x, u, ww), x[2])
    np.testing.assert_allclose(A, finite_difference_jacobian(f_x, x), rtol=1e-7, atol=1e-8)
    np.testing.assert_allclose(W, finite_difference_jacobian(f_w, w0), rtol=1e-7, atol=1e-8)
    assert np.all(np.isfinite(A)) and np.all(np.isfinite(W))
    if abs(omega) <= 1e-6:
        # The straight-line limit of G_t: x' = x + v dt cos θ, y' = y + v dt sin θ.
        d, th = 1.3 * 0.2, float(x[2])
        G0 = np.array([[1, 0, -d * math.sin(th)], [0, 1, d * math.cos(th)], [0, 0, 1]])
        np.testing.assert_allclose(A, G0, atol=2e-6)
        out = models.velocity_motion(x, u, w0)
        np.testing.assert_allclose(
            out[:2], x[:2] + d * jnp.stack([jnp.cos(x[2]), jnp.sin(x[2])]), atol=1e-6
        )


def _unwrap(pose, ref):
    """Pose with θ replaced by ref + wrap(θ - ref): continuous for finite differences."""
    return jnp.stack([pose[0], pose[1], ref + geometry.angle_diff(pose[2], ref)])


def test_velocity_motion_continuous_across_taylor_branch():
    # |φ/2| crosses the float64 Taylor threshold (1e-2) between these points; values and
    # derivatives must agree with the exact arc formula on both sides.
    x = jnp.array([0.3, -0.2, 0.4])
    for phi in [0.02 - 1e-9, 0.02 + 1e-9, 0.5e-3]:
        u = jnp.array([1.0, phi / 0.1, 0.1])
        mean, G, _ = _thrun_velocity(np.asarray(x), 1.0, phi / 0.1, 0.1)
        # atol: Thrun's form (v/ω)(sin(θ + ω dt) - sin θ) itself cancels, ~(v/ω)·eps ≈ 1e-14.
        np.testing.assert_allclose(models.velocity_motion(x, u, _Z2), mean, rtol=1e-13, atol=1e-12)
        A, _ = _jacobians(models.velocity_motion, x, u, _Z2)
        np.testing.assert_allclose(A, G, rtol=1e-9, atol=1e-12)


def test_odometry_motion_matches_gtsam_compose(getkey):
    for _ in range(5):
        x, u, w = _pose(getkey()), _pose(getkey()), 0.1 * jr.normal(getkey(), (3,))
        out = models.odometry_motion(x, u, w)
        inc = np.asarray(u + w)
        ref = gtsam.Pose2(*np.asarray(x)).compose(gtsam.Pose2(*inc))
        np.testing.assert_allclose(out[:2], [ref.x(), ref.y()], rtol=1e-12, atol=1e-12)
        assert abs(float(geometry.angle_diff(out[2], ref.theta()))) < 1e-12
        assert -PI <= float(out[2]) < PI


def test_distance_turn_values_and_wrap():
    x = jnp.array([1.0, 2.0, PI - 0.1])
    out = models.distance_turn_motion(x, jnp.array([2.0, 0.3]), jnp.array([0.1, 0.05]))
    h = PI - 0.1 + 0.05
    expect = [1.0 + 2.1 * math.cos(h), 2.0 + 2.1 * math.sin(h), PI - 0.1 + 0.35 - 2 * PI]
    np.testing.assert_allclose(out, expect, rtol=1e-13)
    assert -PI <= float(out[2]) < PI


def test_motion_bad_shapes_name_argument():
    x = jnp.zeros(3)
    with _bad_input("u", "u must have shape"):
        models.velocity_motion(x, jnp.zeros(2), jnp.zeros(2))
    with _bad_input("w", "w must have shape"):
        models.odometry_motion(x, jnp.zeros(3), jnp.zeros(2))
    with _bad_input("x", "x must have shape"):
        models.distance_turn_motion(jnp.zeros(2), jnp.zeros(2), jnp.zeros(2))
    with _bad_input("alphas", "alphas must have shape"):
        models.velocity_noise_cov(jnp.ones(3), jnp.ones(3))
    with _bad_input("p", "p must have shape"):
        models.range_bearing(x, jnp.zeros(3))
    with _bad_input("x", "x must be a floating-point"):
        models.range_bearing(jnp.zeros(3, dtype=jnp.int32), jnp.zeros(2))


# ----------------------------------------------------------------------------- observations


def test_range_bearing_jacobian_hand_derived(getkey):
    for _ in range(5):
        x = _pose(getkey())
        p = _landmark_near(getkey(), x)
        v = jnp.concatenate([x, p])
        H = jax.jacfwd(lambda v: models.range_bearing(v[:3], v[3:]))(v)
        dx, dy = float(p[0] - x[0]), float(p[1] - x[1])
        d2 = dx * dx + dy * dy
        d = math.sqrt(d2)
        H_hand = np.array(
            [
                [-dx / d, -dy / d, 0, dx / d, dy / d],
                [dy / d2, -dx / d2, -1, -dy / d2, dx / d2],
            ]
        )
        np.testing.assert_allclose(H, H_hand, rtol=1e-12, atol=1e-12)


def test_observations_match_gtsam(getkey):
    for _ in range(5):
        x = _pose(getkey())
        p = _landmark_near(getkey(), x)
        pose = gtsam.Pose2(*np.asarray(x))
        z = models.range_bearing(x, p)
        assert z.shape == (2,)
        np.testing.assert_allclose(z[0], pose.range(np.asarray(p)), rtol=1e-13)
        assert abs(float(geometry.angle_diff(z[1], pose.bearing(np.asarray(p)).theta()))) < 1e-12
        assert models.range_only(x, p).shape == () and models.bearing_only(x, p).shape == ()
        np.testing.assert_allclose(models.range_only(x, p), z[0], rtol=1e-15)
        np.testing.assert_allclose(models.bearing_only(x, p), z[1], rtol=1e-15)
        np.testing.assert_allclose(
            models.relative_position(x, p), pose.transformTo(np.asarray(p)), rtol=1e-12, atol=1e-12
        )


_rb_jit = jax.jit(models.range_bearing)
_inv_jit = jax.jit(models.inverse_range_bearing)

_coord = st.floats(-20.0, 20.0, allow_nan=False)
_angle = st.floats(-PI, PI, allow_nan=False, exclude_max=True)


@settings(max_examples=60, deadline=None)
@given(_coord, _coord, _angle, st.floats(1e-3, 30.0), _angle)
def test_inverse_range_bearing_inverts_range_bearing(px, py, th, r, b):
    x = jnp.array([px, py, th])
    z = jnp.array([r, b])
    p = _inv_jit(x, z)
    z2 = _rb_jit(x, p)
    np.testing.assert_allclose(z2[0], r, rtol=1e-9, atol=1e-12)
    # Half-open: geometry.wrap_angle guards the +π that ((b + π) mod 2π) - π can round to
    # (hypothesis found b = 3.1415926535897927 at θ = 1; see tests/test_geometry.py).
    assert -PI <= float(z2[1]) < PI
    # Bearings near ±π may come back on the other side of the cut: compare wrapped.
    assert abs(float(geometry.angle_diff(z2[1], b))) < 1e-9 / min(r, 1.0)
    np.testing.assert_allclose(_inv_jit(x, z2), p, rtol=1e-9, atol=1e-9)


def test_bearing_wrapped_at_pi():
    x = jnp.array([0.0, 0.0, 0.0])
    above = models.range_bearing(x, jnp.array([-1.0, 1e-12]))  # just above the -x axis
    below = models.range_bearing(x, jnp.array([-1.0, -1e-12]))  # just below it
    np.testing.assert_allclose(above, [1.0, PI - 1e-12], rtol=1e-15)
    np.testing.assert_allclose(below, [1.0, -PI + 1e-12], rtol=1e-15)
    # Heading rotates the cut: robot facing +y (θ = π/2 + e) sees a landmark on -y at about ±π.
    z = models.range_bearing(jnp.array([0.0, 0.0, PI / 2 + 0.1]), jnp.array([0.0, -2.0]))
    np.testing.assert_allclose(z, [2.0, PI - 0.1 - 2 * PI + 2 * PI], rtol=1e-14)
    for th in np.linspace(-3 * PI, 3 * PI, 37):
        b = float(models.bearing_only(jnp.array([0.0, 0.0, th]), jnp.array([-1.0, 0.0])))
        assert -PI <= b < PI
    # The residual wraps too: +π - e measured vs -π + e predicted differ by -2e, not 2π - 2e.
    e = 1e-3
    res = models.range_bearing_residual(jnp.array([3.0, PI - e]), jnp.array([2.5, -PI + e]))
    np.testing.assert_allclose(res, [0.5, -2 * e], rtol=1e-9)


def test_range_bearing_at_zero_range_is_finite():
    x = jnp.array([1.0, -2.0, 0.4])
    p = x[:2]
    z = models.range_bearing(x, p)
    np.testing.assert_allclose(z, [0.0, -0.4], rtol=0, atol=1e-15)  # documented: [0, wrap(-θ)]
    derivs = _derivatives(models.range_bearing, 2)
    value, (Jx, Jp), (Rx, Rp), hess = derivs(x, p)
    np.testing.assert_allclose(value, z, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(Jx, [[0, 0, 0], [0, 0, -1]])
    np.testing.assert_array_equal(Jp, np.zeros((2, 2)))
    np.testing.assert_array_equal(Rx, Jx)
    np.testing.assert_array_equal(Rp, Jp)
    assert _finite(hess)
    # Tiny but non-zero range: still the exact H formula (d = 1e-150, nowhere near overflow of H).
    x0 = jnp.array([0.0, 0.0, 0.4])
    _, (_, H), _, hess = derivs(x0, jnp.array([3e-151, 4e-151]))
    assert np.all(np.isfinite(H))
    np.testing.assert_allclose(H[0], [0.6, 0.8], rtol=1e-6)


# ----------------------------------------------------------------------------- model contract


def _sym(fn):
    """Give a matrix function a symmetrised input, so finite differences stay symmetric."""
    return lambda m: fn(0.5 * (m + m.T))


@dataclasses.dataclass(frozen=True)
class Entry:
    name: str
    fn: Callable
    make: Callable  # key -> tuple of arguments at a random point
    singular: tuple = ()  # tuples of arguments at near-singular points
    # Points where an output angle sits on the ±π cut: every check but check_grads, whose finite
    # differences would straddle the 2π jump of the wrapped output.
    on_cut: tuple = ()

    def __repr__(self):
        return self.name


def _mk_motion(nu, nw, u_fn):
    def make(key):
        k1, k2, k3 = jr.split(key, 3)
        return (_pose(k1), u_fn(k2), 0.05 * jr.normal(k3, (nw,)))

    return make


_u_odom = lambda k: jnp.concatenate([jr.normal(k, (2,)), jnp.array([0.4])])
_u_dt = lambda k: jnp.concatenate([jr.uniform(k, (1,), minval=0.1, maxval=2.0), jnp.array([0.3])])
_u_vel = lambda k: jnp.concatenate([jr.uniform(k, (2,), minval=0.2, maxval=1.5), jnp.array([0.25])])
_NEAR_PI = (PI - 1e-9, -PI + 1e-9)
_Z2 = jnp.zeros(2)
_Z3 = jnp.zeros(3)


def _obs_make(key):
    k1, k2 = jr.split(key)
    x = _pose(k1)
    return (x, _landmark_near(k2, x))


def _obs_singular():
    # Heading at ±π (bearings kept off the cut, so finite differences do not straddle it).
    return tuple(
        (jnp.array([0.5, -0.3, th]), jnp.array([0.5 + 1.0, -0.3 + 2.0])) for th in _NEAR_PI
    )


# A landmark straight behind the robot: bearing on the ±π cut.
_OBS_CUT = ((jnp.array([0.5, -0.3, 0.0]), jnp.array([-1.5, -0.3])),)


def _spd_make(key):
    return (_spd(key, 3),)


def _chol_make(key):
    return (jnp.linalg.cholesky(_spd(key, 3)).T,)


REGISTRY = [
    Entry(
        "odometry_motion",
        models.odometry_motion,
        _mk_motion(3, 3, _u_odom),
        tuple((jnp.array([1.0, 2.0, th]), jnp.array([0.5, 0.1, 0.4]), _Z3) for th in _NEAR_PI),
        tuple((jnp.array([1.0, 2.0, th]), jnp.array([0.5, 0.1, 0.0]), _Z3) for th in _NEAR_PI),
    ),
    Entry(
        "distance_turn_motion",
        models.distance_turn_motion,
        _mk_motion(2, 2, _u_dt),
        tuple((jnp.array([1.0, 2.0, th]), jnp.array([0.7, 0.4]), _Z2) for th in _NEAR_PI),
    ),
    Entry(
        "velocity_motion",
        models.velocity_motion,
        _mk_motion(3, 2, _u_vel),
        (
            (jnp.array([1.0, 2.0, 0.3]), jnp.array([1.0, 1e-9, 0.1]), _Z2),
            (jnp.array([1.0, 2.0, 0.3]), jnp.array([1.0, 0.0, 0.1]), _Z2),
            (jnp.array([1.0, 2.0, 0.3]), jnp.array([1.0, 0.2, 0.1]), _Z2),  # |φ/2| = branch edge
            (jnp.array([1.0, 2.0, PI - 1e-9]), jnp.array([1.0, 4.0, 0.1]), _Z2),
            (jnp.array([1.0, 2.0, -PI + 1e-9]), jnp.array([1.0, -4.0, 0.1]), _Z2),
        ),
        (
            (jnp.array([1.0, 2.0, -PI + 1e-9]), jnp.array([1.0, -1e-9, 0.1]), _Z2),
            (jnp.array([1.0, 2.0, PI - 1e-9]), jnp.array([1.0, 1e-9, 0.1]), _Z2),
        ),
    ),
    Entry(
        "velocity_noise_cov",
        models.velocity_noise_cov,
        lambda k: (
            jnp.array([0.8, -0.5, 0.2]) + 0.1 * jr.normal(k, (3,)),
            jnp.array([0.01, 0.002, 0.003, 0.02]),
        ),
    ),
    Entry("range_bearing", models.range_bearing, _obs_make, _obs_singular(), _OBS_CUT),
    Entry("range_only", models.range_only, _obs_make, _obs_singular(), _OBS_CUT),
    Entry("bearing_only", models.bearing_only, _obs_make, _obs_singular(), _OBS_CUT),
    Entry("relative_position", models.relative_position, _obs_make, _obs_singular(), _OBS_CUT),
    Entry(
        "inverse_range_bearing",
        models.inverse_range_bearing,
        lambda k: (_pose(jr.fold_in(k, 0)), jnp.array([2.0, 0.0]) + jr.uniform(k, (2,), None, -1)),
        tuple((jnp.array([0.5, -0.3, th]), jnp.array([0.0, 0.3])) for th in _NEAR_PI)
        + ((jnp.array([0.5, -0.3, 0.2]), jnp.array([1.0, PI - 1e-9])),),
    ),
    Entry(
        "range_bearing_residual",
        models.range_bearing_residual,
        lambda k: (jnp.array([2.0, 0.5]) + 0.3 * jr.normal(k, (2,)), jnp.array([1.8, 0.2])),
        (
            (jnp.array([2.0, PI - 1e-9]), jnp.array([1.0, -PI + 1e-9])),  # across the cut
            (jnp.array([2.0, -PI + 1e-9]), jnp.array([1.0, PI - 0.5])),
        ),
    ),
    Entry("cov_to_info", _sym(models.cov_to_info), _spd_make),
    Entry("info_to_cov", _sym(models.info_to_cov), _spd_make),
    Entry("sqrt_info_from_cov", _sym(models.sqrt_info_from_cov), _spd_make),
    Entry("sqrt_info_from_info", _sym(models.sqrt_info_from_info), _spd_make),
    Entry("cov_from_sqrt_info", models.cov_from_sqrt_info, _chol_make),
    Entry("validate_cov", _sym(models.validate_cov), _spd_make),
    Entry("diag_cov", models.diag_cov, lambda k: (jr.uniform(k, (3,), minval=0.1, maxval=2.0),)),
]


def _points(entry, key, on_cut=True):
    pts = [entry.make(jr.fold_in(key, i)) for i in range(2)] + list(entry.singular)
    return pts + list(entry.on_cut) if on_cut else pts


def _finite(tree):
    return all(bool(jnp.all(jnp.isfinite(leaf))) for leaf in jax.tree_util.tree_leaves(tree))


@functools.cache
def _derivatives(f, nargs):
    """One jitted function giving value, jacfwd, jacrev and the Hessian (one compile per dtype;
    cached, so the contract test and the zero-range / float32 tests share range_bearing's)."""
    argnums = tuple(range(nargs))

    def all_(*args):
        jf = jax.jacfwd(f, argnums=argnums)(*args)
        jrev = jax.jacrev(f, argnums=argnums)(*args)
        hess = jax.jacfwd(jax.jacrev(f, argnums=argnums), argnums=argnums)(*args)
        return f(*args), jf, jrev, hess

    return jax.jit(all_)


@pytest.mark.parametrize("entry", REGISTRY, ids=repr)
def test_contract_jit_eager_jacfwd_jacrev(entry, getkey):
    """jit equals eager; jacfwd equals jacrev; value, Jacobian and Hessian contain no NaN/inf."""
    pts = _points(entry, getkey())
    derivs = _derivatives(entry.fn, len(pts[0]))
    for args in pts:
        eager = entry.fn(*args)
        jitted, jf, jrev, hess = derivs(*args)
        assert _finite(eager) and _finite(jf) and _finite(hess)
        assert tree_allclose(eager, jitted, rtol=1e-12, atol=1e-12)
        assert tree_allclose(jf, jrev, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("entry", REGISTRY, ids=repr)
def test_contract_vmap_equals_loop(entry, getkey):
    pts = _points(entry, getkey())
    batched = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *pts)
    out = jax.vmap(entry.fn)(*batched)
    loop = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *[entry.fn(*a) for a in pts])
    assert tree_allclose(out, loop, rtol=1e-12, atol=1e-12)


_MATRIX_ENTRIES = {
    "cov_to_info",
    "info_to_cov",
    "sqrt_info_from_cov",
    "sqrt_info_from_info",
    "cov_from_sqrt_info",
    "validate_cov",
}


# The four observation models take the same (x, p) at the same points: checked together below.
_OBS_ENTRIES = {"range_bearing", "range_only", "bearing_only", "relative_position"}


@pytest.mark.parametrize(
    "entry", [e for e in REGISTRY if e.name not in _MATRIX_ENTRIES | _OBS_ENTRIES], ids=repr
)
def test_contract_check_grads(entry, getkey):
    """Second-order fwd and rev derivatives match finite differences (off the ±π cut)."""
    f = jax.jit(entry.fn)  # compiles each derivative once instead of op-by-op dispatch
    for args in _points(entry, getkey(), on_cut=False):
        check_grads(f, args, order=2, modes=("fwd", "rev"))


def test_contract_check_grads_observations(getkey):
    """check_grads for the four observation models as one tuple-valued function of (x, p): every
    output leaf is compared with finite differences separately (one compile instead of four)."""
    entries = [e for e in REGISTRY if e.name in _OBS_ENTRIES]
    assert len(entries) == len(_OBS_ENTRIES)
    assert all(e.make is _obs_make for e in entries)
    f = jax.jit(lambda x, p: tuple(e.fn(x, p) for e in entries))
    for args in _points(entries[0], getkey(), on_cut=False):  # 2 random + heading at ±π
        check_grads(f, args, order=2, modes=("fwd", "rev"))


@pytest.mark.slow
def test_contract_check_grads_matrix_helpers(getkey):
    """The same check for the six matrix helpers, as one function of (SPD matrix, Cholesky
    factor) returning all six outputs: check_grads compares every output leaf against finite
    differences on its own, so this proves what six separate checks do, but the second-order
    Cholesky/triangular-solve rules compile once (~16 s) instead of six times (~11 s each)."""
    entries = [e for e in REGISTRY if e.name in _MATRIX_ENTRIES]
    assert len(entries) == len(_MATRIX_ENTRIES) and all(not e.singular for e in entries)
    spd = [e for e in entries if e.make is _spd_make]
    chol = [e for e in entries if e.make is _chol_make]
    assert len(spd) + len(chol) == len(entries)

    @jax.jit
    def all_helpers(m, L):
        return tuple(e.fn(m) for e in spd) + tuple(e.fn(L) for e in chol)

    for i in range(2):  # the same two random points as _points gives each entry
        key = jr.fold_in(getkey(), i)
        m, L = _spd_make(key)[0], _chol_make(jr.fold_in(key, 1))[0]
        check_grads(all_helpers, (m, L), order=2, modes=("fwd", "rev"))


# ----------------------------------------------------------------------------- velocity noise


def _end_cov(v, omega, T, N, alphas, Q_const=None):
    """Propagate Σ ← A Σ Aᵀ + W Q Wᵀ over N steps of dt = T/N along one arc (lax.scan)."""
    u = jnp.array([v, omega, T / N])
    Q = models.velocity_noise_cov(u, alphas, floor=0.0) if Q_const is None else Q_const

    def step(carry, _):
        x, S = carry
        A, W = models.jacobians(models.velocity_motion, x, u, _Z2)
        return (models.velocity_motion(x, u, _Z2), A @ S @ A.T + W @ Q @ W.T), None

    (x, S), _ = jax.lax.scan(step, (jnp.array([0.0, 0.0, 0.3]), jnp.zeros((3, 3))), None, length=N)
    return x, S


_end_cov_jit = jax.jit(_end_cov, static_argnums=(3,))
_ALPHAS = jnp.array([0.01, 0.002, 0.003, 0.02])


def _rel(a, b):
    return float(jnp.linalg.norm(a - b) / jnp.linalg.norm(b))


def test_velocity_noise_straight_line_closed_form():
    # Straight line of length L = 4 m from heading θ0 = 0.3 with per-metre variances a1 (distance)
    # and a3 (angle). By hand, in the (along, across, θ) frame, for N steps of l = L/N: the step-k
    # angle noise offsets the chord by l/2 and every later step by l, so
    #   var(across) = a3 l³ Σ_{j=1..N} (j - 1/2)² = a3 L³/3 (1 - 1/(4N²)),
    #   cov(across, θ) = a3 l² Σ (j - 1/2) = a3 L²/2,  var(θ) = a3 L,  var(along) = a1 L.
    a1, a3, L, th0 = 0.01, 0.003, 4.0, 0.3
    R = np.array([[math.cos(th0), -math.sin(th0), 0], [math.sin(th0), math.cos(th0), 0], [0, 0, 1]])
    for N in (10, 1000):
        _, S = _end_cov_jit(1.0, 0.0, L, N, _ALPHAS)
        local = np.array(
            [
                [a1 * L, 0, 0],
                [0, a3 * L**3 / 3 * (1 - 1 / (4 * N**2)), a3 * L**2 / 2],
                [0, a3 * L**2 / 2, a3 * L],
            ]
        )
        np.testing.assert_allclose(S, R @ local @ R.T, rtol=1e-10, atol=1e-14)


def test_velocity_noise_is_rate_invariant_and_constant_noise_is_not():
    # One arc (v = 1 m/s, ω = 0.5 rad/s, T = 4 s) driven at 10 and at 1000 commands.
    # Tolerance: the step-wise propagation is a midpoint-rule discretisation of the continuous
    # covariance integral, so it converges as O(dt²); for the straight line the exact relative
    # gap is 1/(4N²) = 2.5e-3 at N = 10 (test above). We allow 1e-2, and check that the gap
    # shrinks ~100x from N = 10 to N = 100 (the second-order convergence that justifies it).
    T, N_coarse, N_fine = 4.0, 10, 1000
    _, S10 = _end_cov_jit(1.0, 0.5, T, N_coarse, _ALPHAS)
    _, S100 = _end_cov_jit(1.0, 0.5, T, 100, _ALPHAS)
    _, S1000 = _end_cov_jit(1.0, 0.5, T, N_fine, _ALPHAS)
    tol = 1e-2
    gap10, gap100 = _rel(S10, S1000), _rel(S100, S1000)
    assert gap10 < tol
    assert gap100 < gap10 / 50
    assert np.all(np.linalg.eigvalsh(S1000) > 0)

    # Contrast: the same check with a constant per-step Q (the coarse step's Q reused at every
    # fine step) fails: 100x as many steps of the same noise give ~100x the covariance.
    Q_coarse = models.velocity_noise_cov(jnp.array([1.0, 0.5, T / N_coarse]), _ALPHAS, floor=0.0)
    _, C10 = _end_cov_jit(1.0, 0.5, T, N_coarse, _ALPHAS, Q_coarse)
    _, C1000 = _end_cov_jit(1.0, 0.5, T, N_fine, _ALPHAS, Q_coarse)
    assert _rel(C10, S10) < 1e-14  # same Q at the coarse rate, so the same end covariance
    assert not _rel(C10, C1000) < tol
    ratio = float(jnp.trace(C1000) / jnp.trace(C10))
    assert 50 < ratio < 150


def test_velocity_noise_cov_values_and_floor():
    u = jnp.array([2.0, -0.5, 0.1])  # |v dt| = 0.2 m, |ω dt| = 0.05 rad
    Q = models.velocity_noise_cov(u, jnp.array([0.1, 0.2, 0.3, 0.4]), floor=jnp.array([1e-6, 2e-6]))
    np.testing.assert_allclose(
        Q, np.diag([0.1 * 0.2 + 0.2 * 0.05 + 1e-6, 0.3 * 0.2 + 0.4 * 0.05 + 2e-6]), rtol=1e-14
    )
    Q0 = models.velocity_noise_cov(jnp.array([0.0, 0.0, 0.1]), jnp.ones(4))
    np.testing.assert_allclose(Q0, 1e-12 * np.eye(2), rtol=1e-14)
    with _bad_input("floor", "floor"):
        models.velocity_noise_cov(u, jnp.ones(4), floor=jnp.ones(3))


# ----------------------------------------------------------------------------- noise helpers


@jax.jit
def _noise_bundle(cov, q):
    info = models.cov_to_info(cov)
    R = models.sqrt_info_from_cov(cov)
    return (
        info,
        models.info_to_cov(info),
        R,
        models.sqrt_info_from_info(info),
        models.cov_from_sqrt_info(R),
        models.cov_from_sqrt_info(q @ R),
        models.validate_cov(cov),
    )


# n = 1 (scalar edge case) and n = 3 (the pose size, shared with test_float32's compile)
@pytest.mark.parametrize("n", [1, 3])
def test_noise_round_trips_and_oracles(n, getkey):
    cov = _spd(getkey(), n, cond=100.0)
    q, _ = jnp.linalg.qr(jr.normal(getkey(), (n, n)))
    info, cov_back, R, R_info, cov_R, cov_qR, validated = _noise_bundle(cov, q)
    np.testing.assert_allclose(info, np.linalg.inv(np.asarray(cov)), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(cov_back, cov, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(R, np.triu(R), atol=0)  # upper triangular
    assert np.all(np.diag(R) > 0)
    np.testing.assert_allclose(R.T @ R, np.linalg.inv(np.asarray(cov)), rtol=1e-10, atol=1e-12)
    gt_R = gtsam.noiseModel.Gaussian.Covariance(np.asarray(cov)).R()
    np.testing.assert_allclose(R, gt_R, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(R_info, R, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(cov_R, cov, rtol=1e-10, atol=1e-12)
    # A non-triangular square root (rotated R) gives the same covariance.
    np.testing.assert_allclose(cov_qR, cov, rtol=1e-9, atol=1e-12)
    # Whitening: ‖R r‖² = rᵀ Σ⁻¹ r (NumPy solve as the oracle).
    for _ in range(3):
        r = jr.normal(getkey(), (n,))
        maha = float(np.asarray(r) @ np.linalg.solve(np.asarray(cov), np.asarray(r)))
        np.testing.assert_allclose(float(jnp.sum((R @ r) ** 2)), maha, rtol=1e-10)
    np.testing.assert_array_equal(validated, cov)


def test_noise_helpers_vmap_and_diag(getkey):
    covs = jnp.stack([_spd(getkey(), 3) for _ in range(4)])
    Rs = jax.jit(jax.vmap(models.sqrt_info_from_cov))(covs)
    for c, R in zip(covs, Rs):
        np.testing.assert_allclose(R.T @ R, np.linalg.inv(np.asarray(c)), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(models.diag_cov(jnp.array([0.1, 2.0])), np.diag([0.01, 4.0]))
    for bad in (jnp.array([0.1, 0.0]), jnp.array([0.1, -1.0]), jnp.array([jnp.nan, 1.0])):
        with _bad_input("sigmas", "sigmas"):
            models.diag_cov(bad)
    with _bad_input("sigmas", "sigmas"):
        models.diag_cov(jnp.ones((2, 2)))


def test_near_singular_pd_is_accepted(getkey):
    # Eigenvalue ratio 1e-12 (INTEL's information matrices reach ~4e-12): PD, must pass.
    q, _ = jnp.linalg.qr(jr.normal(getkey(), (3, 3)))
    lam = jnp.array([2.7e12, 3.0e6, 2.7])
    info = q @ jnp.diag(lam) @ q.T
    info = 0.5 * (info + info.T)
    np.testing.assert_array_equal(models.validate_cov(info, "info"), info)
    R = models.sqrt_info_from_info(info)
    np.testing.assert_allclose(R.T @ R, info, rtol=1e-9, atol=1e-9 * 2.7e12)
    cov = models.info_to_cov(info)
    # Accuracy is limited by conditioning: compare in the eigenbasis, where it is diagonal.
    # (relative error up to κ·eps ≈ 2.7e12 · 1.1e-16 ≈ 3e-4 in the worst direction).
    np.testing.assert_allclose(jnp.diag(q.T @ cov @ q), 1.0 / lam, rtol=1e-3)
    jax.jit(models.validate_cov)(info)  # the traced path accepts it too
    Rc = jax.jit(models.sqrt_info_from_cov)(cov)
    r = jr.normal(getkey(), (3,))
    maha = float(np.asarray(r) @ np.asarray(info) @ np.asarray(r))
    np.testing.assert_allclose(float(jnp.sum((Rc @ r) ** 2)), maha, rtol=1e-5)


@pytest.mark.data
def test_intel_information_matrices_validate(datasets):
    path = datasets / "posegraph" / "input_INTEL_g2o.g2o"
    rows = [
        [float(t) for t in line.split()[6:12]]
        for line in path.read_text().splitlines()
        if line.startswith("EDGE_SE2")
    ]
    a = np.array(rows)
    info = np.stack(
        [a[:, [0, 1, 2]], a[:, [1, 3, 4]], a[:, [2, 4, 5]]], axis=1
    )  # upper triangle I11 I12 I13 I22 I23 I33 -> full
    assert info.shape == (1483, 3, 3)
    eig = np.linalg.eigvalsh(info)
    assert eig.min(axis=1).min() / eig.max(axis=1).max() < 1e-11  # really near-singular
    R = jax.jit(jax.vmap(models.sqrt_info_from_info))(jnp.asarray(info))
    np.testing.assert_allclose(
        jnp.einsum("kji,kjl->kil", R, R), info, rtol=1e-9, atol=1e-9 * float(np.abs(info).max())
    )


_BAD = [
    ("non-symmetric", np.array([[2.0, 0.5], [0.0, 1.0]]), "is not symmetric"),
    ("indefinite", np.array([[1.0, 2.0], [2.0, 1.0]]), "is not positive definite"),
    ("singular", np.array([[1.0, 1.0], [1.0, 1.0]]), "is not positive definite"),
    ("negative", -np.eye(2), "is not positive definite"),
    ("nan", np.array([[1.0, np.nan], [np.nan, 1.0]]), "contains NaN or inf"),
    ("inf", np.array([[np.inf, 0.0], [0.0, 1.0]]), "contains NaN or inf"),
]
_FNS = [
    (models.cov_to_info, "cov"),
    (models.info_to_cov, "info"),
    (models.sqrt_info_from_cov, "cov"),
    (models.sqrt_info_from_info, "info"),
    (lambda m: models.validate_cov(m, "edge 7 information"), "edge 7 information"),
]


@pytest.mark.parametrize("fn,argname", _FNS)
@pytest.mark.parametrize("case,m,msg", _BAD, ids=[b[0] for b in _BAD])
def test_bad_matrices_rejected_eagerly(fn, argname, case, m, msg):
    with pytest.raises(ValueError, match=f"^{argname} {msg}"):
        fn(m)
    with pytest.raises(ValueError, match=f"^{argname} {msg}"):
        fn(jnp.asarray(m))  # a concrete JAX array, too


@pytest.mark.parametrize("case,m,msg", _BAD, ids=[b[0] for b in _BAD])
def test_bad_matrices_rejected_under_jit_and_vmap(case, m, msg):
    with pytest.raises(Exception, match=f"cov {msg}"):
        jax.block_until_ready(jax.jit(models.cov_to_info)(m))
    with pytest.raises(Exception, match=f"info {msg}"):
        jax.block_until_ready(eqx.filter_jit(models.sqrt_info_from_info)(jnp.asarray(m)))
    good = np.eye(2)
    with pytest.raises(Exception, match=f"cov {msg}"):
        jax.block_until_ready(jax.jit(jax.vmap(models.validate_cov))(np.stack([good, m])))


def test_bad_shapes_and_sqrt_info_rejected():
    for shape in [(3,), (2, 3), (0, 0), (2, 2, 2)]:
        with _bad_input("cov", r"^cov must be a square"):
            models.cov_to_info(np.ones(shape))
        with _bad_input("info", r"^info must be a square"):
            jax.jit(models.info_to_cov)(np.ones(shape))  # shapes are checked at trace time
        with _bad_input("sqrt_info", r"^sqrt_info must be a square"):
            models.cov_from_sqrt_info(np.ones(shape))
    with _bad_input("cov", "^cov must be a floating-point"):
        models.validate_cov(np.eye(2, dtype=np.int32))
    with _bad_input("sqrt_info", "^sqrt_info is singular"):
        models.cov_from_sqrt_info(np.array([[1.0, 2.0], [0.0, 0.0]]))
    with _bad_input("sqrt_info", "^sqrt_info contains NaN"):
        models.cov_from_sqrt_info(np.array([[1.0, np.nan], [0.0, 1.0]]))
    with pytest.raises(Exception, match="sqrt_info is singular"):
        jax.block_until_ready(jax.jit(models.cov_from_sqrt_info)(np.zeros((2, 2))))


def test_symmetry_tolerance_is_relative():
    big = 1e6 * np.array([[2.0, 0.5], [0.5, 1.0]])
    ok = big + np.array([[0.0, 1e-3], [0.0, 0.0]])  # 5e-10 relative asymmetry: round-off
    models.validate_cov(ok)
    with pytest.raises(ValueError, match="not symmetric"):
        models.validate_cov(big + np.array([[0.0, 1e2], [0.0, 0.0]]))  # 5e-5 relative
    models.validate_cov(big + np.array([[0.0, 1e2], [0.0, 0.0]]), rtol=1e-4)


def test_float32(getkey):
    cov64 = _spd(getkey(), 3, cond=100.0)
    q64, _ = jnp.linalg.qr(jr.normal(getkey(), (3, 3)))
    out32 = _noise_bundle(cov64.astype(jnp.float32), q64.astype(jnp.float32))
    out64 = _noise_bundle(cov64, q64)
    for a, b in zip(out32, out64):
        assert a.dtype == jnp.float32
        np.testing.assert_allclose(a, b, rtol=2e-4, atol=2e-5)
    with pytest.raises(ValueError, match="^cov is not positive definite"):
        models.cov_to_info(np.array([[1.0, 2.0], [2.0, 1.0]], dtype=np.float32))
    with pytest.raises(ValueError, match="^info is not symmetric"):
        models.info_to_cov(np.array([[1.0, 1e-2], [0.0, 1.0]], dtype=np.float32))

    # Models in float32: dtype kept, values close to float64, finite at ω = 0 and at zero range.
    @jax.jit
    def vel(x, u, w):
        return (models.velocity_motion(x, u, w), *models.jacobians(models.velocity_motion, x, u, w))

    x32 = jnp.array([1.0, 2.0, 3.1], dtype=jnp.float32)
    for omega in (0.5, 1e-9, 0.0):
        u = jnp.array([1.0, omega, 0.1])
        out, A, W = vel(x32, u.astype(jnp.float32), jnp.zeros(2, jnp.float32))
        out64, A64, W64 = vel(x32.astype(jnp.float64), u, _Z2)
        assert out.dtype == A.dtype == W.dtype == jnp.float32
        np.testing.assert_allclose(out, out64, rtol=1e-6)
        np.testing.assert_allclose(A, A64, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(W, W64, rtol=1e-5, atol=1e-6)
    u32 = jnp.array([1.0, 0.5, 0.1], jnp.float32)
    Q = models.velocity_noise_cov(u32, _ALPHAS.astype(jnp.float32))
    assert Q.dtype == jnp.float32
    derivs = _derivatives(models.range_bearing, 2)
    for p32 in (x32[:2], jnp.array([4.0, -1.0], jnp.float32)):  # zero range and a generic point
        value, jf, jrev, hess = derivs(x32, p32)
        assert value.dtype == jnp.float32 and _finite((value, jf, jrev, hess))
        assert tree_allclose(jf, jrev, rtol=1e-5, atol=1e-6)
    _, (_, H), _, _ = derivs(x32, jnp.array([4.0, -1.0], jnp.float32))
    _, (_, H64), _, _ = derivs(x32.astype(jnp.float64), jnp.array([4.0, -1.0]))
    np.testing.assert_allclose(H, H64, rtol=1e-5, atol=1e-6)
