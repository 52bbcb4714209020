"""The sparse loops' direct step assembled on the host from the edges (``_edge_solve``).

``solve_edges`` sums ``H = Σ JᵀJ``, ``g = Σ Jᵀr`` inside the host callback (a numba kernel,
into the block Cholesky's storage) and solves ``(H + λI) δ = −g``. Oracles: the JAX assembly
(``sparse.normal_equations`` + ``add_prior``, whose own tests compare it with dense ``JᵀJ``)
turned dense and solved by ``numpy.linalg.solve``, for every host route: the batch (numba,
numba in chunks of one member, the NumPy block Cholesky) and the single system (each
``JAXSLAM_HOST_SOLVER``); and the solver's JAX assembly where numba is missing.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxslam import graph
from jaxslam.graph import _block_kernels, _sparse_solve, sparse
from jaxslam.graph._edge_solve import EdgeSystem, solve_edges

pytestmark = pytest.mark.skipif(
    not _block_kernels.importable(), reason="the assembly from edges needs numba (the fast extra)"
)

# a chain, a loop, a repeated pair (2-6 twice, once flipped), i > j edges and a self edge (4, 4)
_I = np.array([0, 1, 2, 3, 4, 5, 6, 7, 8, 2, 6, 5, 4, 3])
_J = np.array([1, 2, 3, 4, 5, 6, 7, 8, 0, 6, 2, 1, 4, 7])
_N = 9
_PATTERN = sparse.BlockPattern(_I, _J, _N)


def _systems(B, seed=0):
    """B random edge systems: edge 5 masked in member 1 (with NaN values there); in member 2
    pose 8 fixed (padding: its edges masked) and λ = 0, so that its block factorises only with
    the identity; in member 3 pose 7 fixed though real edges touch it (its gradient zeroed, its
    block plus the identity); a prior on pose 0; λ per member."""
    rng = np.random.default_rng(seed)
    E = _I.size
    r = rng.normal(size=(B, E, 3))
    Ji = rng.normal(size=(B, E, 3, 3))
    Jj = rng.normal(size=(B, E, 3, 3))
    mask = np.ones((B, E), bool)
    fixed = np.zeros((B, _N), bool)
    if B > 1:
        mask[1, 5] = False
        r[1, 5] = np.nan
        Ji[1, 5] = np.nan
    if B > 2:
        fixed[2, 8] = True
        mask[2, (_I == 8) | (_J == 8)] = False
    Jp = rng.normal(size=(B, 3, 3))
    rp = rng.normal(size=(B, 3))
    add_H = np.einsum("bki,bkj->bij", Jp, Jp)[:, None]
    add_g = np.einsum("bki,bk->bi", Jp, rp)[:, None]
    lam = 10.0 ** rng.uniform(-4, 0, size=B)
    if B > 2:
        lam[2] = 0.0
    if B > 3:
        fixed[3, 7] = True
    return r, Ji, Jj, mask, add_H, add_g, fixed, lam


def _oracle(r, Ji, Jj, mask, add_H, add_g, fixed, lam):
    """δ and gᵀδ of one member from the JAX assembly, dense."""
    H, g = sparse.normal_equations(_PATTERN, r, Ji, Jj, mask)
    H = eqx.tree_at(lambda m: m.diag, H, H.diag.at[0].add(add_H[0]))
    g = g.at[0].add(add_g[0])
    H = eqx.tree_at(lambda m: m.diag, H, H.diag + jnp.where(fixed[:, None, None], jnp.eye(3), 0.0))
    g = jnp.where(fixed[:, None], 0.0, g)
    A = np.asarray(H.todense()) + lam * np.eye(3 * _N)
    x = np.linalg.solve(A, -np.asarray(g).reshape(-1))
    return x.reshape(_N, 3), float(np.asarray(g).reshape(-1) @ x)


def _edge_system(r, Ji, Jj, mask, add_H, add_g, fixed):
    return EdgeSystem(
        r=jnp.asarray(r), J_i=jnp.asarray(Ji), J_j=jnp.asarray(Jj), mask=jnp.asarray(mask),
        add_H=jnp.asarray(add_H), add_g=jnp.asarray(add_g), fixed=jnp.asarray(fixed),
        pattern=_PATTERN, add_idx=(0,),
    )  # fmt: skip


@jax.jit
def _single(r, Ji, Jj, mask, add_H, add_g, fixed, lam, skip):
    return solve_edges(_edge_system(r, Ji, Jj, mask, add_H, add_g, fixed), lam, skip)


_batched = jax.jit(jax.vmap(_single.__wrapped__))


def _routes():
    """(name, env, chunk bytes) of the batch routes available here."""
    slots = _PATTERN.block_cholesky().num_slots
    return [
        ("numpy block Cholesky", {"JAXSLAM_BLOCK_CHOLESKY": "numpy"}, None),
        ("numba", {"JAXSLAM_BLOCK_CHOLESKY": ""}, None),
        ("numba chunks of one", {"JAXSLAM_BLOCK_CHOLESKY": ""}, 72 * slots),
    ]


def test_batched_edge_solves_equal_the_dense_oracle_on_every_host_route(monkeypatch):
    B = 17  # two threads' worth (at least 2 * _MIN_PER_THREAD members)
    ops = _systems(B)
    skip = np.zeros(B, bool)
    skip[4] = True  # a stopped member: not solved
    want = [_oracle(*(jnp.asarray(a[b]) for a in ops)) for b in range(B)]
    for name, env, chunk in _routes():
        for k, v in env.items():
            monkeypatch.setenv(k, v)
        if chunk is not None:
            monkeypatch.setattr(_block_kernels, "_CHUNK_BYTES", chunk)
        x, gd, ok = _batched(*ops, skip)
        assert np.asarray(ok).all(), name
        for b in range(B):
            if b == 4:
                np.testing.assert_array_equal(np.asarray(x[b]), 0.0)
                assert float(gd[b]) == 0.0
                continue
            np.testing.assert_allclose(np.asarray(x[b]), want[b][0], rtol=1e-9, atol=1e-12)
            np.testing.assert_allclose(float(gd[b]), want[b][1], rtol=1e-9)
        assert np.all(np.asarray(x[2, 8]) == 0.0), name  # the fixed pose does not move
        assert np.asarray(x[3, 7]).any(), name  # coupled by real edges: it does


@pytest.mark.parametrize("backend", ["block", "cholespy", "superlu"])
def test_single_edge_solve_equals_the_dense_oracle_for_each_host_solver(monkeypatch, backend):
    if backend == "cholespy":
        pytest.importorskip("cholespy")
    monkeypatch.setenv("JAXSLAM_HOST_SOLVER", backend)
    monkeypatch.delenv("JAXSLAM_BLOCK_CHOLESKY", raising=False)
    systems = _systems(4, seed=1)
    for m in (2, 3):  # the fixed poses: padding at λ = 0, and one coupled by real edges
        ops = [a[m] for a in systems]
        x, gd, ok = _single(*ops, False)
        want_x, want_gd = _oracle(*(jnp.asarray(a) for a in ops))
        assert bool(ok)
        np.testing.assert_allclose(np.asarray(x), want_x, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(float(gd), want_gd, rtol=1e-9)
    x, gd, ok = _single(*ops, True)  # skipped: no solve
    assert bool(ok) and float(gd) == 0.0 and not np.asarray(x).any()
    ops[1] = ops[1].copy()
    ops[1][3, 0, 1] = np.nan  # a NaN in a real edge: a failed solve, not a NaN step
    x, gd, ok = _single(*ops, False)
    assert not bool(ok) and float(gd) == 0.0 and not np.asarray(x).any()


def test_a_failed_member_fails_alone_on_every_host_route(monkeypatch):
    """A NaN in a real edge (member 0) and an indefinite prior block (member 3) fail those
    members only: ``ok`` False, ``δ = 0``, ``gᵀδ = 0``."""
    B = 5
    r, Ji, Jj, mask, add_H, add_g, fixed, lam = _systems(B, seed=2)
    Jj[0, 3, 1, 2] = np.nan
    add_H[3, 0] -= 1e4 * np.eye(3)
    lam[3] = 0.0
    ops = (r, Ji, Jj, mask, add_H, add_g, fixed, lam)
    for name, env, chunk in _routes():
        for k, v in env.items():
            monkeypatch.setenv(k, v)
        if chunk is not None:
            monkeypatch.setattr(_block_kernels, "_CHUNK_BYTES", chunk)
        x, gd, ok = _batched(*ops, np.zeros(B, bool))
        np.testing.assert_array_equal(np.asarray(ok), [False, True, True, False, True], name)
        assert not np.asarray(x[0]).any() and not np.asarray(x[3]).any(), name
        assert float(gd[0]) == 0.0 and float(gd[3]) == 0.0, name
        assert np.isfinite(np.asarray(x)).all(), name


def test_shared_operands_are_broadcast_and_the_unpacked_assembly_matches_jax():
    """Unbatched operands under ``vmap`` (one mask and prior for all members) reach the host as
    size-one axes and are broadcast; the kernel's assembly, unpacked into the pattern's layout
    (the route to the other backends), equals the JAX one block for block."""
    B = 3
    r, Ji, Jj, mask, add_H, add_g, fixed, lam = _systems(B, seed=3)
    r, Ji = np.nan_to_num(r), np.nan_to_num(Ji)  # member 1's masked edge, shared mask[2] below
    f = jax.jit(
        jax.vmap(
            lambda r, a, c, lam: solve_edges(
                _edge_system(r, a, c, mask[2], add_H[0], add_g[0], fixed[2]), lam, False
            )
        )
    )
    x, gd, ok = f(r, Ji, Jj, lam)
    for b in range(B):
        ops = (r[b], Ji[b], Jj[b], mask[2], add_H[0], add_g[0], fixed[2], lam[b])
        want_x, _ = _oracle(*(jnp.asarray(a) for a in ops))
        np.testing.assert_allclose(np.asarray(x[b]), want_x, rtol=1e-9, atol=1e-12)
    sched = _block_kernels.Schedule(_PATTERN.block_cholesky())
    W, g = sched.assemble(r, Ji, Jj, mask, np.array([0]), add_H, add_g, fixed, lam)
    diag, off = sched.unpack(W)
    for b in range(B):
        H, gj = sparse.normal_equations(_PATTERN, r[b], Ji[b], Jj[b], mask[b])
        H = sparse.damp(H, lam[b], mode="identity")
        d = np.asarray(H.diag) + np.where(fixed[b][:, None, None], np.eye(3), 0.0)
        d[0] += add_H[b, 0]
        gj = np.where(fixed[b][:, None], 0.0, np.asarray(gj).copy())
        gj[0] += add_g[b, 0]
        np.testing.assert_allclose(diag[b], d, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(off[b], np.asarray(H.off), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(g[b], gj, rtol=1e-12, atol=1e-12)


def test_the_solver_assembles_in_jax_without_numba(monkeypatch):
    """Without numba the sparse LM assembles the normal equations in JAX (the path before the
    host assembly); both reach the same steps and F, single and batched."""
    from test_graph_implicit import _loop_graph

    G, poses0 = graph.from_io(_loop_graph())
    pattern = sparse.BlockPattern(np.asarray(G.i), np.asarray(G.j), G.num_poses)
    opts = dict(solver="lm", linear="direct", pcg_rtol=None, pcg_max_steps=10)

    def solve(g, p):
        s = (jnp.asarray(a, p.dtype) for a in (1e-5, 1e-5, graph.PRIOR_SIGMAS, 1e-5))
        return _sparse_solve._solve_impl(pattern, g, p, jnp.asarray(100, jnp.int32), *s, **opts)

    starts = jnp.stack([poses0, poses0 + 0.02])
    graphs = jax.tree.map(lambda a: jnp.stack([a, a]), G)
    # fresh jits: traced again under the monkeypatch
    runs = {}
    for numba in (True, False):
        if not numba:
            monkeypatch.setattr(_block_kernels, "importable", lambda: False)
        runs[numba] = (jax.jit(solve)(G, poses0), jax.jit(jax.vmap(solve))(graphs, starts))
    for a, b in zip(runs[True], runs[False]):
        assert np.asarray(a.converged).all() and np.asarray(b.converged).all()
        np.testing.assert_array_equal(np.asarray(a.num_steps), np.asarray(b.num_steps))
        np.testing.assert_allclose(np.asarray(a.final_error), np.asarray(b.final_error), rtol=1e-12)
        np.testing.assert_allclose(np.asarray(a.poses), np.asarray(b.poses), atol=1e-10)


def test_float32_operands_and_a_pattern_without_edges():
    """float32 in, float32 out (assembled and solved in float64 on the host); a pattern with no
    edges (the prior and a fixed pose only) solves in closed form, single and batched."""
    ops = [a[0] for a in _systems(1, seed=4)]
    x, gd, ok = _single(*(a.astype(np.float32) if a.dtype == np.float64 else a for a in ops), False)
    want_x, want_gd = _oracle(*(jnp.asarray(a) for a in ops))
    assert x.dtype == gd.dtype == jnp.float32 and bool(ok)
    np.testing.assert_allclose(np.asarray(x), want_x, rtol=2e-3, atol=2e-3)

    empty = sparse.BlockPattern(np.zeros(0, np.int64), np.zeros(0, np.int64), 2)
    A = np.array([[4.0, 1.0, 0.0], [1.0, 3.0, 0.5], [0.0, 0.5, 2.0]])
    b = np.array([1.0, -2.0, 0.5])

    def solve(lam):
        sys = EdgeSystem(
            r=jnp.zeros((0, 3)), J_i=jnp.zeros((0, 3, 3)), J_j=jnp.zeros((0, 3, 3)),
            mask=jnp.zeros((0,), bool), add_H=jnp.asarray(A)[None], add_g=jnp.asarray(b)[None],
            fixed=jnp.array([False, True]), pattern=empty, add_idx=(0,),
        )  # fmt: skip
        return solve_edges(sys, lam, False)

    for lam, (x, gd, ok) in [
        (0.5, solve(0.5)),
        *zip([0.0, 2.0], zip(*jax.vmap(solve)(jnp.array([0.0, 2.0])))),
    ]:
        want = -np.linalg.solve(A + lam * np.eye(3), b)
        assert bool(ok)
        np.testing.assert_allclose(np.asarray(x[0]), want, rtol=1e-12)
        np.testing.assert_array_equal(np.asarray(x[1]), 0.0)
        np.testing.assert_allclose(float(gd), b @ want, rtol=1e-12)
