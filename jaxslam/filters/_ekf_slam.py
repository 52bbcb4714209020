"""EKF-SLAM with range-bearing landmarks: a fixed capacity of landmark slots, O(n) prediction,
O(n²) structured sequential updates, landmark initialisation by the inverse observation model,
known or hidden data association (see :mod:`._association`), and a ``lax.scan`` over a sequence.

State layout: ``mean = [x, y, θ, m1x, m1y, …, mLx, mLy]``, ``n = 3 + 2 L`` with ``L =
max_landmarks`` slots. An unseen slot has mean 0 and zero rows/columns in ``cov`` (it is never
read until it is initialised), so the state keeps a static shape under ``jit``/``vmap``.
"""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from .. import geometry, metrics, models
from ._gaussian import Gaussian
from ._localization import _fail_if, _per_step_Q
from ._predict import MotionFn
from ._update import UpdateInfo, _symmetrize

# event codes of one measurement slot (EkfSlamResult.event)
PADDED, UPDATED, INITIALISED, REJECTED, DROPPED = 0, 1, 2, 3, 4
_ASSOCIATIONS = ("known", "nn", "jcbb")


class EkfSlamState(eqx.Module):
    """EKF-SLAM belief over the pose and a fixed capacity of landmark slots (arrays only).

    ``mean = [x, y, θ, m1x, m1y, …]`` (metres, radians; world frame), ``cov`` its ``n × n``
    covariance, ``n = 3 + 2 max_landmarks``. ``seen[j]`` marks initialised slots (unseen slots
    have zero mean and zero covariance rows). ``source_id[j]`` is bookkeeping only, never read by
    the filter: the ``ids`` entry of the measurement that initialised slot ``j`` (the landmark id
    in known-id mode, whatever label the caller passed in hidden-id mode), ``-1`` while unseen.
    ``num_dropped`` counts measurements that were ignored because no slot was available (see
    :func:`run_ekf_slam`'s capacity policy).
    """

    mean: Float[Array, " n"]
    cov: Float[Array, "n n"]
    seen: Bool[Array, " max_landmarks"]
    source_id: Int[Array, " max_landmarks"]
    num_dropped: Int[Array, ""]

    @property
    def pose(self) -> Gaussian:
        """The marginal belief over the pose ``(x, y, θ)``."""
        return Gaussian(mean=self.mean[..., :3], cov=self.cov[..., :3, :3])

    @property
    def landmarks(self) -> Float[Array, "*batch max_landmarks 2"]:
        """Landmark means, one row per slot (rows of unseen slots are 0); a batched state (the
        per-step states of a run, a vmapped batch) gives its leading axes too."""
        return self.mean[..., 3:].reshape(*self.mean.shape[:-1], -1, 2)


class EkfSlamResult(eqx.Module):
    """The output of :func:`run_ekf_slam` (arrays only; a plain ``jax.jit`` can return it).

    Only the pose marginals are stored per step (a full ``(T, n, n)`` history would dominate the
    memory of a vmapped batch); ``final`` holds the whole last belief. Time convention as
    :class:`jaxslam.sim.LandmarkRun`: step ``t`` predicts with control ``t`` and then processes
    measurement set ``t``; ``pose[0]`` is the initial belief.
    """

    final: EkfSlamState
    pose: Gaussian  # mean (T + 1, 3), cov (T + 1, 3, 3): filtered pose marginals
    log_likelihood: Float[Array, " num_steps"]  # Σ over the step's updates of log N(ν; 0, S)
    nis: Float[Array, " num_steps"]  # Σ over the step's updates of νᵀ S⁻¹ ν
    num_updates: Int[Array, " num_steps"]  # applied updates (initialisations not counted)
    slot: Int[Array, "num_steps max_obs"]  # slot updated/initialised by each measurement, or -1
    event: Int[Array, "num_steps max_obs"]  # PADDED 0, UPDATED 1, INITIALISED 2, REJECTED 3,
    #                                         DROPPED 4

    @property
    def total_log_likelihood(self) -> Float[Array, ""]:
        """``Σ_t`` of the per-step log-likelihoods of the applied updates."""
        return jnp.sum(self.log_likelihood, axis=-1)


