"""Topological (visibility-graph) maps: features as nodes, mutual visibility as edges, routes."""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int


class TopologicalMap(eqx.Module):
    """A visibility graph over uniquely identifiable features (dense adjacency, arrays only).

    Node ``k`` is the feature with id ``node_ids[k]``. An edge ``{a, b}`` records that the two
    features were seen together (mutually visible); ``count[a, b]`` is the number of sightings of
    the pair and ``distance[a, b]`` the mean of their distance estimates (metres), ``inf`` where
    the edge has none (or there is no edge). All matrices are symmetric with a False / 0 / inf
    diagonal.

    Fields:
        node_ids: ``(num_nodes,)`` int feature ids.
        adjacent: ``(num_nodes, num_nodes)`` bool, True where an edge exists.
        count: ``(num_nodes, num_nodes)`` int co-sighting counts.
        distance: ``(num_nodes, num_nodes)`` mean distance estimates, metres (``inf`` if none).
    """

    node_ids: Int[Array, " num_nodes"]
    adjacent: Bool[Array, "num_nodes num_nodes"]
    count: Int[Array, "num_nodes num_nodes"]
    distance: Float[Array, "num_nodes num_nodes"]

    @property
    def num_edges(self) -> Array:
        """The number of undirected edges."""
        return jnp.sum(jnp.triu(self.adjacent, 1).astype(jnp.int32))


def _as_float(x) -> Array:
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.result_type(float))
    return x


