"""SE(2) geometry: closed forms, group identities (hypothesis), derivatives, wrap behaviour."""

import math

import gtsam
import hypothesis.strategies as st
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import example, given, settings
from jax.test_util import check_grads

from jaxslam import geometry as g

finite = dict(allow_nan=False, allow_infinity=False)
coord = st.floats(-50.0, 50.0, **finite)
angle = st.floats(-math.pi, math.pi, **finite, exclude_max=True)
# angles away from the ±π seam, where a wrapped comparison would be ambiguous by 2π
inner_angle = st.floats(-3.0, 3.0, **finite)
poses = st.tuples(coord, coord, angle).map(lambda t: jnp.array(t, dtype=jnp.float64))

# jit once, reuse across hypothesis examples (compile time dominates otherwise)
compose = jax.jit(g.compose)
between = jax.jit(g.between)
inverse = jax.jit(g.inverse)
exp = jax.jit(g.exp)
log = jax.jit(g.log)
tf_from = jax.jit(g.transform_from)
tf_to = jax.jit(g.transform_to)


def assert_pose_close(a, b, atol=1e-9):
    a, b = np.asarray(a), np.asarray(b)
    np.testing.assert_allclose(a[:2], b[:2], atol=atol, rtol=0)
    dth = (a[2] - b[2] + np.pi) % (2 * np.pi) - np.pi
    assert abs(dth) < atol, (a, b)


def gtsam_pose(p):
    return gtsam.Pose2(float(p[0]), float(p[1]), float(p[2]))


def np_pose(P):
    return np.array([P.x(), P.y(), P.theta()])


# ---------------------------------------------------------------- closed forms and gtsam oracle
def test_compose_closed_form():
    a = jnp.array([1.0, 2.0, jnp.pi / 2])
    b = jnp.array([3.0, 0.0, jnp.pi / 2])
    # rotate (3, 0) by 90° -> (0, 3), add (1, 2); angles add to π which wraps to -π
    assert_pose_close(g.compose(a, b), [1.0, 5.0, -np.pi])
    assert float(g.compose(a, b)[2]) == pytest.approx(-np.pi)


def test_wrap_angle_range():
    th = jnp.linspace(-20.0, 20.0, 4001)
    w = g.wrap_angle(th)
    assert bool(jnp.all(w >= -jnp.pi)) and bool(jnp.all(w < jnp.pi))
    np.testing.assert_allclose(np.cos(w), np.cos(th), atol=1e-12)
    np.testing.assert_allclose(np.sin(w), np.sin(th), atol=1e-12)
    assert float(g.wrap_angle(jnp.pi)) == pytest.approx(-np.pi)
    assert float(g.angle_diff(3.1, -3.1)) == pytest.approx(6.2 - 2 * np.pi)


def test_wrap_angle_never_returns_plus_pi():
    # ((θ + π) mod 2π) − π rounds to exactly +π for θ one ulp below −π: θ + π is a tiny negative
    # number whose mod 2π rounds up to 2π. The half-open range [−π, π) must hold there too.
    below = np.nextafter(-np.pi, -np.inf)  # -3.1415926535897936
    near = np.array([below, np.nextafter(below, -np.inf), 3.1415926535897927, np.pi, -np.pi])
    w = np.asarray(g.wrap_angle(jnp.asarray(near)))
    assert np.all(w >= -np.pi) and np.all(w < np.pi), w
    # same angle on the circle: within a few ulps of θ modulo 2π
    np.testing.assert_allclose(np.cos(w), np.cos(near), atol=1e-15)
    np.testing.assert_allclose(np.sin(w), np.sin(near), atol=1e-15)
    assert float(g.wrap_angle(below)) == pytest.approx(-np.pi, abs=1e-15)
    # the derivative is still 1 at the corrected point (and next to it)
    for th in (below, 3.1415926535897927, 0.3):
        assert float(jax.grad(g.wrap_angle)(th)) == 1.0
    # float32 (x64 off in library users): the same guard, on the float32 value of π
    w32 = np.asarray(g.wrap_angle(jnp.asarray(near, dtype=jnp.float32)))
    pi32 = np.float32(np.pi)
    assert w32.dtype == np.float32 and np.all(w32 >= -pi32) and np.all(w32 < pi32), w32


