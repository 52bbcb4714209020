"""Histogram filter: the classic 5-cell closed forms, boundaries, a multimodal belief, 2D."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import finite_difference_jvp
from hypothesis import given, settings, strategies as st
from jaxtyping import TypeCheckError

from jaxslam import localization as loc

GREEN, RED = 0, 1
WORLD = jnp.array([GREEN, RED, RED, GREEN, GREEN])
KERNEL = jnp.array([0.1, 0.8, 0.1])  # undershoot, exact, overshoot


def test_sense_red_closed_form():
    p = jnp.full(5, 0.2)
    post = loc.sense(p, loc.match_likelihood(WORLD, RED, 0.6, 0.2))
    # red cells 0.2 * 0.6 = 0.12, green 0.2 * 0.2 = 0.04, total 0.36: 1/3 and 1/9
    np.testing.assert_allclose(post, [1 / 9, 1 / 3, 1 / 3, 1 / 9, 1 / 9], rtol=1e-12)


def test_exact_and_inexact_move_closed_forms():
    exact = jnp.array([0.0, 1.0, 0.0])
    p = jnp.array([0.0, 1.0, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(loc.move(p, exact, 1), [0, 0, 1, 0, 0])
    np.testing.assert_allclose(loc.move(p, exact, -2), [0, 0, 0, 0, 1])  # cyclic wrap
    np.testing.assert_allclose(loc.move(p, KERNEL, 2), [0, 0, 0.1, 0.8, 0.1])
    q = jnp.array([0.0, 0.5, 0.0, 0.5, 0.0])
    np.testing.assert_allclose(loc.move(q, KERNEL, 2), [0.4, 0.05, 0.05, 0.4, 0.1])
    # uniform is a fixed point of any cyclic move
    np.testing.assert_allclose(loc.move(jnp.full(5, 0.2), KERNEL, 3), jnp.full(5, 0.2))
    # clamp: the robot stops at the end wall; mass piles up in the last cell
    np.testing.assert_allclose(loc.move(p, KERNEL, 3, boundary="clamp"), [0, 0, 0, 0.1, 0.9])
    np.testing.assert_allclose(loc.move(p, KERNEL, -2, boundary="clamp"), [1, 0, 0, 0, 0])


def test_classic_sequence_sense_then_move():
    # the classic exercise: sense red, move 1, sense green, move 1 (p_hit 0.6, p_miss 0.2)
    Ls = jnp.stack([loc.match_likelihood(WORLD, z, 0.6, 0.2) for z in (RED, GREEN)])
    run = loc.histogram_filter(jnp.full(5, 0.2), KERNEL, jnp.array([1, 1]), Ls, sense_first=True)

    # oracle: the textbook's pure-Python loops
    world = ["green", "red", "red", "green", "green"]
    p = [0.2] * 5
    for z, u in (("red", 1), ("green", 1)):
        q = [p[i] * (0.6 if world[i] == z else 0.2) for i in range(5)]
        s = sum(q)
        p = [x / s for x in q]
        p = [
            0.8 * p[(i - u) % 5] + 0.1 * p[(i - u - 1) % 5] + 0.1 * p[(i - u + 1) % 5]
            for i in range(5)
        ]
    np.testing.assert_allclose(run.beliefs[-1], p, rtol=1e-12)
    np.testing.assert_allclose(run.beliefs[-1], [0.2116, 0.1516, 0.0811, 0.1684, 0.3874], atol=1e-4)
    # evidence of the first measurement is 0.36 (see test_sense_red_closed_form)
    np.testing.assert_allclose(run.log_evidence[0], np.log(0.36), rtol=1e-12)


def test_symmetric_world_multimodal_then_collapse():
    # a circular corridor of 20 cells: doors at 2 and 12 (symmetric under a shift of 10), a
    # window only at 7. After seeing a door the belief has two equal peaks; after moving 5 cells
    # and seeing the window only one survives.
    DOOR, WALL, WINDOW = 1, 0, 2
    world = np.full(20, WALL)
    world[[2, 12]] = DOOR
    world[7] = WINDOW
    world = jnp.asarray(world)
    exact = jnp.array([0.05, 0.9, 0.05])
    lik = lambda z: loc.match_likelihood(world, z, 0.9, 0.05)
    Ls = jnp.stack([lik(DOOR), jnp.ones(20), lik(WINDOW)])
    run = loc.histogram_filter(jnp.full(20, 0.05), exact, jnp.array([0, 5, 0]), Ls)
    b0 = np.asarray(run.beliefs[0])
    top = np.argsort(b0)[-2:]
    assert set(top.tolist()) == {2, 12}
    np.testing.assert_allclose(b0[2], b0[12], rtol=1e-12)
    assert b0[2] > 5 * np.sort(b0)[-3]
    b1 = np.asarray(run.beliefs[1])  # after moving 5: peaks at 7 and 17, still equal
    np.testing.assert_allclose(b1[7], b1[17], rtol=1e-12)
    b2 = np.asarray(run.beliefs[2])
    assert np.argmax(b2) == 7 and b2[7] > 0.85
    # the window likelihood ratio 0.9 / 0.05 splits the formerly equal peaks
    np.testing.assert_allclose(b2[7] / b2[17], 0.9 / 0.05, rtol=1e-12)
    # closed form of the last step: a zero move blurs by the kernel, then posterior ∝ b⁻ L
    L = np.asarray(lik(WINDOW))
    bm = 0.9 * b1 + 0.05 * np.roll(b1, 1) + 0.05 * np.roll(b1, -1)
    np.testing.assert_allclose(b2, bm * L / np.sum(bm * L), rtol=1e-12)


def np_move_2d(p, K, u, cyclic):
    """Oracle: direct loops over source cells and kernel offsets."""
    out = np.zeros_like(p)
    h, w = p.shape
    kh, kw = K.shape
    for i in range(h):
        for j in range(w):
            for a in range(kh):
                for b in range(kw):
                    di, dj = i + u[0] + a - kh // 2, j + u[1] + b - kw // 2
                    if cyclic:
                        di, dj = di % h, dj % w
                    else:
                        di, dj = min(max(di, 0), h - 1), min(max(dj, 0), w - 1)
                    out[di, dj] += p[i, j] * K[a, b]
    return out


@pytest.mark.parametrize("boundary", ["cyclic", "clamp"])
def test_2d_move_matches_loops_and_separable(boundary, getkey):
    p = np.asarray(jax.random.dirichlet(getkey(), jnp.ones(6 * 7))).reshape(6, 7)
    k1 = np.array([0.2, 0.6, 0.2])
    k2 = np.array([0.05, 0.15, 0.6, 0.15, 0.05])
    K = np.outer(k1, k2)
    u = (2, -3)
    got = loc.move(jnp.asarray(p), jnp.asarray(K), jnp.array(u), boundary=boundary)
    np.testing.assert_allclose(got, np_move_2d(p, K, u, boundary == "cyclic"), atol=1e-14)
    # a separable kernel is one 1D move per axis (vmapped over the other axis)
    rows = jax.vmap(lambda col: loc.move(col, jnp.asarray(k1), u[0], boundary=boundary), 1, 1)
    cols = jax.vmap(lambda row: loc.move(row, jnp.asarray(k2), u[1], boundary=boundary))
    np.testing.assert_allclose(got, cols(rows(jnp.asarray(p))), atol=1e-14)


def test_2d_filter_jit_vmap_and_localizes():
    # a 2D room of labels; the robot starts at (1, 1), moves right 3 times; sensing its label each
    # step concentrates the belief on the true cell
    world = jnp.array(
        [[0, 0, 1, 2, 2, 1], [1, 2, 0, 1, 1, 0], [2, 1, 1, 0, 2, 0], [0, 2, 2, 1, 0, 1]]
    )
    K = jnp.outer(jnp.array([0.05, 0.9, 0.05]), jnp.array([0.05, 0.9, 0.05]))
    path = [(1, 1), (1, 2), (1, 3), (1, 4)]
    labels = [int(world[r, c]) for r, c in path]
    # precondition: only the true start explains the label sequence under exact motion
    w = np.asarray(world)
    starts = [(r, c) for r in range(4) for c in range(3) if list(w[r, c : c + 4]) == labels]
    assert starts == [(1, 1)]
    shifts = jnp.array([[0, 0], [0, 1], [0, 1], [0, 1]])
    Ls = jnp.stack([loc.match_likelihood(world, world[r, c], 0.8, 0.1) for r, c in path])
    prior = jnp.full(world.shape, 1.0 / world.size)
    f = jax.jit(lambda L: loc.histogram_filter(prior, K, shifts, L, boundary="clamp"))
    run = f(Ls)
    final = np.asarray(run.beliefs[-1])
    assert np.unravel_index(np.argmax(final), final.shape) == (1, 4)
    np.testing.assert_allclose(run.beliefs.sum(axis=(1, 2)), 1.0, rtol=1e-12)
    batch = jax.vmap(f)(jnp.stack([Ls, Ls[:, ::-1, ::-1]]))
    np.testing.assert_allclose(batch.beliefs[0], run.beliefs, rtol=1e-12)


@settings(max_examples=25, deadline=None)
@given(
    st.integers(0, 2**31 - 1),
    st.integers(-7, 7),
    st.sampled_from(["cyclic", "clamp"]),
)
def test_probability_sums_to_one(seed, shift, boundary):
    rng = np.random.default_rng(seed)
    p = rng.dirichlet(np.ones(9))
    K = rng.dirichlet(np.ones(5))
    L = rng.random(9)
    post = loc.sense(loc.move(jnp.asarray(p), jnp.asarray(K), shift, boundary=boundary), L)
    np.testing.assert_allclose(jnp.sum(post), 1.0, rtol=1e-12)
    assert np.all(np.asarray(post) >= 0)


def test_impossible_measurement_and_float32_and_grad():
    p = jnp.array([0.0, 1.0, 0.0])
    post = loc.sense(p, jnp.array([1.0, 0.0, 1.0]))  # zero evidence: belief unchanged, no NaN
    np.testing.assert_array_equal(post, p)
    run = loc.histogram_filter(p, jnp.array([1.0]), jnp.array([0]), jnp.array([[1.0, 0.0, 1.0]]))
    assert run.log_evidence[0] == -np.inf and not np.any(np.isnan(run.beliefs))
    g = jax.grad(lambda L: loc.sense(p, L)[1])(jnp.array([1.0, 0.0, 1.0]))
    assert np.all(np.isfinite(g))
    p32 = jnp.full(5, 0.2, jnp.float32)
    out = loc.move(p32, KERNEL.astype(jnp.float32), 1)
    post = loc.sense(out, loc.match_likelihood(WORLD, RED, 0.6, 0.2, dtype=jnp.float32))
    assert post.dtype == jnp.float32
    np.testing.assert_allclose(post, [1 / 9, 1 / 3, 1 / 3, 1 / 9, 1 / 9], rtol=1e-6)


def test_bad_inputs():
    p = jnp.full(5, 0.2)
    with pytest.raises(ValueError, match="kernel must have 1 axes .* odd"):
        loc.move(p, jnp.array([0.5, 0.5]), 1)
    with pytest.raises(ValueError, match="kernel must sum to 1"):
        loc.move(p, jnp.array([0.1, 0.1, 0.1]), 1)
    with pytest.raises((ValueError, TypeCheckError), match="shift must be an integer|'shift'"):
        loc.move(p, KERNEL, 1.5)
    with pytest.raises((ValueError, TypeCheckError), match="boundary"):
        loc.move(p, KERNEL, 1, boundary="reflect")
    with pytest.raises(
        (ValueError, TypeCheckError), match="likelihood must have the belief's shape|'likelihood'"
    ):
        loc.sense(p, jnp.ones(4))
    with pytest.raises(ValueError, match="likelihood must be finite and non-negative"):
        loc.sense(p, -jnp.ones(5))
    with pytest.raises(ValueError, match="prior must sum to 1"):
        loc.histogram_filter(2 * p, KERNEL, jnp.array([1]), jnp.ones((1, 5)))
    with pytest.raises((ValueError, TypeCheckError), match="likelihoods must have shape|'likeli"):
        loc.histogram_filter(p, KERNEL, jnp.array([1, 1]), jnp.ones((1, 5)))


def test_log_evidence_jvp_matches_finite_differences():
    Ls = jnp.stack([loc.match_likelihood(WORLD, z, 0.6, 0.2) for z in (RED, GREEN, RED)])
    f = lambda k: jnp.sum(
        loc.histogram_filter(jnp.full(5, 0.2), k, jnp.array([1, 2, 1]), Ls).log_evidence
    )
    k0 = jnp.array([0.2, 0.6, 0.2])
    v = jnp.array([1.0, -2.0, 1.0])  # keeps the kernel's sum at 1
    _, jvp = jax.jvp(f, (k0,), (v,))
    np.testing.assert_allclose(jvp, finite_difference_jvp(f, k0, v), rtol=1e-6)