def init_slam_state(initial: Gaussian, max_landmarks: int) -> EkfSlamState:
    """An EKF-SLAM state with the pose belief ``initial`` (mean ``(3,)``, cov ``(3, 3)``) and
    ``max_landmarks`` empty slots.

    Static arguments: ``max_landmarks``. Batch: ``jax.vmap(lambda b: init_slam_state(b, L))(bs)``.
    """
    if not isinstance(max_landmarks, int) or isinstance(max_landmarks, bool) or max_landmarks < 1:
        raise ValueError(f"max_landmarks must be a Python int >= 1, got {max_landmarks!r}")
    m, P = jnp.asarray(initial.mean), jnp.asarray(initial.cov)
    if m.shape != (3,) or P.shape != (3, 3) or not jnp.issubdtype(m.dtype, jnp.floating):
        raise ValueError(
            "initial must be a floating pose belief, mean (3,) and cov (3, 3), got "
            f"{m.shape} {m.dtype} and {P.shape}"
        )
    n = 3 + 2 * max_landmarks
    mean = jnp.zeros((n,), m.dtype).at[:3].set(m)
    cov = jnp.zeros((n, n), m.dtype).at[:3, :3].set(P.astype(m.dtype))
    return EkfSlamState(
        mean=mean,
        cov=cov,
        seen=jnp.zeros((max_landmarks,), bool),
        source_id=jnp.full((max_landmarks,), -1, jnp.int32),
        num_dropped=jnp.zeros((), jnp.int32),
    )


def slam_predict(
    motion_fn: MotionFn,
    state: EkfSlamState,
    u: Float[ArrayLike, " nu"],
    Q: Float[ArrayLike, "nw nw"],
    *,
    fused: bool = False,
) -> EkfSlamState:
    """EKF-SLAM prediction: only the pose moves, so only the pose block and the pose–map
    cross-covariances change (O(n), not a dense ``A P Aᵀ`` on the full state).

    ``x' = f(x, u, 0)``, ``P'_xx = A P_xx Aᵀ + W Q Wᵀ``, ``P'_xm = A P_xm``, ``P'_mm = P_mm``,
    with ``A = ∂f/∂x``, ``W = ∂f/∂w`` from :func:`jaxslam.models.jacobians` (``jax.jacfwd``).

    ``fused``: the small products written elementwise, no ``dot`` (see :func:`run_ekf_slam`).

    Static arguments: ``motion_fn``, ``fused``. Batch:
    ``jax.vmap(lambda s, u: slam_predict(f, s, u, Q))``.
    """
    u, Q = jnp.asarray(u), jnp.asarray(Q)
    x, P = state.mean[:3], state.cov
    w0 = jnp.zeros((Q.shape[0],), x.dtype)
    A, W = models.jacobians(motion_fn, x, u, w0)
    mm = _small_matmul if fused else jnp.matmul
    top = mm(A, P[:3, :])  # rows of the pose: [A P_xx, A P_xm]
    top = top.at[:, :3].set(_symmetrize(mm(top[:, :3], A.T) + mm(mm(W, Q), W.T)))
    zero = jnp.zeros((), jnp.int32)
    cov = jax.lax.dynamic_update_slice(P, top, (zero, zero))
    cov = jax.lax.dynamic_update_slice(cov, top.T, (zero, zero))
    mean = state.mean.at[:3].set(motion_fn(x, u, w0))
    return eqx.tree_at(lambda s: (s.mean, s.cov), state, (mean, cov))


def _pose_and_landmark_rows(P: Array, i0: Array) -> Array:
    """``P[idx, :]`` with ``idx = [0, 1, 2, i0, i0 + 1]`` (pose and one landmark), ``(5, n)``:
    contiguous rows (``P`` is exactly symmetric, so these are also the columns ``P[:, idx]ᵀ``)."""
    return jnp.concatenate([P[:3], jax.lax.dynamic_slice_in_dim(P, i0, 2, axis=0)], axis=0)


def _landmark(mean: Array, slot: Array) -> Array:
    return jax.lax.dynamic_slice_in_dim(mean, 3 + 2 * slot, 2)


def _predicted_measurement(mean: Array, slot: Array):
    """``ẑ = range_bearing(x, m_slot)`` and its Jacobians ``H_x (2, 3)``, ``H_m (2, 2)``."""
    x, m = mean[:3], _landmark(mean, slot)
    zhat = models.range_bearing(x, m)
    Hx, Hm = jax.jacfwd(models.range_bearing, argnums=(0, 1))(x, m)
    return zhat, Hx, Hm


def _clip_slot(slot, L: int) -> Array:
    return jnp.clip(jnp.asarray(slot).astype(jnp.int32), 0, L - 1)