def test_bearing_wrap_regression_from_hypothesis():
    # tests/test_models.py's round trip found this: bearing b = 3.1415926535897927 at θ = 1
    # gives wrap(atan2(dy, dx) − θ) with the argument one ulp below −π, which used to wrap to +π.
    from jaxslam import models

    x = jnp.array([0.0, 0.0, 1.0])
    b = 3.1415926535897927
    p = jnp.array([0.5 * math.cos(1.0 + b), 0.5 * math.sin(1.0 + b)])  # oracle: closed form
    z = models.range_bearing(x, p)
    assert -math.pi <= float(z[1]) < math.pi
    assert abs(float(g.angle_diff(z[1], b))) < 1e-12
    bo = float(models.bearing_only(x, p))
    assert -math.pi <= bo < math.pi


def _log_closed_form(p):
    """Independent numpy oracle for log: v = V(θ)⁻¹ t, V⁻¹ = [[a, θ/2], [-θ/2, a]] with the exact
    a = (θ/2) / tan(θ/2) (no cancellation at tiny θ, unlike gtsam's form; a = 1 at θ = 0)."""
    x, y, th = (float(v) for v in p)
    # below 1e-150, 1 - θ²/12 rounds to 1 (and θ/2 may underflow to 0 for subnormal θ)
    a = 1.0 if abs(th) < 1e-150 else (0.5 * th) / math.tan(0.5 * th)
    return np.array([a * x + 0.5 * th * y, -0.5 * th * x + a * y, th])


def _exp_closed_form(xi):
    """Independent numpy oracle for exp: t = V(ω) v, V = [[A, -B], [B, A]], with the exact
    A = sin ω / ω and B = (1 - cos ω) / ω written as 2 sin²(ω/2) / ω (cancellation-free)."""
    vx, vy, w = (float(v) for v in xi)
    A, B = (1.0, 0.0) if w == 0.0 else (math.sin(w) / w, 2.0 * math.sin(0.5 * w) ** 2 / w)
    return np.array([A * vx - B * vy, B * vx + A * vy, w])


# gtsam's Logmap/Expmap evaluate (R·t - t)/θ-type differences, which cancel catastrophically for
# tiny |θ|: their own rounding error is ~ε·|t|/|θ| (ε = 2.2e-16), > 1e-7 once |θ| < ~1e-7 at
# |t| ~ 50 (hypothesis found x=34.3, y=-40.6, θ=-1.24e-10, where gtsam is off by 2.8e-5 while
# our Taylor branch is exact to 1e-15). There the oracle is the closed-form series instead;
# above _GTSAM_OK (|t| ≤ 71 here) gtsam's error is ≤ 71·4ε/1e-6 ≈ 6e-8 < atol.
_GTSAM_OK = 1e-6


@settings(max_examples=40, deadline=None)
@given(poses, poses)
@example(
    jnp.array([34.31529840464023, -40.633731114210526, -1.2409604118433102e-10]),
    jnp.array([1.0, 2.0, 0.5]),
)
def test_against_gtsam(a, b):
    A, B = gtsam_pose(a), gtsam_pose(b)
    assert_pose_close(compose(a, b), np_pose(A.compose(B)), atol=1e-9)
    assert_pose_close(between(a, b), np_pose(A.between(B)), atol=1e-9)
    assert_pose_close(inverse(a), np_pose(A.inverse()), atol=1e-9)
    xi = np.asarray(log(a))
    well_conditioned = abs(float(a[2])) >= _GTSAM_OK
    if abs(float(a[2])) < np.pi - 1e-9:  # on the seam gtsam says +π where we say -π
        ref = gtsam.Pose2.Logmap(A) if well_conditioned else _log_closed_form(a)
        np.testing.assert_allclose(xi, ref, atol=1e-7)
    ref = np_pose(gtsam.Pose2.Expmap(xi)) if well_conditioned else _exp_closed_form(xi)
    assert_pose_close(exp(jnp.asarray(xi)), ref, atol=1e-7)
    p = np.asarray(b[:2])
    np.testing.assert_allclose(tf_from(a, b[:2]), A.transformFrom(gtsam.Point2(*p)), atol=1e-9)
    np.testing.assert_allclose(tf_to(a, b[:2]), A.transformTo(gtsam.Point2(*p)), atol=1e-9)


