"""Topological maps: visibility graph vs brute force and hand-made graphs, routes vs scipy's
Dijkstra/BFS and vs enumerating every simple path, simulated and MRCLAM sightings."""

import itertools
import math

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest
import scipy.sparse.csgraph as csgraph
from jaxtyping import TypeCheckError

from jaxslam import io, sim, topology

# shape/type errors: our ValueError, or jaxtyping's when run with --jaxtyping-packages
BAD = (ValueError, TypeCheckError)


def _brute_graph(ids, valid, node_ids, z=None):
    """Python-loop oracle: count and mean distance of every co-sighted pair."""
    idx = {int(i): k for k, i in enumerate(node_ids)}
    n = len(node_ids)
    cnt = np.zeros((n, n), int)
    dsum = np.zeros((n, n))
    for g in range(ids.shape[0]):
        for i in range(ids.shape[1]):
            for j in range(ids.shape[1]):
                if i == j or not (valid[g, i] and valid[g, j]):
                    continue
                a, b = idx.get(int(ids[g, i])), idx.get(int(ids[g, j]))
                if a is None or b is None or a == b:
                    continue
                cnt[a, b] += 1
                if z is not None:
                    pa = z[g, i, 0] * np.array([math.cos(z[g, i, 1]), math.sin(z[g, i, 1])])
                    pb = z[g, j, 0] * np.array([math.cos(z[g, j, 1]), math.sin(z[g, j, 1])])
                    dsum[a, b] += np.linalg.norm(pa - pb)
    with np.errstate(invalid="ignore", divide="ignore"):
        dist = np.where(cnt > 0, dsum / np.maximum(cnt, 1), np.inf)
    return cnt, dist


def test_hand_made_groups():
    # ids 10, 20, 30, 40: 10-20 seen together twice, 20-30 once, 40 alone, 99 not a node.
    ids = np.array([[10, 20, -1], [20, 10, 99], [30, 20, 20], [40, -1, -1]])
    valid = ids >= 0
    z = np.zeros(ids.shape + (2,))
    z[0, 0], z[0, 1] = [1.0, 0.0], [1.0, math.pi / 2]  # distance √2
    z[1, 0], z[1, 1] = [2.0, 0.0], [2.0, math.pi]  # distance 4
    z[2, 0], z[2, 1], z[2, 2] = [3.0, 0.0], [4.0, math.pi / 2], [4.0, math.pi / 2]  # 5 (twice)
    m = topology.visibility_graph(ids, valid, node_ids=np.array([10, 20, 30, 40]), z=z)
    cnt = np.asarray(m.count)
    assert cnt.tolist() == [[0, 2, 0, 0], [2, 0, 2, 0], [0, 2, 0, 0], [0, 0, 0, 0]]
    d = np.asarray(m.distance)
    assert abs(d[0, 1] - (math.sqrt(2) + 4) / 2) < 1e-12 and abs(d[1, 2] - 5.0) < 1e-12
    assert np.isinf(d[0, 2]) and np.isinf(d[3]).all() and int(m.num_edges) == 2
    assert not bool(topology.is_connected(m))


def test_random_groups_vs_brute_force():
    rng = np.random.default_rng(0)
    ids = rng.integers(0, 9, (30, 4))  # ids 0..8; node 8 is not a node
    valid = rng.random((30, 4)) < 0.7
    z = np.stack([rng.uniform(0.5, 5, (30, 4)), rng.uniform(-3, 3, (30, 4))], -1)
    m = topology.visibility_graph(ids, valid, node_ids=np.arange(8), z=z)
    cnt, dist = _brute_graph(ids, valid, np.arange(8), z)
    np.testing.assert_array_equal(np.asarray(m.count), cnt)
    np.testing.assert_allclose(np.asarray(m.distance), dist, rtol=1e-12)
    np.testing.assert_array_equal(np.asarray(m.adjacent), cnt > 0)


def _random_map(rng, n, p):
    a = np.triu(rng.random((n, n)) < p, 1)
    a = a | a.T
    w = np.triu(rng.uniform(0.5, 3.0, (n, n)), 1)
    w = w + w.T
    return topology.TopologicalMap(
        node_ids=jnp.arange(n),
        adjacent=jnp.asarray(a),
        count=jnp.asarray(a.astype(np.int32)),
        distance=jnp.asarray(np.where(a, w, np.inf)),
    )