@functools.partial(jax.jit, static_argnames="dtype")
def visibility_graph(
    ids: Int[ArrayLike, "num_groups max_per_group"],
    valid: Bool[ArrayLike, "num_groups max_per_group"],
    *,
    node_ids: Int[ArrayLike, " num_nodes"],
    z: Float[ArrayLike, "num_groups max_per_group 2"] | None = None,
    dtype=None,
) -> TopologicalMap:
    """Build a visibility graph from groups of features seen together.

    Group ``g`` (one time step, or one short time window) lists the features ``ids[g, i]`` seen
    together (``valid[g, i]``); every pair of distinct features of one group gets an edge. With
    range-bearing sightings ``z[g, i] = [range, bearing]`` (from one pose per group), the pair's
    distance estimate is ``‖p_i − p_j‖`` with ``p = r (cos b, sin b)`` in the robot frame, and the
    edge stores the mean over all sightings of the pair:

        count[a, b] = Σ_g Σ_{i ≠ j} [id_gi = a][id_gj = b],
        distance[a, b] = Σ_g Σ_{i ≠ j} [..][..] ‖p_gi − p_gj‖ / count[a, b].

    Valid ids not in ``node_ids`` are ignored; a feature listed twice in one group does not link
    to itself. Pure JAX (one-hot einsums, memory ``num_groups · max_per_group · num_nodes``).

    Args:
        ids: feature ids per group (padded; entries with ``valid = False`` are ignored).
        valid: which entries are sightings.
        node_ids: the ``num_nodes`` distinct feature ids (node order of the result).
        z: optional ``[range, bearing]`` sightings (metres, radians) for distance estimates.
        dtype: float dtype of ``distance`` (default ``z``'s, else JAX's default float).

    Example, from :func:`jaxslam.sim.simulate` (ids known, ``run.ids`` is -1 when padded):
    ``visibility_graph(run.true_ids, run.valid, node_ids=jnp.arange(num_landmarks), z=run.z)``;
    batch runs with ``jax.vmap``.

    Static arguments: the shapes (``num_nodes`` from ``node_ids``).
    """
    ids = jnp.asarray(ids)
    valid = jnp.asarray(valid)
    node_ids = jnp.asarray(node_ids)
    if ids.ndim != 2 or not jnp.issubdtype(ids.dtype, jnp.integer):
        raise ValueError(
            "ids must be a 2D integer array (num_groups, max_per_group), "
            f"got {ids.dtype}{ids.shape}"
        )
    if valid.shape != ids.shape or valid.dtype != jnp.bool_:
        raise ValueError(
            f"valid must be a boolean array of shape {ids.shape}, got {valid.dtype}{valid.shape}"
        )
    if (
        node_ids.ndim != 1
        or node_ids.shape[0] < 1
        or not jnp.issubdtype(node_ids.dtype, jnp.integer)
    ):
        raise ValueError(
            f"node_ids must be a non-empty 1D integer array, got {node_ids.dtype}{node_ids.shape}"
        )
    wide = ids.dtype if ids.dtype.itemsize >= node_ids.dtype.itemsize else node_ids.dtype
    ids = ids.astype(wide)
    node_ids = node_ids.astype(ids.dtype)
    n = node_ids.shape[0]
    node_ids = eqx.error_if(
        node_ids,
        jnp.any(jnp.triu(node_ids[:, None] == node_ids[None, :], 1)),
        "node_ids must be distinct",
    )
    if z is not None:
        z = _as_float(z)
        if z.shape != ids.shape + (2,):
            raise ValueError(
                f"z must have shape {ids.shape + (2,)} as [range, bearing], got {z.shape}"
            )
        dtype = dtype or z.dtype
    dtype = dtype or jnp.zeros(()).dtype
    onehot = (ids[:, :, None] == node_ids[None, None, :]) & valid[:, :, None]  # (G, K, n)
    oh = onehot.astype(dtype)
    k = ids.shape[1]
    off = 1.0 - jnp.eye(k, dtype=dtype)  # distinct slots only
    pair = jnp.einsum("gia,ij,gjb->ab", oh, off, oh)
    not_diag = ~jnp.eye(n, dtype=bool)
    count = jnp.where(not_diag, jnp.round(pair), jnp.zeros((), dtype)).astype(jnp.int32)
    adjacent = count > 0
    if z is None:
        distance = jnp.full((n, n), jnp.inf, dtype)
    else:
        z = z.astype(dtype)
        zr = jnp.where(valid, z[..., 0], jnp.zeros((), dtype))
        p = jnp.stack([zr * jnp.cos(z[..., 1]), zr * jnp.sin(z[..., 1])], axis=-1)  # (G, K, 2)
        dp = p[:, :, None, :] - p[:, None, :, :]
        d2 = jnp.sum(dp * dp, axis=-1)
        pos = d2 > 0
        d = jnp.where(pos, jnp.sqrt(jnp.where(pos, d2, jnp.ones((), dtype))), jnp.zeros((), dtype))
        dsum = jnp.einsum("gia,gij,gjb->ab", oh, d * off[None], oh)
        cnt = count.astype(dtype)
        distance = jnp.where(
            adjacent, dsum / jnp.where(adjacent, cnt, jnp.ones((), dtype)), jnp.inf
        )
    return TopologicalMap(node_ids=node_ids, adjacent=adjacent, count=count, distance=distance)