def test_log_exp_tiny_angle_against_closed_form():
    """The regime where gtsam is ill-conditioned, checked deterministically (incl. θ = 0)."""
    rng = np.random.default_rng(7)
    for th in (0.0, 1e-300, -1.24e-10, 3e-9, -5e-8, 9e-7):
        a = np.array([*rng.uniform(-50, 50, 2), th])
        xi = np.asarray(log(jnp.asarray(a)))
        np.testing.assert_allclose(xi, _log_closed_form(a), atol=1e-12, rtol=0)
        np.testing.assert_allclose(exp(jnp.asarray(xi)), _exp_closed_form(xi), atol=1e-12, rtol=0)


# ---------------------------------------------------------------- group identities (properties)
@settings(max_examples=80, deadline=None)
@given(poses, poses)
def test_between_inverts_compose(a, d):
    assert_pose_close(between(a, compose(a, d)), d, atol=1e-8)
    assert_pose_close(compose(a, between(a, d)), d, atol=1e-8)


@settings(max_examples=80, deadline=None)
@given(poses, poses, poses)
def test_compose_associative(a, b, c):
    assert_pose_close(compose(compose(a, b), c), compose(a, compose(b, c)), atol=1e-8)


@settings(max_examples=80, deadline=None)
@given(poses)
def test_inverse_identities(a):
    assert_pose_close(compose(a, inverse(a)), [0.0, 0.0, 0.0])
    assert_pose_close(compose(inverse(a), a), [0.0, 0.0, 0.0])
    assert_pose_close(inverse(inverse(a)), a)
    assert_pose_close(between(a, a), [0.0, 0.0, 0.0])


@settings(max_examples=80, deadline=None)
@given(st.tuples(coord, coord, inner_angle).map(lambda t: jnp.array(t, dtype=jnp.float64)))
def test_log_exp_roundtrip(xi):
    np.testing.assert_allclose(log(exp(xi)), xi, atol=1e-8)


@settings(max_examples=80, deadline=None)
@given(poses)
def test_exp_log_roundtrip(a):
    assert_pose_close(exp(log(a)), a, atol=1e-8)


@settings(max_examples=80, deadline=None)
@given(poses, st.tuples(coord, coord).map(lambda t: jnp.array(t, dtype=jnp.float64)))
def test_transform_to_inverts_transform_from(a, p):
    np.testing.assert_allclose(tf_to(a, tf_from(a, p)), p, atol=1e-8)
    # transform_to(a, p) == transform_from(a⁻¹, p)
    np.testing.assert_allclose(tf_to(a, p), tf_from(inverse(a), p), atol=1e-8)


@pytest.mark.parametrize("w", [0.0, 1e-12, 1e-7, -1e-7, 9.99e-5, 1.01e-4, 0.3, -2.0, 3.1])
def test_exp_log_branches_match_series(w):
    """Both branches agree with gtsam on each side of the Taylor threshold and at 0."""
    xi = np.array([0.7, -1.3, w])
    np.testing.assert_allclose(g.exp(jnp.asarray(xi)), np_pose(gtsam.Pose2.Expmap(xi)), atol=1e-13)
    P = gtsam.Pose2(0.7, -1.3, w)
    np.testing.assert_allclose(g.log(jnp.array([0.7, -1.3, w])), gtsam.Pose2.Logmap(P), atol=1e-13)


def test_log_near_pi_is_finite_and_inverts():
    # at the ±π seam the tangent vector jumps (θ by 2π, the translation part with it), but both
    # sides are finite and exp maps each back to its own pose
    for th in (np.pi - 1e-9, -np.pi + 1e-9, -np.pi):
        T = jnp.array([1.0, 0.5, th])
        xi = g.log(T)
        assert bool(jnp.all(jnp.isfinite(xi)))
        assert_pose_close(g.exp(xi), T, atol=1e-8)


def test_bad_shape_is_a_clear_error():
    with pytest.raises(ValueError, match=r"shape \(3,\)"):
        g.compose(jnp.zeros(2), jnp.zeros(3))
    with pytest.raises(ValueError, match="tangent"):
        g.exp(jnp.zeros(4))


