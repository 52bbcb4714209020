"""Initial guesses for SE(2) pose graphs: spanning-tree chaining and LAGO (orientation first).

Host-side (NumPy/SciPy), run once before a solve; never traced. LAGO follows Carlone, Aragues,
Castellanos and Bona, "A fast and accurate approximation for planar pose graph optimization"
(IJRR 2014) and gtsam's ``gtsam/slam/lago.cpp``: orientations by a regularised linear least
squares over all edges, then positions by a linear least squares with those orientations fixed.
"""

from __future__ import annotations

import collections
import math

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .. import io
from ._graph import PoseGraph

_TREES = ("bfs", "odometry")

__all__ = ["lago_initialize", "lago_orientations", "spanning_tree_initialize"]


class _Edges:
    """The real edges of a graph on the host (float64), and how to hand results back."""

    def __init__(self, g: io.PoseGraph2D | PoseGraph):
        if isinstance(g, io.PoseGraph2D):
            self.num_poses = g.num_poses
            self.i = np.asarray(g.i, np.int64)
            self.j = np.asarray(g.j, np.int64)
            self.z = np.asarray(g.z, np.float64)
            self.info = np.asarray(g.info, np.float64)
            self.pose_mask = np.ones(self.num_poses, bool)
            self.odometry = np.asarray(g.is_odometry, bool)
            self.dtype = None  # NumPy float64 out
        elif isinstance(g, PoseGraph):
            m = np.asarray(g.mask, bool)
            self.num_poses = g.num_poses
            self.i = np.asarray(g.i, np.int64)[m]
            self.j = np.asarray(g.j, np.int64)[m]
            self.z = np.asarray(g.z, np.float64)[m]
            L = np.asarray(g.sqrt_info, np.float64)[m]
            self.info = np.einsum("eki,ekj->eij", L, L)  # info = Lᵀ L
            self.pose_mask = np.asarray(g.pose_mask, bool)
            if not self.pose_mask[0]:
                raise ValueError("g: pose 0 (the root and gauge) must be a real pose")
            self.odometry = np.abs(self.i - self.j) == 1  # indices follow increasing ids
            self.dtype = g.z.dtype
            if not (np.all(np.isfinite(self.z)) and np.all(np.isfinite(self.info))):
                raise ValueError("g: real edges have non-finite z or sqrt_info")
            P = self.num_poses
            for name, idx in (("i", self.i), ("j", self.j)):
                if idx.size and (idx.min() < 0 or idx.max() >= P):
                    raise ValueError(f"g.{name}: pose indices must lie in [0, {P})")
            pads = ~self.pose_mask[np.concatenate([self.i, self.j])]
            if np.any(pads):
                raise ValueError(
                    "g: a real edge (mask = True) touches a pad pose (pose_mask = False)"
                )
        else:
            raise TypeError(
                f"g: expected an io.PoseGraph2D or a graph.PoseGraph, got {type(g).__name__}"
            )
        if self.num_poses == 0 or not self.pose_mask[0]:
            raise ValueError("g: pose 0 (the root and gauge) must be a real pose")
        # Self-loops (i == j) constrain nothing in the linear problems: leave them out.
        keep = self.i != self.j
        self.i, self.j, self.z, self.info = (
            self.i[keep],
            self.j[keep],
            self.z[keep],
            self.info[keep],
        )

    def out(self, a: np.ndarray):
        return a if self.dtype is None else jnp.asarray(a, dtype=self.dtype)


