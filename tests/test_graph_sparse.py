"""Block-sparse normal equations, PCG and the host direct solve (jaxslam.graph._sparse).

Oracles: a dense Jacobian built here by explicit NumPy loops, numpy.linalg.solve, the dense
jnp.linalg.solve gradient, and central finite differences.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import pytest
from helpers import finite_difference_jvp

from jaxslam import geometry, io
from jaxslam.graph import sparse

# --------------------------------------------------------------------------------------------
# random problems and the dense oracle
# --------------------------------------------------------------------------------------------


def random_edges(rng, num_poses, num_edges):
    """A chain (so the graph is connected) plus random extra edges: repeated pairs, i > j order
    and one self edge (i == j)."""
    i = list(range(num_poses - 1))
    j = list(range(1, num_poses))
    extra = num_edges - len(i) - 3
    a = rng.integers(0, num_poses, extra)
    b = rng.integers(0, num_poses, extra)
    # (3, 1) has i > j, (1, 3) repeats its pair, (2, 2) is a self edge
    i += list(a) + [3, 1, 2]
    j += list(b) + [1, 3, 2]
    return np.asarray(i), np.asarray(j)


def dense_jacobian(i, j, Ji, Jj, mask, num_poses):
    E = len(i)
    J = np.zeros((3 * E, 3 * num_poses))
    for k in range(E):
        if mask[k]:
            J[3 * k : 3 * k + 3, 3 * i[k] : 3 * i[k] + 3] += Ji[k]
            J[3 * k : 3 * k + 3, 3 * j[k] : 3 * j[k] + 3] += Jj[k]
    return J


def random_problem(seed, num_poses=7, num_edges=14, topology_seed=0):
    # one topology (pattern) per size unless asked, so jitted solves are compiled once
    i, j = random_edges(np.random.default_rng(topology_seed), num_poses, num_edges)
    rng = np.random.default_rng(seed)
    E = len(i)
    r = rng.standard_normal((E, 3))
    Ji = rng.standard_normal((E, 3, 3))
    Jj = rng.standard_normal((E, 3, 3))
    mask = rng.random(E) > 0.2
    mask[: num_poses - 1] = True  # keep the chain, so H + prior is SPD
    mask[[num_poses - 1, E - 2]] = False  # always some masked edges (one a repeated pair)
    return i, j, r, Ji, Jj, mask


def assembled(seed, num_poses=7, num_edges=14):
    """H (with a unit prior on pose 0) and g of a random problem, plus the dense oracle."""
    i, j, r, Ji, Jj, mask = random_problem(seed, num_poses, num_edges)
    pattern = sparse.BlockPattern(i, j, num_poses)
    H, g = sparse.normal_equations(pattern, r, Ji, Jj, mask)
    H, g = sparse.add_prior(H, g, 0, jnp.zeros(3), jnp.eye(3))
    Jd = dense_jacobian(i, j, Ji, Jj, mask, num_poses)
    Hd = Jd.T @ Jd
    Hd[:3, :3] += np.eye(3)
    return H, g, Hd


solve_pcg = jax.jit(sparse.solve_pcg, static_argnames=("rtol", "atol", "max_steps"))
solve_direct = jax.jit(sparse.solve_direct, static_argnames=("throw",))


# --------------------------------------------------------------------------------------------
# assembly
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_normal_equations_equal_dense(seed):
    num_poses = 7
    i, j, r, Ji, Jj, mask = random_problem(seed, num_poses, topology_seed=seed)
    pattern = sparse.BlockPattern(i, j, num_poses)
    # the fixture really has repeated pairs, i > j edges, a self edge and masked edges
    assert (i > j).any() and (i == j).any() and (~mask).any()
    assert pattern.num_pairs < np.count_nonzero(i != j)
    H, g = sparse.normal_equations(pattern, r, Ji, Jj, mask)
    Jd = dense_jacobian(i, j, Ji, Jj, mask, num_poses)
    rd = np.where(mask[:, None], r, 0.0).reshape(-1)
    np.testing.assert_allclose(np.asarray(H.todense()), Jd.T @ Jd, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(np.asarray(g).reshape(-1), Jd.T @ rd, rtol=1e-12, atol=1e-12)
    # blocks outside the pattern are exactly zero in the oracle (the pattern covers all fill)
    covered = np.eye(num_poses, dtype=bool)
    covered[pattern.rows, pattern.cols] = covered[pattern.cols, pattern.rows] = True
    blocks = np.abs(Jd.T @ Jd).reshape(num_poses, 3, num_poses, 3).max(axis=(1, 3))
    assert np.all(blocks[~covered] == 0)


def test_masked_edges_ignore_their_values():
    i, j, r, Ji, Jj, mask = random_problem(3)
    pattern = sparse.BlockPattern(i, j, 7)
    H1, g1 = sparse.normal_equations(pattern, r, Ji, Jj, mask)
    r2, Ji2 = r.copy(), Ji.copy()
    r2[~mask] = np.nan
    Ji2[~mask] = np.inf
    H2, g2 = sparse.normal_equations(pattern, r2, Ji2, Jj, mask)
    assert np.array_equal(np.asarray(H1.diag), np.asarray(H2.diag))
    assert np.array_equal(np.asarray(H1.off), np.asarray(H2.off))
    assert np.array_equal(np.asarray(g1), np.asarray(g2))


def test_pattern_counts_and_equality():
    i = np.array([0, 1, 2, 1, 0])
    j = np.array([1, 2, 0, 0, 0])
    p = sparse.BlockPattern(i, j, 4)
    assert p.num_pairs == 3  # {0,1} twice, {1,2}, {0,2}; (0, 0) is diagonal only
    assert list(zip(p.rows, p.cols)) == [(0, 1), (0, 2), (1, 2)]
    assert list(p.edge_pair) == [0, 2, 1, 0, 3]
    assert p.nnz == 9 * (4 + 6)
    q = sparse.BlockPattern(list(i), list(j), 4)
    assert p == q and hash(p) == hash(q)
    assert p != sparse.BlockPattern(i, j, 5)


def test_damp_and_prior_equal_dense():
    H, g, Hd = assembled(4)
    lam = 0.3
    Dm = sparse.damp(H, lam, mode="diag").todense()
    np.testing.assert_allclose(np.asarray(Dm), Hd + lam * np.diag(np.diag(Hd)), rtol=1e-12)
    Di = sparse.damp(H, lam, mode="identity").todense()
    np.testing.assert_allclose(np.asarray(Di), Hd + lam * np.eye(Hd.shape[0]), rtol=1e-12)
    # a prior with a non-trivial Jacobian on pose 5
    rng = np.random.default_rng(5)
    J = rng.standard_normal((3, 3))
    r = rng.standard_normal(3)
    H2, g2 = sparse.add_prior(H, g, 5, r, J)
    expect_H = Hd.copy()
    expect_H[15:18, 15:18] += J.T @ J
    expect_g = np.asarray(g).reshape(-1).copy()
    expect_g[15:18] += J.T @ r
    np.testing.assert_allclose(np.asarray(H2.todense()), expect_H, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(g2).reshape(-1), expect_g, rtol=1e-12)


def test_matvec_equals_dense(getkey):
    H, _, Hd = assembled(6)
    v = jax.random.normal(getkey(), (7, 3))
    np.testing.assert_allclose(
        np.asarray(sparse.matvec(H, v)).reshape(-1), Hd @ np.asarray(v).reshape(-1), rtol=1e-12
    )


# --------------------------------------------------------------------------------------------
# solves
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 7])
def test_solves_equal_dense_solve(seed, getkey):
    H, _, Hd = assembled(seed)
    b = jax.random.normal(getkey(), (7, 3))
    x_ref = np.linalg.solve(Hd, np.asarray(b).reshape(-1))
    for sol in (solve_pcg(H, b), solve_direct(H, b)):
        assert bool(sol.converged)
        np.testing.assert_allclose(np.asarray(sol.x).reshape(-1), x_ref, rtol=1e-9, atol=1e-11)
        assert float(sol.residual_norm) < 1e-9 * np.linalg.norm(np.asarray(b))
    pcg = solve_pcg(H, b)
    assert 1 <= int(pcg.num_steps) <= 21  # exact arithmetic: at most 3 num_poses steps


def test_solves_equal_jnp_solve_on_larger_system(getkey):
    H, _, Hd = assembled(11, num_poses=40, num_edges=70)
    b = jax.random.normal(getkey(), (40, 3))
    x_ref = jnp.linalg.solve(jnp.asarray(Hd), b.reshape(-1))
    pcg = solve_pcg(H, b, max_steps=500)
    direct = solve_direct(H, b)
    for sol in (pcg, direct):
        assert bool(sol.converged)
        np.testing.assert_allclose(np.asarray(sol.x).reshape(-1), x_ref, rtol=1e-8, atol=1e-10)


def _loss_fns(i, j, mask, num_poses, b_w):
    pattern = sparse.BlockPattern(i, j, num_poses)

    def via(solver):
        def loss(r, Ji, Jj):
            H, g = sparse.normal_equations(pattern, r, Ji, Jj, mask)
            H, g = sparse.add_prior(H, g, 0, jnp.zeros(3), jnp.eye(3))
            x = solver(H, -g).x
            return jnp.sum(b_w * x) + 0.5 * jnp.sum(x**2)

        return loss

    def dense(r, Ji, Jj):  # independent dense path: scatter J, solve with jnp.linalg.solve
        E = len(i)
        J = jnp.zeros((E, 3, num_poses, 3))
        m = jnp.asarray(mask)[:, None, None]
        J = J.at[np.arange(E), :, i, :].add(jnp.where(m, Ji, 0.0))
        J = J.at[np.arange(E), :, j, :].add(jnp.where(m, Jj, 0.0))
        J = J.reshape(3 * E, 3 * num_poses)
        rr = jnp.where(jnp.asarray(mask)[:, None], r, 0.0).reshape(-1)
        Hd = J.T @ J + jnp.zeros((3 * num_poses,) * 2).at[:3, :3].set(jnp.eye(3))
        x = jnp.linalg.solve(Hd, -(J.T @ rr)).reshape(num_poses, 3)
        return jnp.sum(b_w * x) + 0.5 * jnp.sum(x**2)

    return via(sparse.solve_pcg), via(sparse.solve_direct), dense


def test_grad_through_solves_equals_dense_and_finite_differences(getkey):
    i, j, r, Ji, Jj, mask = random_problem(8)
    b_w = jax.random.normal(getkey(), (7, 3))
    f_pcg, f_direct, f_dense = _loss_fns(i, j, mask, 7, b_w)
    args = (jnp.asarray(r), jnp.asarray(Ji), jnp.asarray(Jj))
    g_dense = jax.jit(jax.grad(f_dense, argnums=(0, 1, 2)))(*args)
    dr = jax.random.normal(getkey(), r.shape)
    dJ = jax.random.normal(getkey(), Ji.shape)
    for f in (f_pcg, f_direct):
        g = jax.jit(jax.grad(f, argnums=(0, 1, 2)))(*args)
        for a, c in zip(g, g_dense):
            np.testing.assert_allclose(np.asarray(a), np.asarray(c), rtol=1e-7, atol=1e-9)
        # finite differences along a random direction of (r, J_i) (no autodiff in the oracle)
        line = jax.jit(lambda t: f(args[0] + t * dr, args[1] + t * dJ, args[2]))
        fd = finite_difference_jvp(line, jnp.array(0.0), jnp.array(1.0), eps=1e-6)
        ad = jnp.sum(g[0] * dr) + jnp.sum(g[1] * dJ)
        # central differences at eps 1e-6 carry ~1e-6 relative error on this system
        np.testing.assert_allclose(float(ad), float(fd), rtol=1e-5)
        # forward mode agrees with reverse mode
        _, jv = jax.jit(lambda t: jax.jvp(line, (t,), (jnp.ones_like(t),)))(jnp.array(0.0))
        np.testing.assert_allclose(float(jv), float(ad), rtol=1e-8)


def test_vmap_over_problems_sharing_a_pattern(getkey):
    i, j, _, _, _, mask = random_problem(9)
    pattern = sparse.BlockPattern(i, j, 7)
    B, E = 4, len(i)
    rs = jax.random.normal(getkey(), (B, E, 3))
    Jis = jax.random.normal(getkey(), (B, E, 3, 3))
    Jjs = jax.random.normal(getkey(), (B, E, 3, 3))

    def one(solver, r, Ji, Jj):
        H, g = sparse.normal_equations(pattern, r, Ji, Jj, mask)
        H, g = sparse.add_prior(H, g, 0, jnp.zeros(3), jnp.eye(3))
        return solver(H, g).x, H.todense(), g

    for solver in (sparse.solve_pcg, sparse.solve_direct):
        xs, Hs, gs = jax.jit(jax.vmap(lambda r, a, c: one(solver, r, a, c)))(rs, Jis, Jjs)
        for k in range(B):
            ref = np.linalg.solve(np.asarray(Hs[k]), np.asarray(gs[k]).reshape(-1))
            np.testing.assert_allclose(np.asarray(xs[k]).reshape(-1), ref, rtol=1e-9, atol=1e-11)


def test_jit_does_not_retrace_for_new_values(getkey):
    i, j, _, _, _, mask = random_problem(10)
    E = len(i)

    @eqx.debug.assert_max_traces(max_traces=1)
    def step(pattern, r, Ji, Jj):
        H, g = sparse.normal_equations(pattern, r, Ji, Jj, mask)
        H, g = sparse.add_prior(H, g, 0, jnp.zeros(3), jnp.eye(3))
        H = sparse.damp(H, 1e-3)
        return sparse.solve_pcg(H, -g).x, sparse.solve_direct(H, -g).x

    step_s = jax.jit(step, static_argnums=0)  # the pattern is static
    for _ in range(3):
        pattern = sparse.BlockPattern(i, j, 7)  # equal by content: no retrace
        args = (
            jax.random.normal(getkey(), (E, 3)),
            jax.random.normal(getkey(), (E, 3, 3)),
            jax.random.normal(getkey(), (E, 3, 3)),
        )
        x1, x2 = step_s(pattern, *args)
        np.testing.assert_allclose(np.asarray(x1), np.asarray(x2), rtol=1e-8, atol=1e-10)


def test_lineax_operator_and_preconditioner(getkey):
    H, _, Hd = assembled(12)
    b = jax.random.normal(getkey(), (7, 3))
    op = sparse.as_lineax_operator(H)
    sol = lx.linear_solve(
        op,
        b,
        lx.CG(rtol=1e-12, atol=1e-12, max_steps=200),
        options={"preconditioner": sparse.block_jacobi_operator(H)},
    )
    ref = np.linalg.solve(Hd, np.asarray(b).reshape(-1))
    np.testing.assert_allclose(np.asarray(sol.value).reshape(-1), ref, rtol=1e-9, atol=1e-11)
    np.testing.assert_allclose(np.asarray(op.as_matrix()), Hd, rtol=1e-12, atol=1e-12)


def test_block_jacobi_inverts_diagonal_blocks_and_guards_empty_ones():
    H, _, Hd = assembled(13)
    M = np.asarray(sparse.block_jacobi(H))
    for a in range(7):
        np.testing.assert_allclose(M[a], np.linalg.inv(Hd[3 * a : 3 * a + 3, 3 * a : 3 * a + 3]))
    # a pose no edge touches has a zero block: the preconditioner uses the identity there
    p = sparse.BlockPattern(np.array([0]), np.array([1]), 3)
    H0, _ = sparse.normal_equations(p, jnp.ones((1, 3)), jnp.eye(3)[None], -jnp.eye(3)[None])
    M0 = np.asarray(sparse.block_jacobi(H0))
    assert np.all(np.isfinite(M0)) and np.array_equal(M0[2], np.eye(3))


def test_float32_inputs_stay_float32(getkey):
    H, _, Hd = assembled(14)
    H32 = jax.tree.map(lambda a: a.astype(jnp.float32), H)
    b = jax.random.normal(getkey(), (7, 3), dtype=jnp.float32)
    ref = np.linalg.solve(Hd, np.asarray(b, np.float64).reshape(-1))
    for sol in (solve_pcg(H32, b), solve_direct(H32, b)):
        assert sol.x.dtype == jnp.float32
        assert bool(sol.converged)
        scale = np.abs(ref).max()
        np.testing.assert_allclose(np.asarray(sol.x).reshape(-1), ref, atol=1e-3 * scale)


# --------------------------------------------------------------------------------------------
# failures and bad input
# --------------------------------------------------------------------------------------------


def test_singular_system_is_reported_not_nan():
    # no prior and pose 2 untouched: H is singular
    p = sparse.BlockPattern(np.array([0]), np.array([1]), 3)
    H, _ = sparse.normal_equations(p, jnp.ones((1, 3)), jnp.eye(3)[None], -jnp.eye(3)[None])
    b = jnp.ones((3, 3))
    for sol in (solve_pcg(H, b), solve_direct(H, b)):
        assert not bool(sol.converged)
        assert np.all(np.isfinite(np.asarray(sol.x)))
    with pytest.raises(Exception, match="singular"):
        jax.block_until_ready(solve_direct(H, b, throw=True).x)


def test_bad_input_names_the_argument():
    with pytest.raises(ValueError, match=r"j\[1\] = 5"):
        sparse.BlockPattern(np.array([0, 1]), np.array([1, 5]), 3)
    with pytest.raises(ValueError, match="i and j"):
        sparse.BlockPattern(np.array([0, 1]), np.array([1]), 3)
    with pytest.raises(TypeError, match="integer"):
        sparse.BlockPattern(np.array([0.0]), np.array([1.0]), 3)
    with pytest.raises(TypeError, match="num_poses"):
        sparse.BlockPattern(np.array([0]), np.array([1]), 3.0)
    p = sparse.BlockPattern(np.array([0, 1]), np.array([1, 2]), 3)
    r, J = jnp.zeros((2, 3)), jnp.zeros((2, 3, 3))
    with pytest.raises(ValueError, match="r must have shape"):
        sparse.normal_equations(p, jnp.zeros((3, 3)), J, J)
    with pytest.raises(ValueError, match="J_j must have shape"):
        sparse.normal_equations(p, r, J, jnp.zeros((2, 3)))
    with pytest.raises(TypeError, match="mask must be boolean"):
        sparse.normal_equations(p, r, J, J, jnp.ones(2))
    H, g = sparse.normal_equations(p, r, J, J)
    with pytest.raises(ValueError, match="mode"):
        sparse.damp(H, 1.0, mode="levenberg")
    with pytest.raises(ValueError, match="index 3"):
        sparse.add_prior(H, g, 3, jnp.zeros(3), jnp.eye(3))
    with pytest.raises(ValueError, match="b must have shape"):
        sparse.solve_pcg(H, jnp.zeros((2, 3)))
    with pytest.raises(ValueError, match="v must have shape"):
        sparse.matvec(H, jnp.zeros(9))
    for bad in (0, True, 2.5):  # a bool is not a step count
        with pytest.raises(ValueError, match="max_steps"):
            sparse.solve_pcg(H, g, max_steps=bad)


# --------------------------------------------------------------------------------------------
# real data: M3500 at the file's poses
# --------------------------------------------------------------------------------------------


def _between_residual(x_i, x_j, z):
    # gtsam's BetweenFactor<Pose2> error, written here independently of jaxslam.graph
    return geometry.log(geometry.between(z, geometry.between(x_i, x_j)))


@jax.jit
def linearise(poses, i, j, z, info):
    """Whitened residuals and Jacobian blocks of all edges (jacfwd of the residual above)."""
    xi, xj = poses[i], poses[j]
    L = jnp.swapaxes(jnp.linalg.cholesky(info), -1, -2)  # LᵀL = info
    e = jax.vmap(_between_residual)(xi, xj, z)
    Ji, Jj = jax.vmap(jax.jacfwd(_between_residual, argnums=(0, 1)))(xi, xj, z)
    return jnp.einsum("eab,eb->ea", L, e), L @ Ji, L @ Jj


@jax.jit
def half_chi2(poses, i, j, z, info):
    L = jnp.swapaxes(jnp.linalg.cholesky(info), -1, -2)
    e = jax.vmap(_between_residual)(poses[i], poses[j], z)
    return 0.5 * jnp.sum(jnp.einsum("eab,eb->ea", L, e) ** 2)


def test_m3500_pcg_and_direct_agree(datasets):
    graph = io.read_g2o(datasets / "posegraph" / "input_M3500_g2o.g2o")
    N = graph.poses.shape[0]
    pattern = sparse.BlockPattern(graph.i, graph.j, N)
    data = tuple(jnp.asarray(a) for a in (graph.poses, graph.i, graph.j, graph.z, graph.info))
    r, Ji, Jj = linearise(*data)
    prior = jnp.diag(1.0 / jnp.array([1e-3, 1e-3, 1e-4]))

    @jax.jit
    def system(r, Ji, Jj):
        H, g = sparse.normal_equations(pattern, r, Ji, Jj)
        H, g_p = sparse.add_prior(H, g, 0, jnp.zeros(3), prior)
        return sparse.damp(H, 1e-4), g_p, g  # a small LM damping, as in a first LM iteration

    H, g, g_edges = system(r, Ji, Jj)
    direct = sparse.solve_direct(H, -g)
    pcg = jax.jit(lambda H, b: sparse.solve_pcg(H, b, rtol=1e-10, max_steps=4000))(H, -g)
    assert bool(direct.converged) and bool(pcg.converged)
    x_d, x_c = np.asarray(direct.x), np.asarray(pcg.x)
    # the direct solution solves the system (matvec checked against dense on small problems)
    res = np.asarray(jax.jit(sparse.matvec)(H, direct.x) + g)
    assert np.linalg.norm(res) <= 1e-8 * np.linalg.norm(np.asarray(g))
    np.testing.assert_allclose(x_c, x_d, atol=1e-6 * np.abs(x_d).max())
    # g equals the autodiff gradient of ½‖r‖² at the file's poses (assembly on real data)
    grad_F = jax.jit(jax.grad(half_chi2))(*data)
    np.testing.assert_allclose(np.asarray(g_edges), np.asarray(grad_F), rtol=1e-8, atol=1e-6)


def test_static_segment_sum_equals_segment_sum_under_jit_vmap_and_grad():
    from jaxslam.graph._sparse import _static_segment_sum

    rng = np.random.default_rng(7)
    # segments with 0 (3 and 8), 1, 2 and 4 members, unsorted, and ids past the end (dropped)
    ids = np.array([5, 0, 2, 5, 1, 2, 5, 0, 6, 7, 5, 9, 9, 11])
    vals = jnp.asarray(rng.normal(size=(2, ids.size, 3, 3)))
    ref = jax.vmap(lambda v: jax.ops.segment_sum(v, ids, num_segments=10))(vals)
    got = jax.jit(jax.vmap(lambda v: _static_segment_sum(v, ids, 10)))(vals)
    np.testing.assert_allclose(np.asarray(got), np.asarray(ref), rtol=1e-14, atol=1e-15)
    np.testing.assert_array_equal(np.asarray(got[:, [3, 8]]), 0.0)
    w = jnp.asarray(rng.normal(size=(10, 3, 3)))
    g_ref = jax.grad(lambda v: jnp.sum(w * jax.ops.segment_sum(v, ids, num_segments=10)))(vals[0])
    g = jax.grad(lambda v: jnp.sum(w * _static_segment_sum(v, ids, 10)))(vals[0])
    np.testing.assert_allclose(np.asarray(g), np.asarray(g_ref), rtol=1e-14)