def _inv2(S: Array) -> tuple[Array, Array]:
    """Closed-form inverse and determinant of a symmetric 2 × 2 matrix ``[[a, b], [b, c]]``:
    ``S⁻¹ = [[c, −b], [−b, a]] / det``, ``det = a c − b²`` (no LAPACK call; an exact formula, used
    for the innovation covariance, which is PD by construction)."""
    a, b, c = S[0, 0], 0.5 * (S[0, 1] + S[1, 0]), S[1, 1]
    det = a * c - b * b
    inv = jnp.stack([jnp.stack([c, -b]), jnp.stack([-b, a])]) / det
    return inv, det


def _small_matmul(A: Array, B: Array) -> Array:
    """``A @ B`` for a small inner dimension, as a sum of elementwise products (XLA:CPU fuses it
    with its producers and consumers; a ``dot`` is a separate, per-call-overhead-dominated kernel
    at these sizes, and under ``vmap`` a batched one)."""
    out = A[:, 0, None] * B[None, 0]
    for k in range(1, A.shape[1]):
        out = out + A[:, k, None] * B[None, k]
    return out


def _update_arrays(mean, P, z, slot, R, valid, fused=False):
    """The arithmetic of :func:`slam_update` on bare arrays; returns ``(mean', P', info)``.

    Everything is computed on rows (``Cᵀ = H P``, ``Kᵀ``, ``Fᵀ`` are ``(2, n)``), so the final
    O(n²) pass reads contiguous memory; the small products are written out elementwise, except
    ``[Kᵀ; Fᵀ]``, whose product XLA must materialise (see below)."""
    dtype = mean.dtype
    i0 = 3 + 2 * slot
    zhat, Hx, Hm = _predicted_measurement(mean, slot)
    Hs = jnp.concatenate([Hx, Hm], axis=1)  # (2, 5)
    z_safe = jnp.where(valid, z, jax.lax.stop_gradient(zhat))
    nu = jnp.where(valid, models.range_bearing_residual(z_safe, zhat), jnp.zeros((2,), dtype))
    Ct = _small_matmul(Hs, _pose_and_landmark_rows(P, i0))  # (P Hᵀ)ᵀ = H P, (2, n)
    Cs = jnp.concatenate([Ct[:, :3], jax.lax.dynamic_slice_in_dim(Ct, i0, 2, axis=1)], axis=1)
    S = _symmetrize(_small_matmul(Cs, Hs.T) + R)  # H P Hᵀ + R, (2, 2)
    Sinv, det = _inv2(S)
    # Joseph form, expanded: (I − K H) P (I − K H)ᵀ + K R Kᵀ = P − K Cᵀ − C Kᵀ + K S Kᵀ
    #                                                         = P − ½ (K Fᵀ + F Kᵀ), F = 2C − K S
    # [Kᵀ; Fᵀ] = [S⁻¹; 2 I − S S⁻¹] Cᵀ (Fᵀ = 2 Cᵀ − S Kᵀ, S symmetric), one small product: XLA
    # materialises it, where elementwise producers are fused into the O(n²) pass and recomputed
    # for each of its elements
    SSinv = _small_matmul(S, Sinv) if fused else S @ Sinv
    M = jnp.concatenate([Sinv, 2.0 * jnp.eye(2, dtype=dtype) - SSinv], axis=0)
    M = jnp.where(valid, M, jnp.zeros_like(M))  # K = F = 0: an exact no-op
    if fused:  # no dot (see run_ekf_slam); the barrier keeps the product materialised
        KF4 = jax.lax.optimization_barrier(_small_matmul(M, Ct))
    else:
        KF4 = jnp.einsum("ij,jn->in", M, Ct)  # (4, n)
    Kt, Ft = KF4[:2], KF4[2:]
    new_mean = mean + (nu[0] * Kt[0] + nu[1] * Kt[1])
    new_mean = new_mean.at[2].set(jnp.where(valid, geometry.wrap_angle(new_mean[2]), mean[2]))
    # elementwise outer products (one fused pass over P, no n × n dot outputs); with K = F = 0
    # (valid False) P − ½ (0 + 0) is P bit for bit
    KF = Kt[0][:, None] * Ft[0][None, :] + Kt[1][:, None] * Ft[1][None, :]
    FK = Ft[0][:, None] * Kt[0][None, :] + Ft[1][:, None] * Kt[1][None, :]
    new_P = P - 0.5 * (KF + FK)
    nis = jnp.sum(nu[:, None] * Sinv * nu[None, :]) if fused else nu @ Sinv @ nu
    ll = -0.5 * (nis + jnp.log(det) + jnp.asarray(2 * math.log(2.0 * math.pi), dtype))
    zero = jnp.zeros((), dtype)
    info = UpdateInfo(
        innovation=nu,
        S=S,
        nis=jnp.where(valid, nis, zero),
        log_likelihood=jnp.where(valid, ll, zero),
        valid=valid,
    )
    return new_mean, new_P, info