def _check_route(route, m, start, goal, weights):
    nodes = np.asarray(route.nodes)[: int(route.length)]
    assert nodes[0] == start and nodes[-1] == goal
    adj = np.asarray(m.adjacent)
    assert all(adj[a, b] for a, b in zip(nodes[:-1], nodes[1:]))
    cost = sum(weights[a, b] for a, b in zip(nodes[:-1], nodes[1:]))
    assert abs(cost - float(route.cost)) < 1e-9
    assert np.all(np.asarray(route.nodes)[int(route.length) :] == -1)


def test_routes_vs_scipy():
    rng = np.random.default_rng(1)
    sp = jax.jit(topology.shortest_path)
    fh = jax.jit(topology.fewest_hops)
    for _ in range(5):
        m = _random_map(rng, 12, 0.25)
        adj = np.asarray(m.adjacent)
        w = np.where(adj, np.asarray(m.distance), 0.0)
        ref_w = csgraph.shortest_path(w, method="D", directed=False)
        ref_h = csgraph.shortest_path(adj.astype(float), method="D", unweighted=True)
        for s, g in [(0, 11), (3, 7), (5, 5), (10, 2)]:
            r = sp(m, jnp.asarray(s), jnp.asarray(g))
            h = fh(m, jnp.asarray(s), jnp.asarray(g))
            assert bool(r.found) == np.isfinite(ref_w[s, g])
            np.testing.assert_allclose(np.asarray(r.dist), ref_w[s], rtol=1e-12)
            np.testing.assert_allclose(np.asarray(h.dist), ref_h[s], rtol=1e-12)
            if np.isfinite(ref_w[s, g]):
                _check_route(r, m, s, g, np.asarray(m.distance))
                _check_route(h, m, s, g, np.ones_like(w))
                assert int(h.length) == ref_h[s, g] + 1
            else:
                assert int(r.length) == 0 and np.isinf(float(r.cost))
                assert np.all(np.asarray(r.nodes) == -1)


def test_routes_vs_all_simple_paths():
    """Brute force on a 7-node graph: enumerate every simple path 0 -> 6."""
    rng = np.random.default_rng(4)
    reachable = 0
    for _ in range(6):
        m = _random_map(rng, 7, 0.35)
        adj, d = np.asarray(m.adjacent), np.asarray(m.distance)
        best_cost, best_hops = np.inf, np.inf
        for k in range(0, 6):
            for mid in itertools.permutations(range(1, 6), k):
                path = (0, *mid, 6)
                if all(adj[a, b] for a, b in zip(path[:-1], path[1:])):
                    cost = sum(d[a, b] for a, b in zip(path[:-1], path[1:]))
                    best_cost = min(best_cost, cost)
                    best_hops = min(best_hops, len(path) - 1)
        r = topology.shortest_path(m, jnp.asarray(0), jnp.asarray(6))
        h = topology.fewest_hops(m, jnp.asarray(0), jnp.asarray(6))
        assert bool(r.found) == bool(h.found) == np.isfinite(best_cost)
        if np.isfinite(best_cost):
            reachable += 1
            assert abs(float(r.cost) - best_cost) < 1e-12 and float(h.cost) == best_hops
    assert 0 < reachable < 6  # both cases were exercised


def test_vmap_over_queries():
    m = _random_map(np.random.default_rng(2), 10, 0.4)
    starts, goals = jnp.arange(10), jnp.arange(10)[::-1]
    costs = jax.vmap(lambda s, g: topology.shortest_path(m, s, g).cost)(starts, goals)
    for s, g, c in zip(starts, goals, costs):
        assert float(c) == float(topology.shortest_path(m, s, g).cost)


@pytest.mark.slow  # ~15 s, nearly all of it compiling sim.simulate
def test_from_simulated_sightings():
    """Landmarks seen at one step are mutually visible. The edges equal a brute-force scan of the
    run; pairs seen together at least 10 times have a mean distance within 10 cm of the true
    distance (range σ 10 cm, bearing σ 0.02 rad per sighting)."""
    cfg = sim.default_landmark_config()
    run = jax.jit(sim.simulate)(cfg, key=jr.key(0))
    n = cfg.landmarks.shape[0]
    m = topology.visibility_graph(run.true_ids, run.valid, node_ids=jnp.arange(n), z=run.z)
    ids, valid = np.asarray(run.true_ids), np.asarray(run.valid)
    cnt, _ = _brute_graph(ids, valid, np.arange(n))
    np.testing.assert_array_equal(np.asarray(m.count), cnt)
    L = np.asarray(cfg.landmarks)
    true = np.linalg.norm(L[:, None] - L[None], axis=-1)
    sel = cnt >= 10
    assert sel.sum() >= 20
    assert np.abs(np.asarray(m.distance) - true)[sel].max() < 0.1
    assert bool(topology.is_connected(m))
    r = topology.shortest_path(m, jnp.asarray(0), jnp.asarray(n - 1))
    assert bool(r.found) and float(r.cost) >= true[0, n - 1] - 0.1  # no shortcut beats a line