def _bfs_tree(e: _Edges, tree: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Spanning tree from pose 0 by a (0-1) breadth-first search; ties go to file order.

    ``tree="bfs"``: every edge costs 1 (fewest edges from the root). ``tree="odometry"``:
    crossing an odometry edge (``e.odometry``) costs 0 and any other 1, so each path uses the
    fewest loop closures; with a complete odometry chain the tree is that chain (gtsam's
    odometric path).

    Returns ``(order, parent, edge)``: the poses in the order they were settled (root first; a
    parent always precedes its children), and for each pose its parent and the index of the
    edge joining them (``-1`` at the root). Raises ``ValueError`` if a real pose is not
    reachable from pose 0.
    """
    P = e.num_poses
    adj: list[list[tuple[int, int, int]]] = [[] for _ in range(P)]
    if tree not in _TREES:
        raise ValueError(f"tree: expected one of {_TREES}, got {tree!r}")
    cost = np.where(e.odometry & (tree == "odometry"), 0, 1).tolist()
    for k, (a, b) in enumerate(zip(e.i.tolist(), e.j.tolist())):
        adj[a].append((b, k, cost[k]))
        adj[b].append((a, k, cost[k]))
    big = P + 1
    dist = [big] * P
    parent = np.full(P, -1, np.int64)
    edge = np.full(P, -1, np.int64)
    done = np.zeros(P, bool)
    dist[0] = 0
    queue = collections.deque([0])
    order = []
    while queue:
        u = queue.popleft()
        if done[u]:
            continue
        done[u] = True
        order.append(u)
        du = dist[u]
        for v, k, c in adj[u]:
            if not done[v] and du + c < dist[v]:
                dist[v] = du + c
                parent[v], edge[v] = u, k
                if c == 0:
                    queue.appendleft(v)
                else:
                    queue.append(v)
    missing = np.flatnonzero(e.pose_mask & ~done)
    if missing.size:
        raise ValueError(
            f"g: the graph is disconnected: {missing.size} of {int(e.pose_mask.sum())} poses are "
            f"not reachable from pose 0 (first: pose index {int(missing[0])}); the gauge of each "
            "component would be undetermined"
        )
    return np.asarray(order, np.int64), parent, edge


def _chain_orientations(e: _Edges, order, parent, edge) -> np.ndarray:
    """Unwrapped θ of every pose by summing the tree edges' dθ from the root (θ_0 = 0)."""
    theta = np.zeros(e.num_poses)
    for v in order[1:].tolist():
        u, k = parent[v], edge[v]
        dth = e.z[k, 2] if e.i[k] == u else -e.z[k, 2]
        theta[v] = theta[u] + dth
    return theta


def _wrap(theta: np.ndarray) -> np.ndarray:
    # Host float64 wrap to [-π, π) (geometry.wrap_angle is the traced JAX twin).
    w = np.mod(theta + np.pi, 2.0 * np.pi) - np.pi
    return np.where(w >= np.pi, w - 2.0 * np.pi, w)


def _rot(theta: np.ndarray) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)  # (..., 2, 2)


def _block_lstsq(e: _Edges, A_i, A_j, Om, c, what: str) -> np.ndarray:
    """Solve the linear LS ``min Σ_e ‖A_i[e] x_{i_e} + A_j[e] x_{j_e} − c[e]‖²_{Om[e]}`` with
    ``x_0 = 0`` (the root; unknowns of d values per pose) by a sparse factorisation of the normal
    equations ``Σ Aᵀ Ω A`` on the host (SciPy ``spsolve``). Returns (num_poses, d); pad poses 0.
    """
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla

    d = c.shape[-1]
    P = e.num_poses
    unknown = np.flatnonzero(e.pose_mask)
    unknown = unknown[unknown != 0]
    idx = np.full(P, -1, np.int64)
    idx[unknown] = np.arange(unknown.size)
    n = unknown.size
    x = np.zeros((P, d))
    if n == 0:
        return x
    ia, ib = idx[e.i], idx[e.j]
    ar = np.arange(d)
    rows, cols, vals = [], [], []
    rhs = np.zeros((n, d))
    blocks = {"i": (ia, A_i), "j": (ib, A_j)}
    for r_idx, Ar in blocks.values():
        ok_r = r_idx >= 0
        AtO = np.einsum("eka,ekl->eal", Ar, Om)  # Aᵀ Ω
        np.add.at(rhs, r_idx[ok_r], np.einsum("eal,el->ea", AtO, c)[ok_r])
        for c_idx, Ac in blocks.values():
            ok = ok_r & (c_idx >= 0)
            rr = d * r_idx[ok][:, None, None] + ar[None, :, None]
            cc = d * c_idx[ok][:, None, None] + ar[None, None, :]
            rr, cc = np.broadcast_arrays(rr, cc)
            rows.append(rr.ravel())
            cols.append(cc.ravel())
            vals.append(np.einsum("eal,elb->eab", AtO, Ac)[ok].ravel())
    H = sp.csc_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(d * n, d * n)
    )
    with np.errstate(all="ignore"):
        sol = np.asarray(spla.spsolve(H, rhs.ravel()), np.float64)
    if not np.all(np.isfinite(sol)):
        raise ValueError(f"g: the {what} system is singular (non-finite solution)")
    x[unknown] = sol.reshape(n, d)
    return x