def slam_update(
    state: EkfSlamState,
    z: Float[ArrayLike, "2"],
    slot: Int[ArrayLike, ""],
    R: Float[ArrayLike, "2 2"],
    *,
    valid: bool | Bool[ArrayLike, ""] = True,
    fused: bool = False,
) -> tuple[EkfSlamState, UpdateInfo]:
    """Structured EKF update of the state with a **[range, bearing]** measurement of the
    (initialised) landmark in ``slot``.

    ``h(x) = range_bearing(x[:3], x[3+2j : 5+2j])``: only the pose and slot ``j`` columns of
    ``H`` are non-zero, ``H_s = [H_x H_m]`` (2 × 5, ``jax.jacfwd`` w.r.t. those 5 coordinates).
    With ``idx`` those 5 columns: ``C = P Hᵀ = P[:, idx] H_sᵀ`` (n × 2), ``S = H_s C[idx] + R``
    (2 × 2, symmetrised), ``K = C S⁻¹`` (closed-form 2 × 2 inverse), ``ν = [Δr, wrap(Δb)]``,
    ``μ' = μ + K ν`` (θ wrapped), and the Joseph form

        ``P' = (I − K H) P (I − K H)ᵀ + K R Kᵀ = P − K Cᵀ − C Kᵀ + K S Kᵀ = P − ½ (K Fᵀ + F Kᵀ)``,
        ``F = 2 C − K S``,

    an identity for *any* gain ``K`` (no optimal-gain simplification), evaluated as one symmetric
    rank-2 correction: a single O(n²) pass over ``P``, bit-exactly symmetric. The Joseph form
    (rather than ``P − K S Kᵀ``) is the same arithmetic as filterpy's
    ``ExtendedKalmanFilter.update`` and is what the generic :func:`jaxslam.filters.update` uses.

    ``valid = False`` is an exact no-op: the gain is zeroed, so ``μ`` and ``P`` come back
    bit-identical (an unseen ``slot`` is the caller's to avoid). ``R`` is not validated here
    (:func:`run_ekf_slam` validates it once).

    Returns ``(state, info)`` with :class:`UpdateInfo` (``ν``, ``S``, NIS, log-likelihood).
    ``fused``: the small products elementwise, no ``dot`` (see :func:`run_ekf_slam`).
    Static arguments: ``fused``. Batch: ``jax.vmap(slam_update, in_axes=(0, 0, 0, None))``.
    """
    z, R = jnp.asarray(z), jnp.asarray(R)
    valid = jnp.asarray(valid)
    slot = _clip_slot(slot, state.seen.shape[0])
    new_mean, new_P, info = _update_arrays(state.mean, state.cov, z, slot, R, valid, fused)
    return eqx.tree_at(lambda s: (s.mean, s.cov), state, (new_mean, new_P)), info


def _init_terms(mean, P, z, slot, R):
    """The new landmark's mean ``m = g(x, z)`` and covariance rows ``[P_m·]`` ``(2, n)`` (the
    block ``P_mm`` at its own columns) of :func:`add_landmark`."""
    i0 = 3 + 2 * slot
    x = mean[:3]
    m = models.inverse_range_bearing(x, z)
    Gx, Gz = jax.jacfwd(models.inverse_range_bearing, argnums=(0, 1))(x, z)
    rows = _small_matmul(Gx, P[:3])  # (2, n): P_m· = G_x P_x·
    Pmm = _symmetrize(_small_matmul(rows[:, :3], Gx.T) + _small_matmul(_small_matmul(Gz, R), Gz.T))
    zero = jnp.zeros_like(i0)
    return jax.lax.dynamic_update_slice(rows, Pmm, (zero, i0)), m


