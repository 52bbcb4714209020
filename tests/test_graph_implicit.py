"""Implicit differentiation of the sparse pose-graph solve (solve_sparse_implicit).

Oracles: central finite differences of the re-solved loss in float64, the dense optimistix
solve (graph.solve, whose ImplicitAdjoint differentiates the optimality condition with a dense
linear solve), dense ``jax.hessian`` of the objective, and explicit NumPy block loops.
"""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import finite_difference_jvp

from jaxslam import graph, io
from jaxslam.graph import _implicit, sparse
from jaxslam.graph._implicit import solve_sparse_implicit
from jaxslam.io._posegraph import compose_np, wrap_angle_np


def _loop_graph(seed=0, n=10, noise=(0.05, 0.05, 0.03)):
    rng = np.random.default_rng(seed)
    truth = [np.zeros(3)]
    for k in range(1, n):
        turn = math.pi / 2 if k % (n // 4) == 0 else 0.0
        truth.append(compose_np(truth[-1], np.array([1.0, 0.0, turn])))
    truth = np.array(truth)
    pairs = [(k, k + 1) for k in range(n - 1)] + [(n - 1, 0), (2, n - 3), (n // 2, 1)]

    def between(a, b):
        c, s = math.cos(a[2]), math.sin(a[2])
        R = np.array([[c, -s], [s, c]])
        return np.concatenate([R.T @ (b[:2] - a[:2]), [wrap_angle_np(b[2] - a[2])]])

    A = rng.normal(size=(len(pairs), 3, 3))
    info = np.einsum("eij,ekj->eik", A, A) + np.diag(1.0 / np.square(noise))
    z = np.array([between(truth[a], truth[b]) for a, b in pairs])
    z = z + rng.normal(size=z.shape) * np.array(noise)
    z[:, 2] = wrap_angle_np(z[:, 2])
    init = [np.zeros(3)]
    for k in range(n - 1):
        init.append(compose_np(init[-1], z[k]))
    i, j = np.array(pairs).T
    return io.PoseGraph2D(pose_ids=np.arange(n), poses=np.array(init), i=i, j=j, z=z, info=info)


@pytest.fixture(scope="module")
def problem():
    """A padded loop graph (2 pad edges, 2 pad poses) and a loss on the solved poses and F."""
    g = _loop_graph()
    G, p0 = graph.from_io(g, num_edges=g.num_edges + 2, num_poses=g.num_poses + 2)
    p0 = p0.at[-2:].set(jnp.array([[3.0, -1.0, 0.4], [2.0, 2.0, -0.2]]))
    pattern = sparse.BlockPattern(np.asarray(G.i), np.asarray(G.j), G.num_poses)
    target = jnp.sin(jnp.arange(p0.size, dtype=p0.dtype)).reshape(p0.shape)

    def loss(sol):
        d = sol.poses - target
        return jnp.sum(d[:, :2] ** 2) + 0.3 * jnp.sum(d[:, 2] ** 2) + 0.01 * sol.final_error

    def loss_sparse(z, L, q0):
        Gz = eqx.tree_at(lambda t: (t.z, t.sqrt_info), G, (z, L))
        sol = solve_sparse_implicit(Gz, q0, pattern=pattern)
        return loss(sol), sol

    # one compile for everything (values for the finite differences, gradients, the solution)
    vg = jax.jit(jax.value_and_grad(loss_sparse, argnums=(0, 1, 2), has_aux=True))
    (_, sol), grads = vg(G.z, G.sqrt_info, p0)
    value = lambda z, L, q0: vg(z, L, q0)[0][0]
    return G, p0, pattern, loss, value, grads, sol, (loss_sparse, vg)


def test_gradients_match_central_finite_differences(problem, getkey):
    G, p0, _, loss, value, (gz, gL, gq), sol, _ = problem
    assert bool(sol.converged)
    assert float(sol.initial_error) > 3 * float(sol.final_error)  # a real solve
    # a random direction in each argument; real edges and poses only would hide the masking,
    # so the directions also move pad slots (they must have zero / identity effect)
    for arg, grad in ((0, gz), (1, gL), (2, gq)):
        x = (G.z, G.sqrt_info, p0)[arg]
        v = jax.random.normal(getkey(), x.shape)
        args = lambda t: tuple(t if k == arg else a for k, a in enumerate((G.z, G.sqrt_info, p0)))
        fd = finite_difference_jvp(lambda t: value(*args(t)), x, v, eps=1e-5)
        assert float(jnp.vdot(grad, v)) == pytest.approx(float(fd), rel=2e-6, abs=1e-9)
    ne, npad = G.num_edges - 2, G.num_poses - 2
    np.testing.assert_array_equal(np.asarray(gz[ne:]), 0.0)  # masked edges: no gradient
    np.testing.assert_array_equal(np.asarray(gL[ne:]), 0.0)
    # poses0 acts only through the prior's anchor (pose 0) and the pad poses (held there)
    np.testing.assert_allclose(np.asarray(gq[1:npad]), 0.0, atol=1e-12)
    assert float(jnp.max(jnp.abs(gq[0]))) > 0
    # a pad pose stays at poses0, so dℓ/dp0_pad is the loss's own derivative there
    own = jax.jit(jax.grad(lambda x: loss(eqx.tree_at(lambda s: s.poses, sol, x))))(sol.poses)
    np.testing.assert_allclose(np.asarray(gq[npad:]), np.asarray(own[npad:]), rtol=1e-10)


def test_gradients_equal_dense_optimistix_implicit_adjoint(problem):
    G, p0, _, loss, _, (gz, gL, _), _, _ = problem

    def loss_dense(z, L):
        Gz = eqx.tree_at(lambda t: (t.z, t.sqrt_info), G, (z, L))
        return loss(graph.solve(Gz, p0, rtol=1e-12, atol=1e-12))

    dz, dL = jax.jit(jax.grad(loss_dense, argnums=(0, 1)))(G.z, G.sqrt_info)
    scale = float(jnp.max(jnp.abs(gz)))
    assert scale > 1e-3
    np.testing.assert_allclose(np.asarray(gz), np.asarray(dz), atol=1e-6 * scale)
    np.testing.assert_allclose(
        np.asarray(gL), np.asarray(dL), atol=1e-6 * float(jnp.max(jnp.abs(gL)))
    )


def test_exact_hessian_equals_dense_autodiff_and_is_not_gauss_newton(problem):
    G, p0, pattern, _, _, _, sol, _ = problem
    x = sol.poses
    n = p0.size

    @jax.jit
    def matrices(x):
        H = _implicit.hessian(G, x, p0, pattern=pattern).todense()
        dense = jax.hessian(lambda y: _implicit.objective(G, y, p0))(x).reshape(n, n)
        J = jax.jacfwd(lambda y: graph.edge_residuals(G, y).reshape(-1))(x).reshape(-1, n)
        g = jax.grad(lambda y: _implicit.objective(G, y, p0))(x)
        return H, dense, J.T @ J, g

    Hs, dense, gn, g = (np.asarray(a) for a in matrices(x))
    np.testing.assert_allclose(Hs, dense, atol=1e-8 * np.max(np.abs(dense)))
    # the Gauss-Newton JᵀJ differs by the residual-curvature term (non-zero residuals here)
    off = ~np.kron(np.eye(G.num_poses, dtype=bool), np.ones((3, 3), bool))
    assert np.max(np.abs(Hs - gn)[off]) > 1e-3 * np.max(np.abs(gn[off]))
    # the objective is what solve_sparse minimised: its gradient vanishes at the solution
    assert np.max(np.abs(g)) < 1e-6 * np.max(np.abs(dense))


def test_vmap_of_implicit_gradients_equals_per_graph_gradients(problem):
    """vmap of the implicit gradient (batched forward and batched adjoint solves on one pattern)
    equals each graph's own gradient. Moved from test_graph_batch.py so that the per-graph
    gradients are this module's compiled ``vg`` (one compile fewer); the graph is the padded
    one, so padding under vmap is covered too."""
    G, p0, _, _, _, _, _, (loss_sparse, vg) = problem
    rng = np.random.default_rng(5)
    dz = 0.03 * rng.normal(size=(2,) + G.z.shape) * np.asarray(G.mask)[None, :, None]
    zs = G.z[None] + jnp.asarray(dz)  # two perturbed copies (real edges only)
    grad_z = jax.grad(lambda z: loss_sparse(z, G.sqrt_info, p0)[0])
    batched = jax.jit(jax.vmap(grad_z))(zs)
    for b in range(2):
        ref = vg(zs[b], G.sqrt_info, p0)[1][0]
        np.testing.assert_allclose(
            np.asarray(batched[b]), np.asarray(ref), atol=1e-9 * float(jnp.max(jnp.abs(ref)))
        )
    assert not np.allclose(np.asarray(batched[0]), np.asarray(batched[1]))


def test_assemble_equals_dense_block_loops():
    rng = np.random.default_rng(3)
    N = 6
    # a repeated pair, an i > j edge, a self edge and a masked edge
    i = np.array([0, 1, 2, 3, 4, 3, 1, 2, 5])
    j = np.array([1, 2, 3, 4, 5, 1, 3, 2, 0])
    mask = np.array([True] * 8 + [False])
    E = i.size
    Hi = rng.normal(size=(E, 3, 3))
    Hi = Hi + np.swapaxes(Hi, -1, -2)
    Hj = rng.normal(size=(E, 3, 3))
    Hj = Hj + np.swapaxes(Hj, -1, -2)
    Hij = rng.normal(size=(E, 3, 3))
    Hij[~mask] = np.nan  # masked edges are ignored even when NaN
    pattern = sparse.BlockPattern(i, j, N)
    A = np.asarray(sparse.assemble(pattern, Hi, Hij, Hj, mask).todense())
    ref = np.zeros((3 * N, 3 * N))
    for k in range(E):
        if not mask[k]:
            continue
        a, b = slice(3 * i[k], 3 * i[k] + 3), slice(3 * j[k], 3 * j[k] + 3)
        ref[a, a] += Hi[k]
        ref[b, b] += Hj[k]
        ref[a, b] += Hij[k]
        ref[b, a] += Hij[k].T
    np.testing.assert_allclose(A, ref, atol=1e-12)
    np.testing.assert_allclose(A, A.T, atol=1e-12)
    with pytest.raises(ValueError, match="H_ij must have shape"):
        sparse.assemble(pattern, Hi, Hij[:-1], Hj)


def test_bad_input_names_the_argument(problem):
    G, p0 = problem[:2]
    with pytest.raises(ValueError, match="linear"):
        solve_sparse_implicit(G, p0, linear="cg")
    with pytest.raises(ValueError, match="poses"):
        solve_sparse_implicit(G, p0[:-1])
    with pytest.raises(TypeError, match="graph"):
        solve_sparse_implicit(p0, p0)
    with pytest.raises(ValueError, match="pattern"):
        jax.jit(lambda g: solve_sparse_implicit(g, p0).poses)(G)