def _lago_theta(e: _Edges, tree: str) -> np.ndarray:
    order, parent, edge = _bfs_tree(e, tree)
    theta_tree = _chain_orientations(e, order, parent, edge)
    dth = e.z[:, 2]
    # Regularise: δ_e = dθ_e + 2π k_e, k_e = round((θ_j − θ_i − dθ_e) / 2π) on the tree angles.
    k = np.round((theta_tree[e.j] - theta_tree[e.i] - dth) / (2.0 * math.pi))
    delta = dth + 2.0 * math.pi * k
    w = _rot_weight(e)
    # Weighted LS min Σ w_e (θ_j − θ_i − δ_e)² with θ_0 = 0 (the weighted Laplacian system).
    E = e.z.shape[0]
    one = np.ones((E, 1, 1))
    return _block_lstsq(e, -one, one, w[:, None, None], delta[:, None], "orientation")[:, 0]


def _rot_weight(e: _Edges) -> np.ndarray:
    # The marginal information of dθ, 1/Σ_θθ = Ω_θθ − Ω_θt Ω_tt⁻¹ Ω_tθ (= Ω_θθ for a diagonal Ω,
    # i.e. gtsam's 1/σ_θ²).
    Ott, Otq, Oqq = e.info[:, :2, :2], e.info[:, :2, 2], e.info[:, 2, 2]
    w = Oqq - np.einsum("ek,ek->e", Otq, np.linalg.solve(Ott, Otq[..., None])[..., 0])
    if not np.all(w > 0):
        raise ValueError("g: an edge has a non-positive marginal rotational information")
    return w


def _vinv(phi: np.ndarray) -> np.ndarray:
    """(E, 2, 2) ``V(φ)⁻¹ = [[a, φ/2], [−φ/2, a]]``, ``a = (φ/2) cot(φ/2)`` (Logmap's translation
    map; a Taylor branch near 0 — host twin of :func:`geometry.log`'s)."""
    small = np.abs(phi) < 1e-4
    h = 0.5 * np.where(small, 1.0, phi)
    a = np.where(small, 1.0 - phi**2 / 12.0 - phi**4 / 720.0, h * np.cos(h) / np.sin(h))
    hh = 0.5 * phi
    return np.stack([np.stack([a, hh], -1), np.stack([-hh, a], -1)], -2)


def _positions(e: _Edges, theta: np.ndarray) -> np.ndarray:
    """The positions minimising F exactly with the orientations fixed (F is quadratic in them).

    With θ fixed, edge e's gtsam residual is ``[u_e; φ_e]`` with the known rotation error
    ``φ_e = wrap(θ_j − θ_i − dθ_e)`` and the translation part
    ``u_e = M_e (t_j − t_i) − M_e R_i t_ij``, ``M_e = V(φ_e)⁻¹ R(dθ_e)ᵀ R(θ_i)ᵀ`` (linear in t).
    Minimising ``½ [u; φ]ᵀ Ω [u; φ]`` over u is the weighted LS ``‖u + Ω_tt⁻¹ Ω_tθ φ‖²_{Ω_tt}``.
    """
    phi = _wrap(theta[e.j] - theta[e.i] - e.z[:, 2])
    M = np.einsum("eab,ecb,edc->ead", _vinv(phi), _rot(e.z[:, 2]), _rot(theta[e.i]))
    Ri = _rot(theta[e.i])
    Ott, Otq = e.info[:, :2, :2], e.info[:, :2, 2]
    shift = np.linalg.solve(Ott, (Otq * phi[:, None])[..., None])[..., 0]
    c = np.einsum("eab,ebc,ec->ea", M, Ri, e.z[:, :2]) - shift
    return _block_lstsq(e, -M, M, Ott, c, "position")