def add_landmark(
    state: EkfSlamState,
    z: Float[ArrayLike, "2"],
    slot: Int[ArrayLike, ""],
    R: Float[ArrayLike, "2 2"],
    *,
    valid: bool | Bool[ArrayLike, ""] = True,
    source_id: int | Int[ArrayLike, ""] = -1,
) -> EkfSlamState:
    """Initialise landmark ``slot`` from its first **[range, bearing]** measurement ``z``.

    ``m = g(x, z) = models.inverse_range_bearing(x, z)`` with ``G_x = ∂g/∂x``, ``G_z = ∂g/∂z``
    (``jax.jacfwd``): ``P_mm = G_x P_xx G_xᵀ + G_z R G_zᵀ``, ``P_m· = G_x P_x·`` (the cross
    covariances with the pose and every initialised landmark), never an isotropic prior. The
    measurement is used up by the initialisation (it adds no likelihood term). ``O(n)``
    arithmetic: the two rows and columns are written in place.

    ``valid = False`` is an exact no-op. Static arguments: none.
    """
    z, R = jnp.asarray(z), jnp.asarray(R)
    valid = jnp.asarray(valid)
    mean, P = state.mean, state.cov
    dtype = mean.dtype
    slot = _clip_slot(slot, state.seen.shape[0])
    i0 = 3 + 2 * slot
    z = jnp.where(valid, z, jnp.array([1.0, 0.0], dtype))  # no NaN in a masked-off branch
    # the new landmark's terms behind a cond on small outputs only (P is written below, outside
    # it: a cond returning P would copy it); under vmap with a batched mask both branches run
    rows, m = jax.lax.cond(
        valid,
        lambda: _init_terms(mean, P, z, slot, R),
        lambda: (jnp.zeros((2, P.shape[0]), dtype), jnp.zeros((2,), dtype)),
    )
    zero = jnp.zeros_like(i0)
    # rows then columns i0, i0 + 1, written in place (O(n)); the 2 × 2 block is Pmm both times.
    # The old columns are read after the row write (where they are needed, valid is False and
    # the rows were written back unchanged): reading the input P there would force a copy of P.
    old_rows = jax.lax.dynamic_slice_in_dim(P, i0, 2, axis=0)
    P = jax.lax.dynamic_update_slice(P, jnp.where(valid, rows, old_rows), (i0, zero))
    old_cols = jax.lax.dynamic_slice_in_dim(P, i0, 2, axis=1)
    P = jax.lax.dynamic_update_slice(P, jnp.where(valid, rows.T, old_cols), (zero, i0))
    new_m = jnp.where(valid, m, _landmark(mean, slot))
    mean = jax.lax.dynamic_update_slice(mean, new_m, (i0,))
    seen = state.seen.at[slot].set(state.seen[slot] | valid)
    sid = jnp.asarray(source_id).astype(jnp.int32)
    source = state.source_id.at[slot].set(jnp.where(valid, sid, state.source_id[slot]))
    return eqx.tree_at(
        lambda s: (s.mean, s.cov, s.seen, s.source_id), state, (mean, P, seen, source)
    )


def _mahalanobis_all(state: EkfSlamState, z: Array, R: Array):
    """Squared Mahalanobis distance of ``z`` to every slot's predicted measurement, ``(L,)``
    (unseen slots get ``inf``), and the innovations ``(L, 2)`` and Jacobians ``H_x (L, 2, 3)``,
    ``H_m (L, 2, 2)``. ``O(L)``; no gradient (association is a discrete decision)."""
    mean = jax.lax.stop_gradient(state.mean)
    P = jax.lax.stop_gradient(state.cov)
    L = state.seen.shape[0]
    slots = jnp.arange(L, dtype=jnp.int32)
    zhat, Hx, Hm = jax.vmap(lambda j: _predicted_measurement(mean, j))(slots)
    nu = jax.vmap(models.range_bearing_residual, in_axes=(None, 0))(z, zhat)
    Pxx = P[:3, :3]
    Pxm = P[:3, 3:].reshape(3, L, 2).transpose(1, 0, 2)  # (L, 3, 2)
    Pmm = jax.vmap(lambda j: jax.lax.dynamic_slice(P, (3 + 2 * j, 3 + 2 * j), (2, 2)))(slots)

    def one(hx, hm, pxm, pmm, v):
        cross = hx @ pxm @ hm.T
        S = hx @ Pxx @ hx.T + cross + cross.T + hm @ pmm @ hm.T + R
        Sinv, det = _inv2(_symmetrize(S))
        return jnp.where(det > 0, v @ Sinv @ v, jnp.inf)

    d2 = jax.vmap(one)(Hx, Hm, Pxm, Pmm, nu)
    d2 = jnp.where(state.seen & jnp.isfinite(d2), d2, jnp.inf)
    return d2, nu, Hx, Hm