# ---------------------------------------------------------------- derivatives, jit, vmap
FUNCS = {
    "compose": (g.compose, 2),
    "between": (g.between, 2),
    "inverse": (g.inverse, 1),
    "exp": (g.exp, 1),
    "log": (g.log, 1),
    "transform_from": (g.transform_from, 2),
    "transform_to": (g.transform_to, 2),
}


def _args(name, theta):
    a = jnp.array([0.4, -1.2, theta])
    b = jnp.array([1.0, 0.5, 0.2])
    if name.startswith("transform"):
        return (a, jnp.array([2.0, -0.7]))
    return (a, b)[: FUNCS[name][1]]


# generic point, the Taylor branch, exactly zero, near the ±π wrap, and on it. Finite
# differences (check_grads) must not straddle the wrap, where the wrapped angle jumps by 2π, so
# they run only at points further than their step from ±π; jacfwd/jacrev run everywhere.
THETAS = [0.7, 1e-7, 0.0, np.pi - 1e-2, -np.pi + 1e-2, np.pi - 1e-12, -np.pi]


@pytest.mark.parametrize("name", sorted(FUNCS))
def test_derivatives(name):
    # one test per function, all θ in a loop: the shapes are the same for every θ, so the jitted
    # function and its jacobians compile once per function instead of running eagerly 7 times
    f, nargs = FUNCS[name]
    fj = jax.jit(f)
    jacs = [
        (jax.jit(jax.jacfwd(f, argnums=k)), jax.jit(jax.jacrev(f, argnums=k))) for k in range(nargs)
    ]
    for theta in THETAS:
        args = _args(name, theta)
        if abs(theta) < np.pi - 1e-3:
            check_grads(fj, args, order=2, modes=("fwd", "rev"), atol=1e-5, rtol=1e-5)
        for jfwd, jrev in jacs:
            jf, jr_ = jfwd(*args), jrev(*args)
            assert bool(jnp.all(jnp.isfinite(jf))), (name, theta)
            np.testing.assert_allclose(jf, jr_, atol=1e-12, err_msg=f"{name} θ={theta}")


@pytest.mark.parametrize("name", sorted(FUNCS))
def test_jit_and_vmap_agree(name):
    f, _ = FUNCS[name]
    rng = np.random.default_rng(3)
    batch = []
    for th in [0.3, 1e-9, 0.0, np.pi - 1e-9, -np.pi]:
        args = _args(name, th)
        batch.append(tuple(jnp.asarray(x + 0.1 * rng.standard_normal(x.shape)) for x in args))
    stacked = tuple(jnp.stack(col) for col in zip(*batch))
    out_vmap = jax.jit(jax.vmap(f))(*stacked)
    for i, args in enumerate(batch):
        eager = f(*args)
        np.testing.assert_allclose(jax.jit(f)(*args), eager, atol=1e-12)
        np.testing.assert_allclose(out_vmap[i], eager, atol=1e-12)
    assert bool(jnp.all(jnp.isfinite(out_vmap)))


def test_float32_works():
    a = jnp.array([0.4, -1.2, 1e-5], dtype=jnp.float32)
    b = jnp.array([1.0, 0.5, 0.2], dtype=jnp.float32)
    # the module's jitted maps: one float32 compile each instead of op-by-op dispatch
    for f in (compose, between):
        assert f(a, b).dtype == jnp.float32
    xi = log(a)
    assert xi.dtype == jnp.float32
    np.testing.assert_allclose(exp(xi), a, atol=1e-5)
    grad = jax.jit(jax.grad(lambda p: jnp.sum(g.log(p))))(a)
    assert bool(jnp.all(jnp.isfinite(grad)))


def test_wrap_angle_keeps_in_range_values_bit_exact():
    th = np.random.default_rng(0).uniform(-np.pi, np.pi, 1000)
    np.testing.assert_array_equal(np.asarray(g.wrap_angle(jnp.asarray(th))), th)
    assert float(g.wrap_angle(-0.3)) == -0.3
    th32 = th.astype(np.float32)
    th32 = th32[(th32 >= np.float32(-np.pi)) & (th32 < np.float32(np.pi))]
    np.testing.assert_array_equal(np.asarray(g.wrap_angle(jnp.asarray(th32))), th32)
    assert float(jax.grad(g.wrap_angle)(0.5)) == 1.0