def lago_orientations(
    g: io.PoseGraph2D | PoseGraph, *, tree: str = "bfs"
) -> Float[Array, " num_poses"] | np.ndarray:
    """LAGO's orientation estimate: unwrapped θ of every pose by a regularised linear LS.

    1. A spanning tree from pose 0 (``tree``); chaining its edges' ``dθ`` gives tree
       orientations ``θ̃`` (not wrapped).
    2. Every edge's relative angle is regularised to ``δ_e = dθ_e + 2π k_e`` with
       ``k_e = round((θ̃_j − θ̃_i − dθ_e) / 2π)`` (the integer that closes the cycle the edge
       makes with the tree; ``k_e = 0`` on tree edges).
    3. ``θ = argmin Σ_e w_e (θ_j − θ_i − δ_e)²`` with ``θ_0 = 0``, where ``w_e = 1/Σ_θθ`` is the
       marginal rotational information of the edge (``Ω_θθ − Ω_θt Ω_tt⁻¹ Ω_tθ``; for diagonal
       information this is gtsam's ``1/σ_θ²``). Solved once on the host by a sparse
       factorisation (SciPy ``spsolve`` of the weighted Laplacian with the root removed).

    This equals gtsam's ``lago.initializeOrientations`` (with a prior on pose 0 at θ = 0) when
    both pick the same ``k_e`` — always with ``tree="odometry"`` on a graph with a complete
    odometry chain (gtsam's default tree). The tree changes ``k_e`` only on cycles whose
    accumulated angular error is near ±π (MITb: F 24.9 at :func:`lago_initialize` with
    ``"bfs"``, 607 with ``"odometry"``).

    Host-side, not traced or differentiable (NumPy/SciPy; the graph's values are read once).
    Static: everything (it is not a JAX function).

    Args:
        g: an :class:`io.PoseGraph2D` as read, or a :class:`PoseGraph` (only edges with
            ``mask = True`` count; pad poses get 0).
        tree: the spanning tree, ``"bfs"`` (breadth-first from pose 0 over all edges, fewest
            edges to the root) or ``"odometry"`` (breadth-first preferring odometry edges —
            consecutive ids, or consecutive indices for a ``PoseGraph`` — gtsam's odometric
            path when the chain is complete). Only the choice of ``k_e`` depends on it.

    Returns:
        (num_poses,) unwrapped orientations in radians, ``θ_0 = 0``: a float64 NumPy array for an
        ``io.PoseGraph2D``, a JAX array of ``g.z``'s dtype for a ``PoseGraph``.

    Raises:
        TypeError: ``g`` of another type. ValueError: an unknown ``tree``, a real pose not
        connected to pose 0, a pad pose 0 or one touched by a real edge, non-finite values, or
        information without a positive rotational part.
    """
    e = _Edges(g)
    return e.out(_lago_theta(e, tree))