def _process(state, z, slot, do_update, do_init, source_id, R, fused=False):
    """Apply one measurement as an update of ``slot`` (``do_update``) or as the initialisation of
    ``slot`` (``do_init``; never both), else nothing. Both are applied with their masks, no
    ``lax.cond`` over the state: the masked-off initialisation costs O(n) and the masked-off
    update one pass over ``P``, while a ``cond`` returning ``P`` copied it out of its branch at
    every measurement (and under ``vmap`` with a batched predicate ran both branches and then
    selected between two copies of ``P``)."""
    s = add_landmark(state, z, slot, R, valid=do_init, source_id=source_id)
    return slam_update(s, z, slot, R, valid=do_update, fused=fused)


def _first_free(seen: Array) -> tuple[Array, Array]:
    free = ~seen
    return jnp.argmax(free).astype(jnp.int32), jnp.any(free)


def _known_measurement(state, xs, R, fused=False):
    z, idk, ok = xs
    L = state.seen.shape[0]
    in_cap = (idk >= 0) & (idk < L)
    slot = _clip_slot(idk, L)
    use = ok & in_cap
    seen = state.seen[slot]
    s, info = _process(state, z, slot, use & seen, use & ~seen, idk, R, fused)
    dropped = ok & ~in_cap
    s = eqx.tree_at(lambda t: t.num_dropped, s, s.num_dropped + dropped.astype(jnp.int32))
    event = jnp.where(
        ~ok, PADDED, jnp.where(dropped, DROPPED, jnp.where(seen, UPDATED, INITIALISED))
    )
    return s, (info, jnp.where(use, slot, -1), event)


def _decide(state, ok, assigned, j, d2min, new_thr, idk, z, R):
    """Shared tail of hidden-id association: update ``j`` when ``assigned``; else a new landmark
    in the first free slot when ``d2min > new_thr`` (dropped when none is free); else reject."""
    free_slot, has_free = _first_free(state.seen)
    update = ok & assigned
    new = ok & ~assigned & (d2min > new_thr)
    init = new & has_free
    dropped = new & ~has_free
    slot = jnp.where(update, j, free_slot)
    s, info = _process(state, z, slot, update, init, idk, R)
    s = eqx.tree_at(lambda t: t.num_dropped, s, s.num_dropped + dropped.astype(jnp.int32))
    event = jnp.where(
        ~ok,
        PADDED,
        jnp.where(
            update, UPDATED, jnp.where(init, INITIALISED, jnp.where(dropped, DROPPED, REJECTED))
        ),
    )
    return s, (info, jnp.where(update | init, slot, -1), event)


def _nn_measurement(state, xs, R, gate, new_thr):
    z, idk, ok = xs
    z_use = jnp.where(ok, z, jnp.array([1.0, 0.0], z.dtype))
    d2, _, _, _ = _mahalanobis_all(state, z_use, R)
    j = jnp.argmin(d2).astype(jnp.int32)  # d2 is inf on unseen slots: a masked argmin
    d2min = d2[j]
    return _decide(state, ok, d2min < gate, j, d2min, new_thr, idk, z, R)


