"""Batched sparse solves: ``jax.vmap`` of ``sparse.solve_direct`` / ``graph.solve_sparse`` over
problems sharing one BlockPattern (the host factorises the whole batch with a block Cholesky
vectorised across it).

Oracles: numpy.linalg.solve of the dense matrices, numpy.linalg.cholesky for the fill pattern,
and the unbatched solves of each member (the single-system host path: the numba block Cholesky
with the ``fast`` extra, else CHOLMOD or SuperLU).
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_graph_implicit import _loop_graph

from jaxslam import graph, io
from jaxslam.graph import sparse


def _pattern_and_systems(B, seed=0, N=9):
    """B random SPD systems on one pattern: a chain, a loop, repeated pairs, i > j and a self
    edge."""
    i = np.array([0, 1, 2, 3, 4, 5, 6, 7, 8, 2, 6, 5, 4, 3])
    j = np.array([1, 2, 3, 4, 5, 6, 7, 8, 0, 6, 2, 1, 4, 7])
    pattern = sparse.BlockPattern(i, j, N)
    rng = np.random.default_rng(seed)
    E = i.size
    r = rng.normal(size=(B, E, 3))
    Ji = rng.normal(size=(B, E, 3, 3))
    Jj = rng.normal(size=(B, E, 3, 3))
    H, g = jax.vmap(lambda a, b, c: sparse.normal_equations(pattern, a, b, c))(r, Ji, Jj)
    H = jax.vmap(lambda h: sparse.damp(h, 1e-3, mode="identity"))(H)
    return pattern, H, g


_batched_direct = jax.jit(jax.vmap(sparse.solve_direct))
_single_direct = jax.jit(sparse.solve_direct)


def test_vmapped_direct_solve_equals_dense_and_isolates_a_failed_member():
    B = 5
    pattern, H, g = _pattern_and_systems(B)
    # member 3 indefinite: only it may fail
    H = eqx.tree_at(lambda m: m.diag, H, H.diag.at[3, 4].add(-1e3 * jnp.eye(3)))
    sol = _batched_direct(H, g)
    ok = np.asarray(sol.converged)
    np.testing.assert_array_equal(ok, [True, True, True, False, True])
    np.testing.assert_array_equal(np.asarray(sol.x[3]), 0.0)
    for b in range(B):
        Hb = jax.tree.map(lambda a: a[b], H)
        if b != 3:
            ref = np.linalg.solve(np.asarray(Hb.todense()), np.asarray(g[b]).reshape(-1))
            np.testing.assert_allclose(np.asarray(sol.x[b]).reshape(-1), ref, rtol=1e-10)
            single = _single_direct(Hb, g[b])  # the unbatched host path
            np.testing.assert_allclose(np.asarray(sol.x[b]), np.asarray(single.x), rtol=1e-10)
            assert float(sol.residual_norm[b]) < 1e-10 * float(jnp.linalg.norm(g[b]))


def test_vmap_over_right_hand_sides_only_and_gradients():
    pattern, H, g = _pattern_and_systems(1, seed=1)
    H1 = jax.tree.map(lambda a: a[0], H)
    bs = jnp.stack([g[0], 2.0 * g[0], -g[0] + 1.0])
    sol = jax.vmap(lambda b: sparse.solve_direct(H1, b))(bs)  # H unbatched: broadcast on host
    A = np.asarray(H1.todense())
    for k in range(3):
        ref = np.linalg.solve(A, np.asarray(bs[k]).reshape(-1))
        np.testing.assert_allclose(np.asarray(sol.x[k]).reshape(-1), ref, rtol=1e-10)
    # reverse mode under vmap: d/db of wᵀ H⁻¹ b is H⁻¹ w (the adjoint solve, also batched)
    w = jnp.arange(1.0, 1.0 + bs[0].size).reshape(bs[0].shape)
    grads = jax.vmap(jax.grad(lambda b: jnp.sum(w * sparse.solve_direct(H1, b).x)))(bs)
    ref = np.linalg.solve(A.T, np.asarray(w).reshape(-1))
    for k in range(3):
        np.testing.assert_allclose(np.asarray(grads[k]).reshape(-1), ref, rtol=1e-9)


def test_symbolic_factor_covers_the_dense_cholesky_fill():
    pattern, H, _ = _pattern_and_systems(1, seed=2)
    sym = pattern.block_cholesky()
    N = pattern.num_poses
    order = np.asarray(sym.order)
    np.testing.assert_array_equal(np.sort(order), np.arange(N))
    A = np.asarray(jax.tree.map(lambda a: a[0], H).todense())
    idx = (3 * order[:, None] + np.arange(3)).reshape(-1)
    L = np.linalg.cholesky(A[np.ix_(idx, idx)])
    blocks = {(a, c) for lv in sym.levels for a, c in zip(lv.off_row, lv.cols[lv.off_col])}
    nz = np.abs(L.reshape(N, 3, N, 3)).max(axis=(1, 3)) > 1e-12
    for a in range(N):
        for c in range(a):
            if nz[a, c]:
                assert (a, c) in blocks, f"fill block ({a}, {c}) missing from the symbolic L"
    assert sym.num_slots == N + len(blocks)
    # each level only depends on lower levels: a column's blocks point to later levels
    level_of = np.empty(N, int)
    for h, lv in enumerate(sym.levels):
        level_of[lv.cols] = h
    for h, lv in enumerate(sym.levels):
        assert np.all(level_of[lv.off_row] > h)


def test_compiled_block_cholesky_equals_numpy_and_isolates_failures(monkeypatch):
    pytest.importorskip("numba")  # in the test extra: skipped only where it is not installed
    from jaxslam.graph import _block_kernels

    pattern, H, g = _pattern_and_systems(6, seed=3)
    diag, off, b = np.array(H.diag), np.array(H.off), np.asarray(g)
    diag[2, 4] -= 1e3 * np.eye(3)  # member 2 indefinite
    off[4, 0, 0, 1] = np.nan  # member 4 non-finite
    sym = pattern.block_cholesky()
    x1, rn1, ok1 = _block_kernels.Schedule(sym).solve_batch(diag, off, b)
    x2, rn2, ok2 = sym.solve_batch_numpy(diag, off, b)
    np.testing.assert_array_equal(ok1, [True, True, False, True, False, True])
    np.testing.assert_array_equal(ok1, ok2)
    np.testing.assert_allclose(x1, x2, rtol=1e-10, atol=1e-12)
    np.testing.assert_array_equal(x1[[2, 4]], 0.0)
    assert np.all(np.isinf(rn1[[2, 4]]))
    np.testing.assert_allclose(rn1[ok1], rn2[ok2], rtol=0.5, atol=1e-13)  # rounding-level norms
    for m in np.flatnonzero(ok1):  # against the dense solve
        Hm = jax.tree.map(lambda a: a[m], H)
        ref = np.linalg.solve(np.asarray(Hm.todense()), b[m].reshape(-1))
        np.testing.assert_allclose(x1[m].reshape(-1), ref, rtol=1e-10)
    assert _block_kernels.available()
    monkeypatch.setenv("JAXSLAM_BLOCK_CHOLESKY", "numpy")  # the switch to the NumPy code
    assert not _block_kernels.available()
    monkeypatch.setattr(_block_kernels.Schedule, "solve_batch", None)  # would fail if called
    x3, _, ok3 = sym.solve_batch(diag, off, b)
    np.testing.assert_array_equal(x3, x2)
    np.testing.assert_array_equal(ok3, ok2)


def test_skipped_members_are_not_factorised(monkeypatch):
    """``skip`` members (the LM loop's stopped ones) get x = 0 (ok) without a factorisation,
    even where their H could not be factorised; the others are solved as in the whole batch
    (both host codes). A zero right-hand side is not a skip: its H is factorised and checked."""
    from jaxslam.graph import _block_kernels

    pattern, H, g = _pattern_and_systems(5, seed=8)
    diag, off, b = np.array(H.diag), np.array(H.off), np.array(g)
    sym = pattern.block_cholesky()
    ref_x, _, ref_ok = sym.solve_batch_numpy(diag, off, b)
    assert ref_ok.all()
    diag[3, 4] -= 1e3 * np.eye(3)  # member 3 indefinite: it fails when factorised
    skip = np.array([False, True, False, True, False])
    seen = []
    real = sym.solve_batch_numpy
    monkeypatch.setattr(
        sym,
        "solve_batch_numpy",
        lambda d, o, r, c=True: seen.append(("numpy", len(d))) or real(d, o, r, c),
    )
    backends = ["numpy"]
    if _block_kernels._kernels() is not None:
        backends.append("compiled")
        real_c = _block_kernels.Schedule.solve_batch
        monkeypatch.setattr(
            _block_kernels.Schedule,
            "solve_batch",
            lambda self, d, o, r, c=True: (
                seen.append(("compiled", len(d))) or real_c(self, d, o, r, c)
            ),
        )
    for backend in backends:
        monkeypatch.setenv("JAXSLAM_BLOCK_CHOLESKY", "numpy" if backend == "numpy" else "")
        seen.clear()
        x, rn, ok = sym.solve_batch(diag, off, b, skip)
        np.testing.assert_array_equal(ok, True)
        np.testing.assert_array_equal(x[[1, 3]], 0.0)
        np.testing.assert_array_equal(rn[[1, 3]], 0.0)
        np.testing.assert_allclose(x[[0, 2, 4]], ref_x[[0, 2, 4]], rtol=1e-10, atol=1e-13)
        assert seen == [(backend, 3)]  # only the three live members were factorised
        seen.clear()
        x, rn, ok = sym.solve_batch(diag, off, 0 * b)  # zero right-hand sides, no skip
        np.testing.assert_array_equal(ok, [True, True, True, False, True])
        assert not x.any() and np.isinf(rn[3]) and seen == [(backend, 5)]
    x, rn, ok = sym.solve_batch(diag, off, b, np.ones(5, bool))  # nothing to factorise
    assert ok.all() and not x.any() and not rn.any()
    # through solve_direct: an unbatched singular H with b = 0 is reported (x = 0 is not
    # silently accepted as a solution)
    H0 = jax.tree.map(lambda a: a[3], eqx.tree_at(lambda m: m.diag, H, jnp.asarray(diag)))
    assert not bool(_single_direct(H0, jnp.zeros_like(g[0])).converged)


def test_chunked_and_threaded_factorisation_equals_the_whole_batch(monkeypatch):
    pytest.importorskip("numba")
    from jaxslam.graph import _block_kernels

    pattern, H, g = _pattern_and_systems(7, seed=9)
    diag, off, b = np.array(H.diag), np.array(H.off), np.asarray(g)
    diag[5, 2] -= 1e3 * np.eye(3)  # member 5 indefinite
    sym = pattern.block_cholesky()
    sched = _block_kernels.Schedule(sym)
    x0, rn0, ok0 = sym.solve_batch_numpy(diag, off, b)
    np.testing.assert_array_equal(ok0, [True] * 5 + [False, True])
    slot_bytes = 72 * sym.num_slots
    # chunks of 1 (the single-system kernels), 2 and 3 members, on one and on two threads
    for chunk, per_thread in [(1, 8), (2, 8), (3, 8), (1, 1), (2, 1), (10, 1)]:
        monkeypatch.setattr(_block_kernels, "_CHUNK_BYTES", chunk * slot_bytes)
        monkeypatch.setattr(_block_kernels, "_MIN_PER_THREAD", per_thread)
        x, rn, ok = sched.solve_batch(diag, off, b)
        np.testing.assert_array_equal(ok, ok0)
        np.testing.assert_allclose(x, x0, rtol=1e-10, atol=1e-13)
        np.testing.assert_array_equal(np.isinf(rn), ~ok0)


def test_unchecked_solves_equal_the_checked_ones(monkeypatch):
    """``check=False`` (the LM loop's host solves) drops the backward-error test only: the same
    x and ok as the checked solve, for the batch (NumPy, compiled, chunks of one member) and
    the single-system block path; norms NaN where solved, inf where failed (an indefinite
    member, a NaN right-hand side)."""
    from jaxslam.graph import _block_kernels, _sparse

    pattern, H, g = _pattern_and_systems(5, seed=11)
    diag, off, b = np.array(H.diag), np.array(H.off), np.array(g)
    diag[1, 3] -= 1e3 * np.eye(3)  # member 1 indefinite
    b[4, 2, 1] = np.nan  # member 4: a NaN right-hand side
    sym = pattern.block_cholesky()
    want = [True, False, True, True, False]
    runs = [("numpy", None)]
    if _block_kernels._kernels() is not None:
        runs += [("", None), ("", 72 * sym.num_slots)]  # whole batch; chunks of one member
    for env, chunk in runs:
        monkeypatch.setenv("JAXSLAM_BLOCK_CHOLESKY", env)
        if chunk is not None:
            monkeypatch.setattr(_block_kernels, "_CHUNK_BYTES", chunk)
        x1, rn1, ok1 = sym.solve_batch(diag, off, b)
        x2, rn2, ok2 = sym.solve_batch(diag, off, b, check=False)
        np.testing.assert_array_equal(ok1, want)
        np.testing.assert_array_equal(ok2, want)
        np.testing.assert_array_equal(x2, x1)
        assert np.isnan(rn2[ok2]).all() and np.isinf(rn2[~ok2]).all()
        assert np.isfinite(rn1[ok1]).all() and np.isinf(rn1[~ok1]).all()
    if _block_kernels._kernels() is not None:
        monkeypatch.setenv("JAXSLAM_BLOCK_CHOLESKY", "")
        monkeypatch.setenv("JAXSLAM_HOST_SOLVER", "block")
        host = pattern.host_direct()
        for m in range(5):
            host._last = None
            x1, rn1, ok1 = host.solve_many(diag[m], off[m], b[m][None])
            x2, rn2, ok2 = host.solve_many(diag[m], off[m], b[m][None], check=False)
            assert ok1[0] == ok2[0] == want[m]
            np.testing.assert_array_equal(x2, x1)
            assert np.isnan(rn2[0]) if want[m] else np.isinf(rn2[0])
    # the LM loop's entry point passes it through the callback
    monkeypatch.delenv("JAXSLAM_HOST_SOLVER", raising=False)
    sol = jax.vmap(lambda h, r: _sparse._solve_direct(h, r, None, check=False))(
        eqx.tree_at(lambda m: m.diag, H, jnp.asarray(diag)), jnp.asarray(b)
    )
    np.testing.assert_array_equal(np.asarray(sol.converged), want)
    assert np.isnan(np.asarray(sol.residual_norm)[want]).all()


def test_single_system_host_backends_agree_and_fail_alike(monkeypatch):
    """The single-system host factorisations (``JAXSLAM_HOST_SOLVER``): the numba block
    Cholesky (the default with the ``fast`` extra), CHOLMOD and SuperLU give the dense solve,
    report an indefinite or non-finite matrix and a non-finite right-hand side alike (x = 0,
    infinite residual norm), and skip the right-hand sides they are told to."""
    from jaxslam.graph import _block_kernels, _sparse

    pattern, H, g = _pattern_and_systems(1, seed=10)
    H1 = jax.tree.map(lambda a: a[0], H)
    host = pattern.host_direct()
    diag, off, b = (np.asarray(a) for a in (H1.diag, H1.off, g[0]))
    ref = np.linalg.solve(np.asarray(H1.todense()), b.reshape(-1))
    backends = ["superlu"]
    kinds = {"superlu": "SuperLU", "cholespy": "_CholmodFactor", "block": "_BlockFactor"}
    if _sparse._cholespy() is not None:
        backends.append("cholespy")
    if _block_kernels._kernels() is not None:
        backends.append("block")
        monkeypatch.delenv("JAXSLAM_HOST_SOLVER", raising=False)
        monkeypatch.delenv("JAXSLAM_BLOCK_CHOLESKY", raising=False)
        assert _sparse._host_solver() == "block"  # the default where numba is installed
    bad = diag.copy()
    bad[4] -= 1e3 * np.eye(3)
    nan = off.copy()
    nan[1, 2, 0] = np.nan
    for backend in backends:
        monkeypatch.setenv("JAXSLAM_HOST_SOLVER", backend)
        host._last = None
        rhs = np.stack([b, 0 * b, -2 * b, np.full_like(b, np.nan)])
        xs, rns, oks = host.solve_many(diag, off, rhs, np.array([False, True, False, False]))
        assert type(host._last[1]).__name__ == kinds[backend]
        np.testing.assert_array_equal(oks, [True, True, True, False])
        np.testing.assert_allclose(xs[0].reshape(-1), ref, rtol=1e-10)
        np.testing.assert_allclose(xs[2].reshape(-1), -2 * ref, rtol=1e-10)
        np.testing.assert_array_equal(xs[[1, 3]], 0.0)  # skipped; NaN right-hand side failed
        assert rns[1] == 0.0 and np.isinf(rns[3]) and rns[0] < 1e-10 * np.abs(b).sum()
        for d, o in ((bad, off), (diag, nan)):
            if backend == "superlu" and d is bad:
                continue  # SuperLU's LU solves an indefinite matrix (no failure to report)
            x, rn, ok = host.solve(d, o, b)
            assert not ok and np.isinf(rn), backend
            np.testing.assert_array_equal(np.asarray(x), 0.0)
    monkeypatch.setenv("JAXSLAM_HOST_SOLVER", "mumps")
    with pytest.raises(ValueError, match="JAXSLAM_HOST_SOLVER='mumps'"):
        _sparse._host_solver()
    with pytest.raises(ValueError, match="JAXSLAM_HOST_SOLVER='mumps'"):  # at trace time
        sparse.solve_direct(H1, g[0])
    monkeypatch.setenv("JAXSLAM_HOST_SOLVER", "block")
    monkeypatch.setenv("JAXSLAM_BLOCK_CHOLESKY", "numpy")
    with pytest.raises(RuntimeError, match="needs numba"):
        _sparse._host_solver()


@pytest.fixture(scope="module")
def loop_batch():
    g = _loop_graph(seed=4)
    G, p0 = graph.from_io(g)
    pattern = sparse.BlockPattern(np.asarray(G.i), np.asarray(G.j), G.num_poses)
    rng = np.random.default_rng(5)
    dz = 0.03 * rng.normal(size=(4,) + G.z.shape)
    graphs = jax.vmap(lambda d: eqx.tree_at(lambda t: t.z, G, G.z + d))(jnp.asarray(dz))
    return G, p0, pattern, graphs


TIGHT = dict(rtol=1e-12, atol=1e-12)


def test_vmap_of_solve_sparse_equals_single_solves_and_isolates_nan(loop_batch):
    G, p0, pattern, graphs = loop_batch
    bad = eqx.tree_at(lambda t: t.z, G, G.z.at[2, 1].set(jnp.nan))
    graphs5 = jax.tree.map(lambda a, b: jnp.concatenate([a, b[None]]), graphs, bad)
    starts = jnp.broadcast_to(p0, (5,) + p0.shape)
    batched = jax.jit(
        eqx.debug.assert_max_traces(
            jax.vmap(lambda gg, p: graph.solve_sparse(gg, p, pattern=pattern, **TIGHT)),
            max_traces=1,
        )
    )
    sol = batched(graphs5, starts)
    np.testing.assert_array_equal(np.asarray(sol.converged), [True] * 4 + [False])
    assert bool(jnp.all(jnp.isfinite(sol.poses)))
    Fs = set()
    for b in range(4):
        single = graph.solve_sparse(jax.tree.map(lambda a: a[b], graphs), p0, **TIGHT)
        np.testing.assert_allclose(np.asarray(sol.poses[b]), np.asarray(single.poses), atol=1e-9)
        assert float(sol.final_error[b]) == pytest.approx(float(single.final_error), rel=1e-10)
        assert int(sol.num_accepted_steps[b]) == int(single.num_accepted_steps)
        Fs.add(round(float(single.final_error), 8))
    assert len(Fs) == 4  # distinct problems
    sol2 = batched(graphs5, starts)  # no retrace
    np.testing.assert_array_equal(np.asarray(sol2.poses), np.asarray(sol.poses))


# vmap of the implicit gradients: tests/test_graph_implicit.py (it reuses that module's compiled
# per-graph gradient as the oracle, one compile fewer than here)


@pytest.mark.data
@pytest.mark.slow  # a compile for FR079 (40 s on a heavily loaded 2-core machine)
def test_fr079_perturbed_copies_batched_equal_single(datasets):
    gf = io.read_g2o(datasets / "posegraph" / "FR079_P_toro.g2o")
    G, p0 = graph.from_io(gf)
    pattern = sparse.BlockPattern(gf.i, gf.j, G.num_poses)
    rng = np.random.default_rng(0)
    Linv = np.linalg.inv(gf.sqrt_info)
    zs = gf.z[None] + np.einsum("eij,bej->bei", Linv, rng.normal(size=(3,) + gf.z.shape))
    graphs = jax.vmap(lambda z: eqx.tree_at(lambda t: t.z, G, z))(jnp.asarray(zs))
    starts = jnp.broadcast_to(p0, (3,) + p0.shape)
    sol = jax.jit(jax.vmap(lambda gg, p: graph.solve_sparse(gg, p, pattern=pattern)))(
        graphs, starts
    )
    assert bool(jnp.all(sol.converged))
    for b in range(3):
        single = graph.solve_sparse(jax.tree.map(lambda a: a[b], graphs), p0, pattern=pattern)
        assert float(sol.final_error[b]) == pytest.approx(float(single.final_error), rel=1e-9)
        d = np.array(sol.poses[b] - single.poses)
        d[:, 2] = (d[:, 2] + np.pi) % (2 * np.pi) - np.pi
        np.testing.assert_allclose(d, 0.0, atol=1e-7)


def test_optional_cholmod_backend_equals_superlu(monkeypatch):
    pytest.importorskip("cholespy", reason="the optional CHOLMOD backend is not installed")
    pattern, H, g = _pattern_and_systems(2, seed=7)
    H1, b1 = jax.tree.map(lambda a: a[0], H), g[0]
    # the host object itself (a jitted solve may close over an equal pattern's host from an
    # earlier trace, so the backend is checked where it is chosen)
    host = pattern.host_direct()
    diag, off, b = (np.asarray(a) for a in (H1.diag, H1.off, b1))
    ref = np.linalg.solve(np.asarray(H1.todense()), b.reshape(-1))
    for backend in ("superlu", "cholespy"):
        monkeypatch.setenv("JAXSLAM_HOST_SOLVER", backend)
        host._last = None  # no factor reused across backends
        x, _, ok = host.solve(diag, off, b)
        assert type(host._last[1]).__name__ == (
            "_CholmodFactor" if backend == "cholespy" else "SuperLU"
        )
        assert bool(ok)
        np.testing.assert_allclose(np.asarray(x).reshape(-1), ref, rtol=1e-10)
        # and through the jitted solve (whichever equal pattern's host it uses)
        sol = _single_direct(H1, b1)
        assert bool(sol.converged)
        np.testing.assert_allclose(np.asarray(sol.x).reshape(-1), ref, rtol=1e-10)
    # an indefinite matrix is reported, not solved silently (CHOLMOD: not positive definite)
    bad = eqx.tree_at(lambda m: m.diag, H1, H1.diag.at[2].add(-1e3 * jnp.eye(3)))
    host._last = None
    x, _, ok = host.solve(np.asarray(bad.diag), off, b)
    assert not bool(ok)
    np.testing.assert_array_equal(np.asarray(x), 0.0)