def test_mrclam_graph(datasets):
    """MRCLAM robot 1, sightings within 0.5 s windows: 1980 groups, 15 landmark nodes, 62 of the
    105 possible edges, connected. With the 11↔17 ground-truth swap the mean distance estimates
    are within 7 cm of the true landmark distances (median; 90 % within 25 cm)."""
    d = io.read_mrclam(datasets / "landmark" / "MRCLAM_Dataset1", swap_11_17=True)
    ids, valid, z = topology.group_by_time(
        d.measurement_time, d.measurement_subject, window=0.5, z=d.measurement
    )
    assert ids.shape[0] == 1980
    m = topology.visibility_graph(ids, valid, node_ids=np.arange(6, 21), z=z)
    assert int(m.num_edges) == 62 and bool(topology.is_connected(m))
    order = np.argsort(d.landmark_subject)
    L = d.landmark[order]
    true = np.linalg.norm(L[:, None] - L[None], axis=-1)
    up = np.triu(np.asarray(m.adjacent), 1)
    err = np.abs(np.asarray(m.distance) - true)[up]
    assert np.median(err) < 0.1 and np.percentile(err, 90) < 0.3


def test_group_by_time():
    ids, valid, z = topology.group_by_time(
        [0.0, 0.1, 0.6, 2.0, 2.2], [6, 7, 8, 6, 9], window=0.5, z=np.ones((5, 2))
    )
    assert ids.tolist() == [[6, 7], [8, -1], [6, 9]]
    assert valid.tolist() == [[True, True], [True, False], [True, True]] and z.shape == (3, 2, 2)
    with pytest.raises(ValueError, match="window"):
        topology.group_by_time([0.0], [1], window=0.0)
    with pytest.raises(ValueError, match="non-decreasing"):
        topology.group_by_time([1.0, 0.0], [1, 2], window=1.0)


def test_bad_input():
    ids = np.zeros((2, 2), int)
    with pytest.raises(BAD, match="valid"):
        topology.visibility_graph(ids, np.ones((2, 3), bool), node_ids=np.arange(2))
    with pytest.raises(BAD, match="ids"):
        topology.visibility_graph(ids.astype(float), ids > 0, node_ids=np.arange(2))
    with pytest.raises(BAD, match="z"):
        topology.visibility_graph(ids, ids > 0, node_ids=np.arange(2), z=np.zeros((2, 2)))
    with pytest.raises(Exception, match="distinct"):
        topology.visibility_graph(ids, ids > 0, node_ids=np.array([1, 1]))
    m = topology.visibility_graph(ids, ids >= 0, node_ids=np.arange(2))
    with pytest.raises(Exception, match="node indices"):
        topology.shortest_path(m, jnp.asarray(0), jnp.asarray(5))
    with pytest.raises(BAD, match="start"):
        topology.fewest_hops(m, jnp.asarray(0.0), jnp.asarray(1))


def test_plot_map():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    m = _random_map(np.random.default_rng(5), 6, 0.6)
    pos = np.random.default_rng(6).uniform(0, 5, (6, 2))
    route = topology.shortest_path(m, jnp.asarray(0), jnp.asarray(5))
    fig, ax = plt.subplots()
    topology.plot_map(m, pos, route=route, ax=ax)
    lines = ax.get_lines()
    n_edges = int(m.num_edges)
    assert len(lines) == n_edges + int(bool(route.found))
    if bool(route.found):
        nodes = np.asarray(route.nodes)[: int(route.length)]
        np.testing.assert_allclose(lines[-1].get_xydata(), pos[nodes])
    with pytest.raises(BAD, match="positions"):
        topology.plot_map(m, pos[:3], ax=ax)
    plt.close(fig)
