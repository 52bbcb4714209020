"""Data association for EKF-SLAM with hidden landmark ids: gated nearest neighbour, joint
compatibility branch and bound (JCBB), and scoring of decisions against the simulator's truth.

JCBB (Neira & Tardós 2001) is a depth-first search with data-dependent pruning over the
pairings of one step's measurements. It runs on the host (NumPy) through ``jax.pure_callback``:
the search is irregular and exponential in the worst case, so a fixed-shape JAX version would
either enumerate every hypothesis or emulate a stack in a ``while_loop`` with masks; for the few
measurements of one step (``max_obs`` ≲ 10) the host recursion costs micro- to milliseconds, is
exact, and never recompiles. Under ``vmap`` the callback runs run by run (``vmap_method =
"sequential"``). Association decisions are discrete and pass no gradient.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from .. import metrics
from ._ekf_slam import (
    DROPPED,
    INITIALISED,
    REJECTED,
    UPDATED,
    EkfSlamState,
    _first_free,
    _mahalanobis_all,
)


def associate_nn(
    state: EkfSlamState,
    z: Float[ArrayLike, "2"],
    R: Float[ArrayLike, "2 2"],
    *,
    gate_prob: float | Float[ArrayLike, ""] = 0.99,
    new_prob: float | Float[ArrayLike, ""] = 0.999,
) -> tuple[Int[Array, ""], Int[Array, ""], Float[Array, " max_landmarks"]]:
    """Gated nearest-neighbour association of one **[range, bearing]** measurement.

    ``d²_j = ν_jᵀ S_j⁻¹ ν_j`` for every initialised slot ``j`` (``ν_j = [Δr, wrap(Δb)]``,
    ``S_j = H_j P H_jᵀ + R`` from the pose and slot blocks only, ``O(L)``), ``inf`` for unseen
    slots; ``j* = argmin_j d²_j`` (a masked argmin). Decision: ``d²_{j*} < χ²₂(gate_prob)`` →
    ``UPDATED`` slot ``j*``; ``d²_{j*} > χ²₂(new_prob)`` → ``INITIALISED`` in the first free slot
    (``DROPPED``, slot ``-1``, when all are taken); otherwise ``REJECTED`` (ambiguous, slot
    ``-1``). The two thresholds are separate on purpose: a measurement just outside the gate is
    more likely a poorly predicted known landmark than a new one.

    Returns ``(slot, event, d2)``. Static arguments: none. Batch:
    ``jax.vmap(associate_nn, in_axes=(None, 0, None))(state, zs, R)``.
    """
    z, R = jnp.asarray(z), jnp.asarray(R)
    dtype = state.mean.dtype
    gate = metrics.chi2_ppf(jnp.asarray(gate_prob, dtype), jnp.asarray(2.0, dtype))
    new_thr = metrics.chi2_ppf(jnp.asarray(new_prob, dtype), jnp.asarray(2.0, dtype))
    d2, _, _, _ = _mahalanobis_all(state, z.astype(dtype), R.astype(dtype))
    j = jnp.argmin(d2).astype(jnp.int32)
    d2min = d2[j]
    free, has_free = _first_free(state.seen)
    new = d2min > new_thr
    event = jnp.where(
        d2min < gate,
        UPDATED,
        jnp.where(new, jnp.where(has_free, INITIALISED, DROPPED), REJECTED),
    )
    slot = jnp.where(event == UPDATED, j, jnp.where(event == INITIALISED, free, -1))
    return slot.astype(jnp.int32), event.astype(jnp.int32), d2


def _joint_nis(pairs, nu, Hx, Hm, P, R) -> float:
    """``νᵀ S⁻¹ ν`` of the stacked innovations of ``pairs = [(i, j), …]`` with
    ``S = H P Hᵀ + I ⊗ R`` (``H`` has the pose and landmark-``j`` columns per pair)."""
    k = len(pairs)
    n = P.shape[0]
    H = np.zeros((2 * k, n))
    v = np.zeros(2 * k)
    for a, (i, j) in enumerate(pairs):
        H[2 * a : 2 * a + 2, :3] = Hx[i, j]
        H[2 * a : 2 * a + 2, 3 + 2 * j : 5 + 2 * j] = Hm[i, j]
        v[2 * a : 2 * a + 2] = nu[i, j]
    S = H @ P @ H.T + np.kron(np.eye(k), R)
    return float(v @ np.linalg.solve(S, v))


def jcbb_host(d2, nu, Hx, Hm, P, R, valid, gate, thresholds, max_nodes: int = 20000) -> np.ndarray:
    """JCBB on host arrays (NumPy): the largest jointly compatible set of pairings.

    Args (shapes with ``K`` measurements and ``L`` slots): ``d2 (K, L)`` individual squared
    Mahalanobis distances (``inf`` for unseen slots); ``nu (K, L, 2)`` innovations; ``Hx (K, L,
    2, 3)``, ``Hm (K, L, 2, 2)`` Jacobians; ``P (n, n)``; ``R (2, 2)``; ``valid (K,)``; ``gate``
    the individual gate; ``thresholds[k - 1]`` the joint gate ``χ²_{2k}`` for ``k`` pairings.

    Search (Neira & Tardós 2001): measurements in order; for each, every individually compatible
    unused slot (``d2 < gate``, nearest first) whose addition keeps the joint NIS below
    ``thresholds``, then the "unpaired" branch, taken only while ``pairings + remaining > best``
    (the bound). The best hypothesis has the most pairings, ties broken by the lower joint NIS.
    At most ``max_nodes`` nodes are visited (then the best so far is returned), bounding the
    worst case.

    Returns ``(K,)`` int32: the slot paired with each measurement, ``-1`` for none.
    """
    d2 = np.asarray(d2, np.float64)
    nu, Hx, Hm = (np.asarray(a, np.float64) for a in (nu, Hx, Hm))
    P, R = np.asarray(P, np.float64), np.asarray(R, np.float64)
    valid = np.asarray(valid, bool)
    thresholds = np.asarray(thresholds, np.float64)
    K = d2.shape[0]
    obs = [i for i in range(K) if valid[i]]
    cand = {i: [int(j) for j in np.argsort(d2[i], kind="stable") if d2[i, j] < gate] for i in obs}
    has = [len(cand[i]) > 0 for i in obs]
    remaining = [sum(has[k:]) for k in range(len(obs) + 1)]
    best = {"pairs": [], "nis": np.inf}
    nodes = [0]

    def rec(idx, pairs, used, nis):
        nodes[0] += 1
        if nodes[0] > max_nodes:
            return
        if idx == len(obs):
            if len(pairs) > len(best["pairs"]) or (
                len(pairs) == len(best["pairs"]) and pairs and nis < best["nis"]
            ):
                best["pairs"], best["nis"] = list(pairs), nis
            return
        i = obs[idx]
        for j in cand[i]:
            if j in used:
                continue
            new = [*pairs, (i, j)]
            jn = _joint_nis(new, nu, Hx, Hm, P, R)
            if jn < thresholds[len(new) - 1]:
                rec(idx + 1, new, used | {j}, jn)
        if len(pairs) + remaining[idx + 1] > len(best["pairs"]):
            rec(idx + 1, pairs, used, nis)

    rec(0, [], frozenset(), 0.0)
    out = np.full((K,), -1, np.int32)
    for i, j in best["pairs"]:
        out[i] = j
    return out


def _jcbb_callback(d2, nu, Hx, Hm, P, R, valid, gate, thresholds, max_nodes: int):
    """:func:`jcbb_host` from traced arrays (``jax.pure_callback``, sequential under vmap)."""
    args = jax.lax.stop_gradient((d2, nu, Hx, Hm, P, R, gate, thresholds))
    d2, nu, Hx, Hm, P, R, gate, thresholds = args
    out = jax.ShapeDtypeStruct((d2.shape[0],), jnp.int32)
    fn = lambda *a: jcbb_host(*a, max_nodes=max_nodes)
    return jax.pure_callback(
        fn, out, d2, nu, Hx, Hm, P, R, valid, gate, thresholds, vmap_method="sequential"
    )


def associate_jcbb(
    state: EkfSlamState,
    z: Float[ArrayLike, "max_obs 2"],
    valid: Bool[ArrayLike, " max_obs"],
    R: Float[ArrayLike, "2 2"],
    *,
    gate_prob: float = 0.99,
    max_nodes: int = 20000,
) -> Int[Array, " max_obs"]:
    """Joint compatibility (JCBB) association of one step's **[range, bearing]** measurements to
    the initialised slots of ``state``: :func:`jcbb_host` with the individual gate
    ``χ²₂(gate_prob)`` and the joint gates ``χ²_{2k}(gate_prob)``.

    Returns the slot of each measurement, ``-1`` for unpaired ones (padded ones included). Works
    under ``jit`` and ``vmap`` (host callback). Static arguments: ``max_nodes``.
    """
    z, valid, R = jnp.asarray(z), jnp.asarray(valid), jnp.asarray(R)
    dtype = state.mean.dtype
    K = z.shape[0]
    z_use = jnp.where(valid[:, None], z.astype(dtype), jnp.array([1.0, 0.0], dtype))
    d2, nu, Hx, Hm = jax.vmap(lambda zk: _mahalanobis_all(state, zk, R.astype(dtype)))(z_use)
    gate = metrics.chi2_ppf(jnp.asarray(gate_prob, dtype), jnp.asarray(2.0, dtype))
    dims = 2.0 * jnp.arange(1, K + 1, dtype=dtype)
    thresholds = metrics.chi2_ppf(jnp.full((K,), gate_prob, dtype), dims)
    return _jcbb_callback(d2, nu, Hx, Hm, state.cov, R, valid, gate, thresholds, max_nodes)


class AssociationScore(NamedTuple):
    """Association decisions of one run scored against the truth (host-side integers)."""

    num_measurements: int  # valid measurements
    wrong: int  # updates of a slot that was created for another landmark
    duplicates: int  # new slots for a landmark that already had one
    rejected: int  # ambiguous measurements left unused
    dropped: int  # measurements without a free slot
    error_rate: float  # (wrong + duplicates) / num_measurements
    slot_truth: np.ndarray  # (max_landmarks,) true id of the landmark that created each slot


def association_errors(
    slot: Int[ArrayLike, "num_steps max_obs"],
    event: Int[ArrayLike, "num_steps max_obs"],
    true_ids: Int[ArrayLike, "num_steps max_obs"],
    valid: Bool[ArrayLike, "num_steps max_obs"],
    max_landmarks: int,
) -> AssociationScore:
    """Score one run's association (``EkfSlamResult.slot`` / ``event``) against the simulator's
    ``true_ids`` (NumPy, host; one run — loop over a batch).

    Each slot takes the true id of the measurement that initialised it. In time then slot order,
    an ``UPDATED`` measurement is wrong when its slot belongs to another landmark, and an
    ``INITIALISED`` one is a duplicate when its landmark already owned a slot. ``REJECTED`` and
    ``DROPPED`` measurements are counted but are not errors.
    """
    slot, event, true_ids = (np.asarray(a) for a in (slot, event, true_ids))
    valid = np.asarray(valid, bool)
    owner = np.full((max_landmarks,), -1, np.int64)
    owned: set[int] = set()
    wrong = dup = rej = drop = n = 0
    T, K = slot.shape
    for t in range(T):
        for k in range(K):
            if not valid[t, k]:
                continue
            n += 1
            e, s, tid = int(event[t, k]), int(slot[t, k]), int(true_ids[t, k])
            if e == UPDATED:
                wrong += int(owner[s] != tid)
            elif e == INITIALISED:
                dup += int(tid in owned)
                owner[s] = tid
                owned.add(tid)
            elif e == REJECTED:
                rej += 1
            elif e == DROPPED:
                drop += 1
    return AssociationScore(
        num_measurements=n,
        wrong=wrong,
        duplicates=dup,
        rejected=rej,
        dropped=drop,
        error_rate=(wrong + dup) / max(n, 1),
        slot_truth=owner,
    )