def group_by_time(
    times, ids, *, window: float, z=None, max_per_group: int | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Group time-stamped sightings into windows of ``window`` seconds (host NumPy).

    Sighting ``m`` goes to group ``⌊(t_m − t_0) / window⌋``; empty windows are left out. Returns
    padded ``(ids (G, K), valid (G, K), z (G, K, 2) or None)`` for :func:`visibility_graph`, with
    ``K`` the largest group (or ``max_per_group``, keeping each window's first sightings). A
    window should be short against the robot's motion: the distance estimates assume one pose
    per group. E.g. MRCLAM: ``group_by_time(d.measurement_time, d.measurement_subject,
    window=0.5, z=d.measurement)``.
    """
    t = np.asarray(times, dtype=np.float64)
    i = np.asarray(ids)
    if t.ndim != 1 or i.shape != t.shape or not np.issubdtype(i.dtype, np.integer):
        raise ValueError(
            "times and ids must be 1D of one length (ids integer), "
            f"got {t.shape}, {i.dtype}{i.shape}"
        )
    if not (np.isfinite(window) and window > 0):
        raise ValueError(f"window must be a positive number of seconds, got {window!r}")
    if t.size and (not np.all(np.isfinite(t)) or np.any(np.diff(t) < 0)):
        raise ValueError("times must be finite and non-decreasing")
    zz = None if z is None else np.asarray(z, dtype=np.float64)
    if zz is not None and zz.shape != t.shape + (2,):
        raise ValueError(f"z must have shape {t.shape + (2,)} as [range, bearing], got {zz.shape}")
    if t.size == 0:
        return (
            np.zeros((0, 1), np.int64),
            np.zeros((0, 1), bool),
            None if zz is None else np.zeros((0, 1, 2)),
        )
    b = np.floor((t - t[0]) / window).astype(np.int64)
    _, group, sizes = np.unique(b, return_inverse=True, return_counts=True)
    K = int(sizes.max()) if max_per_group is None else int(max_per_group)
    if K < 1:
        raise ValueError(f"max_per_group must be >= 1, got {max_per_group!r}")
    G = sizes.size
    start = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    slot = np.arange(t.size) - start[group]
    keep = slot < K
    out_ids = np.full((G, K), -1, np.int64)
    out_valid = np.zeros((G, K), bool)
    out_ids[group[keep], slot[keep]] = i[keep]
    out_valid[group[keep], slot[keep]] = True
    out_z = None
    if zz is not None:
        out_z = np.zeros((G, K, 2))
        out_z[group[keep], slot[keep]] = zz[keep]
    return out_ids, out_valid, out_z


class Route(eqx.Module):
    """A route found by :func:`fewest_hops` or :func:`shortest_path` (arrays only).

    Fields:
        nodes: ``(num_nodes,)`` node indices from start to goal, padded with -1.
        length: number of nodes on the route (0 when not found; 1 when start == goal).
        cost: number of hops (:func:`fewest_hops`) or summed distance in metres
            (:func:`shortest_path`); ``inf`` when not found.
        found: whether the goal is reachable.
        dist: ``(num_nodes,)`` cost from the start to every node (``inf`` if unreachable).
    """

    nodes: Int[Array, " num_nodes"]
    length: Int[Array, ""]
    cost: Float[Array, ""]
    found: Bool[Array, ""]
    dist: Float[Array, " num_nodes"]


def _dijkstra(weights: Array, start: Array, goal: Array) -> Route:
    """Dense Dijkstra (``num_nodes`` rounds of select-min + relax, a ``lax.fori_loop``)."""
    n = weights.shape[0]
    dtype = weights.dtype
    inf = jnp.full((n,), jnp.inf, dtype)
    dist0 = inf.at[start].set(0)
    pred0 = jnp.full((n,), -1, jnp.int32)
    done0 = jnp.zeros((n,), bool)

    def body(_, state):
        dist, pred, done = state
        u = jnp.argmin(jnp.where(done, inf, dist))
        ok = ~done[u] & jnp.isfinite(dist[u])
        cand = dist[u] + weights[u]
        better = ok & (cand < dist) & ~done
        dist = jnp.where(better, cand, dist)
        pred = jnp.where(better, u.astype(jnp.int32), pred)
        done = done.at[u].set(done[u] | ok)
        return dist, pred, done

    dist, pred, _ = jax.lax.fori_loop(0, n, body, (dist0, pred0, done0))
    found = jnp.isfinite(dist[goal])

    def back(node, _):
        nxt = jnp.where(node >= 0, pred[jnp.maximum(node, 0)], -1)
        return nxt, node

    _, rev = jax.lax.scan(back, goal.astype(jnp.int32), None, length=n)  # goal, pred(goal), ...
    length = jnp.where(found, jnp.sum((rev >= 0).astype(jnp.int32)), 0)
    # reverse the first `length` entries: nodes[k] = rev[length - 1 - k]
    k = jnp.arange(n)
    src = jnp.clip(length - 1 - k, 0, n - 1)
    nodes = jnp.where(k < length, rev[src], -1)
    return Route(nodes=nodes, length=length, cost=dist[goal], found=found, dist=dist)


def _check_nodes(tmap: TopologicalMap, start, goal):
    n = tmap.adjacent.shape[0]
    start = jnp.asarray(start)
    goal = jnp.asarray(goal)
    for name, v in (("start", start), ("goal", goal)):
        if v.shape != () or not jnp.issubdtype(v.dtype, jnp.integer):
            raise ValueError(f"{name} must be a scalar integer node index, got {v.dtype}{v.shape}")
    bad = (start < 0) | (start >= n) | (goal < 0) | (goal >= n)
    start = eqx.error_if(start, bad, f"start and goal must be node indices in [0, {n})")
    return start, goal


@jax.jit
def fewest_hops(tmap: TopologicalMap, start: Int[ArrayLike, ""], goal: Int[ArrayLike, ""]) -> Route:
    """The route with the fewest edges from node ``start`` to node ``goal`` (breadth-first order).

    Equivalent to BFS: Dijkstra with every edge weighing 1 (ties broken towards the lower node
    index), so ``cost`` is the hop count. ``start``/``goal`` are node indices (positions in
    ``tmap.node_ids``). Cost ``O(num_nodes²)``; jit/vmap-able (vmap over start/goal pairs).

    Static arguments: none (the shapes).
    """
    start, goal = _check_nodes(tmap, start, goal)
    dtype = tmap.distance.dtype
    w = jnp.where(tmap.adjacent, jnp.ones((), dtype), jnp.full((), jnp.inf, dtype))
    return _dijkstra(w, start, goal)


@jax.jit
def shortest_path(
    tmap: TopologicalMap, start: Int[ArrayLike, ""], goal: Int[ArrayLike, ""]
) -> Route:
    """The route of least summed distance estimate from node ``start`` to ``goal`` (Dijkstra).

    ``cost = Σ distance[a_k, a_{k+1}]`` over the route; only edges with a distance estimate
    (finite ``tmap.distance``) are used. Dense Dijkstra, ``O(num_nodes²)``, jit/vmap-able:
    ``jax.vmap(lambda s, g: shortest_path(tmap, s, g))(starts, goals)``.

    Static arguments: none (the shapes).
    """
    start, goal = _check_nodes(tmap, start, goal)
    w = jnp.where(tmap.adjacent, tmap.distance, jnp.full((), jnp.inf, tmap.distance.dtype))
    return _dijkstra(w, start, goal)


def is_connected(tmap: TopologicalMap) -> Array:
    """Whether every node is reachable from node 0 (over all edges). Static: none."""
    return jnp.all(jnp.isfinite(fewest_hops(tmap, jnp.asarray(0), jnp.asarray(0)).dist))


def plot_map(tmap: TopologicalMap, positions, *, route: Route | None = None, ax=None):
    """Draw nodes at ``positions`` (``(num_nodes, 2)``, metres), edges, and optionally a route.

    Edge width grows with the co-sighting count. Returns the axes.
    """
    import matplotlib.pyplot as plt

    if ax is None:
        _, ax = plt.subplots()
    pos = np.asarray(positions, dtype=np.float64)
    adj = np.asarray(tmap.adjacent)
    cnt = np.asarray(tmap.count)
    if pos.shape != (adj.shape[0], 2):
        raise ValueError(f"positions must have shape ({adj.shape[0]}, 2), got {pos.shape}")
    cmax = max(int(cnt.max()), 1)
    for a, b in zip(*np.nonzero(np.triu(adj, 1))):
        ax.plot(*pos[[a, b]].T, color="0.6", lw=0.5 + 2.0 * cnt[a, b] / cmax, zorder=1)
    ax.scatter(*pos.T, s=40, color="tab:blue", zorder=2)
    for k, i in enumerate(np.asarray(tmap.node_ids)):
        ax.annotate(str(int(i)), pos[k], textcoords="offset points", xytext=(4, 4), fontsize=8)
    if route is not None and bool(route.found):
        nodes = np.asarray(route.nodes)[: int(route.length)]
        ax.plot(*pos[nodes].T, color="tab:red", lw=3, zorder=3, label="route")
    ax.set_aspect("equal")
    return ax