def lago_initialize(
    g: io.PoseGraph2D | PoseGraph, *, tree: str = "bfs"
) -> Float[Array, "num_poses 3"] | np.ndarray:
    """LAGO initial guess: orientations first (:func:`lago_orientations`), then positions.

    With the orientations ``θ`` fixed, each edge's translation constraint
    ``R(θ_i)ᵀ (t_j − t_i) = t_ij`` is linear in the positions, and so is gtsam's whole residual:
    its translation part is ``u_e = M_e (R(θ_i)ᵀ (t_j − t_i) − t_ij)`` with the known
    ``M_e = V(φ_e)⁻¹ R(dθ_e)ᵀ`` (``φ_e = wrap(θ_j − θ_i − dθ_e)``, ``V⁻¹`` Logmap's translation
    map), and F is exactly quadratic in the positions. They solve
    ``min Σ_e ‖u_e + Ω_tt⁻¹ Ω_tθ φ_e‖²_{Ω_tt}`` with ``t_0 = 0`` — the exact minimiser of F over
    the positions given ``θ``. (Weighting the plain ``R(θ_i)ᵀ (t_j − t_i) − t_ij`` by ``Ω_tt``
    instead gives F ≈ 1e8 on INTEL, whose near-singular ``Ω_tt`` punish the small rotation
    ``M_e``; with ``M_e`` it gives 110.3.) Solved once on the host by a sparse factorisation
    (SciPy ``spsolve`` of the 2P×2P normal equations with the root removed). Unlike gtsam's
    ``lago::initialize``, which follows with one linearised 3-DoF step around ``θ`` using
    diagonal noise models only, the orientations are kept as estimated; a GN/LM solve
    (:func:`solve`) refines both.

    The result is in the frame of pose 0 (pose 0 at the identity; F is gauge-invariant), with θ
    wrapped to [-π, π). On a graph with exact measurements it is the truth in that frame.

    Host-side, not traced or differentiable. Static: everything.

    Args:
        g: an :class:`io.PoseGraph2D` as read, or a :class:`PoseGraph` (only edges with
            ``mask = True`` count; pad poses are put at the origin).
        tree: the spanning tree, ``"bfs"`` (breadth-first from pose 0 over all edges, fewest
            edges to the root) or ``"odometry"`` (breadth-first preferring odometry edges —
            consecutive ids, or consecutive indices for a ``PoseGraph`` — gtsam's odometric
            path when the chain is complete). See :func:`lago_orientations`.

    Returns:
        (num_poses, 3) poses ``(x, y, θ)`` (metres, radians): a float64 NumPy array for an
        ``io.PoseGraph2D``, a JAX array of ``g.z``'s dtype for a ``PoseGraph`` (ready for
        :func:`solve`).

    Raises:
        As :func:`lago_orientations`.
    """
    e = _Edges(g)
    theta = _lago_theta(e, tree)
    poses = np.concatenate([_positions(e, theta), _wrap(theta)[:, None]], axis=1)
    poses[~e.pose_mask] = 0.0
    return e.out(poses)


def spanning_tree_initialize(
    g: io.PoseGraph2D | PoseGraph, *, tree: str = "bfs"
) -> Float[Array, "num_poses 3"] | np.ndarray:
    """Chain the edges of a BFS spanning tree from pose 0: the cheap initial guess.

    Pose 0 is the identity; a pose reached from its tree parent ``u`` by edge ``e`` is
    ``compose(x_u, z_e)`` if the edge points ``u → v`` and ``compose(x_u, inverse(z_e))`` if it
    points ``v → u``. Edges off the tree are ignored (their errors pile up along the tree —
    :func:`lago_initialize` uses them all); ``tree="odometry"`` is plain odometry chaining
    when the chain is complete.

    Host-side, not traced or differentiable. Static: everything.

    Args:
        g: an :class:`io.PoseGraph2D` as read, or a :class:`PoseGraph` (only edges with
            ``mask = True`` count; pad poses are put at the origin).
        tree: the spanning tree, ``"bfs"`` (breadth-first from pose 0 over all edges, fewest
            edges to the root) or ``"odometry"`` (breadth-first preferring odometry edges —
            consecutive ids, or consecutive indices for a ``PoseGraph`` — gtsam's odometric
            path when the chain is complete).

    Returns:
        (num_poses, 3) poses ``(x, y, θ)``, θ wrapped to [-π, π): a float64 NumPy array for an
        ``io.PoseGraph2D``, a JAX array of ``g.z``'s dtype for a ``PoseGraph``.

    Raises:
        As :func:`lago_orientations`.
    """
    e = _Edges(g)
    order, parent, edge = _bfs_tree(e, tree)
    theta = _chain_orientations(e, order, parent, edge)
    t = np.zeros((e.num_poses, 2))
    for v in order[1:].tolist():
        u, k = parent[v], edge[v]
        if e.i[k] == u:  # x_v = x_u ∘ z: t_v = t_u + R(θ_u) t_z
            t[v] = t[u] + _rot(theta[u]) @ e.z[k, :2]
        else:  # x_v = x_u ∘ z⁻¹: t_v = t_u − R(θ_v) t_z
            t[v] = t[u] - _rot(theta[v]) @ e.z[k, :2]
    poses = np.concatenate([t, _wrap(theta)[:, None]], axis=1)
    poses[~e.pose_mask] = 0.0
    return e.out(poses)