def run_ekf_slam(
    motion_fn: MotionFn,
    initial: Gaussian | EkfSlamState,
    controls: Float[ArrayLike, "num_steps nu"],
    Q: Float[ArrayLike, "num_steps nw nw"] | Float[ArrayLike, "nw nw"],
    z: Float[ArrayLike, "num_steps max_obs 2"],
    ids: Int[ArrayLike, "num_steps max_obs"],
    valid: Bool[ArrayLike, "num_steps max_obs"],
    R: Float[ArrayLike, "2 2"],
    *,
    max_landmarks: int | None = None,
    association: str = "known",
    gate_prob: float = 0.99,
    new_prob: float = 0.999,
    max_jcbb_nodes: int = 20000,
    fused: bool = False,
) -> EkfSlamResult:
    """EKF-SLAM over a sequence: per step (``lax.scan`` over time) :func:`slam_predict`, then
    the step's measurements in slot order (an inner ``lax.scan``): each is an update
    (:func:`slam_update`), a landmark initialisation (:func:`add_landmark`), or skipped.

    Association:

    - ``"known"``: slot = ``ids[t, k]`` (known data association). Capacity policy (ignore with a
      count, never a NaN state): a valid measurement with ``ids >= max_landmarks`` is skipped,
      counted in ``final.num_dropped`` and marked ``DROPPED``. A negative id in a valid slot is
      an error.
    - ``"nn"``: nearest neighbour (:func:`jaxslam.filters.associate_nn` rules, sequentially on the
      current state): the slot of least squared Mahalanobis distance ``d²`` (a masked argmin over
      initialised slots) is updated when ``d² < χ²₂(gate_prob)``; when ``d² > χ²₂(new_prob)``
      (every slot far, or none initialised) a new landmark takes the first free slot (no free
      slot: ``DROPPED`` and counted); in between the measurement is ambiguous and ``REJECTED``.
    - ``"jcbb"``: joint compatibility branch and bound over the step's measurements at the
      predicted state (:func:`jaxslam.filters.associate_jcbb`, a host recursion through
      ``jax.pure_callback``); pairings are then applied sequentially; unpaired measurements follow
      the same new-landmark / reject rule. ``ids`` are not read for association in ``"nn"`` and
      ``"jcbb"`` (only stored in ``final.source_id``).

    Args:
        motion_fn: ``f(x, u, w)``, e.g. ``models.odometry_motion`` with ``run.odometry`` and
            ``Q = run.odometry_cov``.
        initial: a pose belief (mean ``(3,)``; then ``max_landmarks`` is required) or an
            :class:`EkfSlamState`.
        controls: ``(T, nu)``. Q: ``(T, nw, nw)`` or ``(nw, nw)`` process noise.
        z: ``(T, max_obs, 2)`` **[range (m), bearing (rad)]**. ids: ``(T, max_obs)`` integer.
        valid: ``(T, max_obs)`` mask; padded slots are exact no-ops (``PADDED``).
        R: ``(2, 2)`` [range, bearing] noise covariance, validated (symmetric PD).
        max_landmarks: number of slots (static) when ``initial`` is a pose belief.
        association: ``"known"``, ``"nn"`` or ``"jcbb"`` (static).
        gate_prob, new_prob: χ²₂ probabilities of the association gate and of the new-landmark
            threshold (``new_prob >= gate_prob``).
        max_jcbb_nodes: bound on the JCBB search per step (static; see ``associate_jcbb``).
        fused: write the small per-measurement and prediction products elementwise, with no
            ``dot`` in the loop (static). For one run of a small map: a loop without a ``dot``
            qualifies for XLA:CPU's whole-loop compilation (:func:`jaxslam.compile_loops_whole`,
            which must be called before JAX first compiles), which removes the per-kernel
            dispatch that dominates a 43-state run (2.5x more steps per second on
            ``bench/ekf_slam.py``'s single run). Leave it ``False`` under ``vmap`` over runs and
            for large maps: there the dot-free products cost more than they save (measured
            0.5x on a vmapped batch and 0.6x with 400 landmarks). Same arithmetic up to
            rounding.

    Returns:
        :class:`EkfSlamResult`; ``total_log_likelihood`` sums ``log N(ν; 0, S)`` of the applied
        updates (initialisations and skipped measurements add nothing).

    Errors (``ValueError`` on concrete input, ``equinox`` run-time error under ``jit``): bad
    ``R``; non-finite or negative-range ``z`` in a valid slot; a negative id in a valid slot in
    ``"known"`` mode; non-finite ``Q``; bad shapes or options.

    Differentiable (``jax.grad`` of ``total_log_likelihood``) in ``initial``, ``controls``,
    ``Q``, ``z`` and ``R`` for fixed association decisions (the decisions pass no gradient).

    Cost per measurement: one O(n²) pass over ``P`` for the (masked) update
    (:func:`slam_update`) and O(n) in-place row/column writes for the (masked) initialisation
    (:func:`add_landmark`; its Jacobians and rows behind a ``lax.cond`` with small outputs), no
    ``lax.cond`` over ``P``; O(n) for the prediction (:func:`slam_predict`).

    Static arguments: ``motion_fn``, ``max_landmarks``, ``association``, ``max_jcbb_nodes``,
    ``fused``; shapes. Batch over Monte Carlo runs: ``jax.vmap(lambda r: run_ekf_slam(f, b0,
    r.odometry, r.odometry_cov, r.z, r.ids, r.valid, r.R, max_landmarks=16))(runs)``.
    """
    from ._association import _jcbb_callback

    if association not in _ASSOCIATIONS:
        raise ValueError(f"association must be one of {_ASSOCIATIONS}, got {association!r}")
    if not 0.0 < gate_prob <= new_prob < 1.0:
        raise ValueError(
            f"need 0 < gate_prob <= new_prob < 1, got gate_prob={gate_prob}, new_prob={new_prob}"
        )
    if isinstance(initial, EkfSlamState):
        state0 = initial
        if max_landmarks is not None and max_landmarks != initial.seen.shape[0]:
            raise ValueError(
                f"max_landmarks={max_landmarks} disagrees with the state's "
                f"{initial.seen.shape[0]} slots"
            )
    else:
        if max_landmarks is None:
            raise ValueError("max_landmarks is required when initial is a pose belief")
        state0 = init_slam_state(initial, max_landmarks)
    dtype = state0.mean.dtype
    controls = jnp.asarray(controls)
    z, ids, valid = jnp.asarray(z), jnp.asarray(ids), jnp.asarray(valid)
    if controls.ndim != 2:
        raise ValueError(f"controls must be (num_steps, nu), got {controls.shape}")
    T = controls.shape[0]
    if z.ndim != 3 or z.shape[0] != T or z.shape[2] != 2:
        raise ValueError(f"z must be ({T}, max_obs, 2) [range, bearing], got {z.shape}")
    Kobs = z.shape[1]
    if ids.shape != (T, Kobs) or not jnp.issubdtype(ids.dtype, jnp.integer):
        raise ValueError(f"ids must be an integer ({T}, {Kobs}) array, got {ids.shape} {ids.dtype}")
    if valid.shape != (T, Kobs) or valid.dtype != jnp.bool_:
        raise ValueError(
            f"valid must be a boolean ({T}, {Kobs}) mask, got {valid.shape} {valid.dtype}"
        )
    Q = _per_step_Q(jnp.asarray(Q), T, "run_ekf_slam")
    R = models.validate_cov(R, "R").astype(dtype)
    z = z.astype(dtype)
    ids = ids.astype(jnp.int32)
    bad_z = jnp.any(valid & ~(jnp.all(jnp.isfinite(z), axis=-1) & (z[..., 0] >= 0)))
    z = _fail_if(z, bad_z, "run_ekf_slam: z of a valid slot must be finite with range >= 0")
    Q = _fail_if(Q, ~jnp.all(jnp.isfinite(Q)), "run_ekf_slam: Q contains NaN or inf")
    if association == "known":
        ids = _fail_if(
            ids, jnp.any(valid & (ids < 0)), "run_ekf_slam: a valid slot has a negative id"
        )
    gate = metrics.chi2_ppf(jnp.asarray(gate_prob, dtype), jnp.asarray(2.0, dtype))
    new_thr = metrics.chi2_ppf(jnp.asarray(new_prob, dtype), jnp.asarray(2.0, dtype))
    if association == "jcbb":  # joint gates χ²_{2k}(gate_prob), k = 1..Kobs: once, not per step
        dims = 2.0 * jnp.arange(1, Kobs + 1, dtype=dtype)
        thresholds = metrics.chi2_ppf(jnp.full((Kobs,), gate_prob, dtype), dims)

    if association == "known":
        meas = lambda s, xs: _known_measurement(s, xs, R, fused)
    elif association == "nn":
        meas = lambda s, xs: _nn_measurement(s, xs, R, gate, new_thr)

    def step(s, xs):
        u, q, zt, it, vt = xs
        s = slam_predict(motion_fn, s, u, q, fused=fused)
        if association == "jcbb":
            z_use = jnp.where(vt[:, None], zt, jnp.array([1.0, 0.0], dtype))
            d2, nu, Hx, Hm = jax.vmap(lambda zk: _mahalanobis_all(s, zk, R))(z_use)
            assign = _jcbb_callback(
                d2,
                nu,
                Hx,
                Hm,
                jax.lax.stop_gradient(s.cov),
                R,
                vt,
                gate,
                thresholds,
                max_jcbb_nodes,
            )
            d2min = jnp.min(d2, axis=1)

            def meas_j(sk, xk):
                zk, ik, ok, ak, dk = xk
                return _decide(sk, ok, ak >= 0, jnp.maximum(ak, 0), dk, new_thr, ik, zk, R)

            s, (info, slot, event) = jax.lax.scan(meas_j, s, (zt, it, vt, assign, d2min))
        else:
            s, (info, slot, event) = jax.lax.scan(meas, s, (zt, it, vt))
        count = jnp.sum(info.valid.astype(jnp.int32))
        out = (s.mean[:3], s.cov[:3, :3], jnp.sum(info.log_likelihood), jnp.sum(info.nis))
        return s, (*out, count, slot, event)

    final, (pm, pc, ll, nis, count, slot, event) = jax.lax.scan(
        step, state0, (controls, Q, z, ids, valid)
    )
    pose = Gaussian(
        mean=jnp.concatenate([state0.mean[None, :3], pm]),
        cov=jnp.concatenate([state0.cov[None, :3, :3], pc]),
    )
    return EkfSlamResult(
        final=final,
        pose=pose,
        log_likelihood=ll,
        nis=nis,
        num_updates=count,
        slot=slot,
        event=event.astype(jnp.int32),
    )
