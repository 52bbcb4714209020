"""Trajectory and map error metrics: RMSE, ATE, RPE, Kümmerle et al.'s relation error, landmarks."""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from .. import geometry
from ._alignment import Alignment, align as _align, apply_to_points, apply_to_poses
from ._checks import as_float as _as_float, check_rows, check_valid, paired_rows

_POSES = "(num_poses, 3) as (x, y, theta)"


def _check_poses(x: Array, name: str) -> None:
    check_rows(x, name, 3, _POSES)


def _safe_sqrt(x: Array) -> Array:
    # sqrt with a zero (sub)gradient at 0 instead of inf * 0 = NaN (double-where).
    pos = x > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, jnp.ones_like(x))), jnp.zeros_like(x))


def _masked_mean(x: Array, w: Array) -> tuple[Array, Array]:
    count = jnp.sum(w)
    return jnp.sum(jnp.where(w > 0, x, jnp.zeros_like(x))) / jnp.maximum(
        count, jnp.ones_like(count)
    ), count


@jax.jit
def rmse(
    errors: Float[ArrayLike, " n *d"], valid: Bool[ArrayLike, " n"] | None = None
) -> Float[Array, ""]:
    """Root mean square of error vectors over the valid rows: ``√(Σ_k valid_k ‖e_k‖² / N_valid)``.

    ``errors`` has one error (shape ``()``) or one error vector (shape ``(d,)``) per row;
    ``N_valid`` counts rows, not components. With no valid row the result is 0. Invalid rows may
    hold NaN. The gradient at zero error is 0 (double-``where``), never NaN.

    Static arguments: shapes only. Batch with ``jax.vmap(rmse)(errors, valids)``.
    """
    e = _as_float(errors)
    if e.ndim < 1:
        raise ValueError(f"errors must have at least one (row) axis, got shape {e.shape}")
    v = check_valid(valid, e.shape[0])
    e = e.reshape(e.shape[0], -1)
    sq = jnp.sum(jnp.where(v[:, None], e, jnp.zeros((), e.dtype)) ** 2, axis=1)
    mean, _ = _masked_mean(sq, v.astype(e.dtype))
    return _safe_sqrt(mean)


class AteResult(eqx.Module):
    """Absolute trajectory error (:func:`ate`).

    Fields: ``translation_rmse`` (m), ``rotation_rmse`` (rad, wrapped heading differences),
    ``alignment`` (the :class:`Alignment` applied to the estimate; identity when unaligned) and
    ``count`` (valid poses used).
    """

    translation_rmse: Float[Array, ""]
    rotation_rmse: Float[Array, ""]
    alignment: Alignment
    count: Float[Array, ""]


def _identity_alignment(dtype, count) -> Alignment:
    return Alignment(pose=jnp.zeros((3,), dtype), scale=jnp.ones((), dtype), count=count)


@functools.partial(jax.jit, static_argnames=("align", "with_scale"))
def ate(
    estimate: Float[ArrayLike, "num_poses 3"],
    reference: Float[ArrayLike, "num_poses 3"],
    valid: Bool[ArrayLike, " num_poses"] | None = None,
    *,
    align: bool = True,
    with_scale: bool = False,
) -> AteResult:
    """Absolute trajectory error after (optionally) aligning the estimate onto the reference.

    ``S = align(estimate_xy, reference_xy)`` (:func:`align`, SE(2) unless ``with_scale``), then

        ATE_trans = √(1/N Σ ‖S(p̂_k) − p_k‖²),   ATE_rot = √(1/N Σ wrap(θ̂_k + θ_S − θ_k)²)

    over the valid poses. With ``align=False``, ``S`` is the identity (estimate and reference must
    then be in the same frame). The rotation is fitted to positions only, as in Umeyama/TUM.

    Args:
        estimate, reference: row-matched poses ``(x, y, θ)`` in metres/radians.
        valid: which poses are scored (and used by the fit); default all.
        align: fit the alignment (static). with_scale: fit a Sim(2) scale too (static).

    Static arguments: ``align``, ``with_scale`` and the shapes.
    Batch with ``jax.vmap(ate)(estimates, references, valids)``.
    """
    est, ref, dtype = paired_rows(estimate, reference, ("estimate", "reference"), 3, _POSES)
    v = check_valid(valid, est.shape[0])
    if align:
        S = _align(est[:, :2], ref[:, :2], v, with_scale=with_scale)
    else:
        S = _identity_alignment(dtype, jnp.sum(v.astype(dtype)))
    moved = apply_to_poses(S, jnp.where(v[:, None], est, jnp.zeros((), dtype)))
    ref = jnp.where(v[:, None], ref, jnp.zeros((), dtype))
    dxy = moved[:, :2] - ref[:, :2]
    dth = geometry.wrap_angle(moved[:, 2] - ref[:, 2])
    return AteResult(
        translation_rmse=rmse(dxy, v),
        rotation_rmse=rmse(dth, v),
        alignment=S,
        count=jnp.sum(v.astype(dtype)),
    )


def _pair_errors(P_i, P_j, Q_i, Q_j) -> tuple[Array, Array]:
    """Squared translation and wrapped angle of ``E = (Q_i⁻¹ Q_j)⁻¹ (P_i⁻¹ P_j)``."""
    d_est = jax.vmap(geometry.between)(P_i, P_j)
    d_ref = jax.vmap(geometry.between)(Q_i, Q_j)
    E = jax.vmap(geometry.between)(d_ref, d_est)
    return jnp.sum(E[:, :2] ** 2, axis=1), E[:, 2]


class RpeResult(eqx.Module):
    """Relative pose error over a fixed step (:func:`rpe`).

    Fields: ``translation_rmse``, ``translation_mean`` (m), ``rotation_rmse``, ``rotation_mean``
    (rad, of ``|θ_E|``), and ``count`` (pairs used).
    """

    translation_rmse: Float[Array, ""]
    translation_mean: Float[Array, ""]
    rotation_rmse: Float[Array, ""]
    rotation_mean: Float[Array, ""]
    count: Float[Array, ""]


@functools.partial(jax.jit, static_argnames="delta")
def rpe(
    estimate: Float[ArrayLike, "num_poses 3"],
    reference: Float[ArrayLike, "num_poses 3"],
    delta: int = 1,
    valid: Bool[ArrayLike, " num_poses"] | None = None,
) -> RpeResult:
    """Relative pose error over a fixed index step ``Δ`` (Sturm et al. 2012, in SE(2)).

    For each ``k`` with ``k + Δ < num_poses`` and both poses valid,

        E_k = (Q_k⁻¹ Q_{k+Δ})⁻¹ (P_k⁻¹ P_{k+Δ})
            = between(between(Q_k, Q_{k+Δ}), between(P_k, P_{k+Δ}))

    with ``P`` the estimate and ``Q`` the reference; ``trans(E_k) = ‖t_E‖`` (equal to the norm of
    the difference of the two relative translations) and ``rot(E_k) = |wrap(θ_E)|``. No alignment
    is needed: RPE is invariant to a rigid motion of either trajectory.

    Args:
        estimate, reference: row-matched poses ``(x, y, θ)``.
        delta: the index step ``Δ ≥ 1`` (static: it sets the number of pairs).
        valid: which poses exist (default all); a pair counts when both ends are valid.

    Static arguments: ``delta`` and the shapes. Batch with
    ``jax.vmap(lambda p, q: rpe(p, q, 5))(estimates, references)``.
    """
    est, ref, dtype = paired_rows(estimate, reference, ("estimate", "reference"), 3, _POSES)
    n = est.shape[0]
    if not isinstance(delta, (int, np.integer)) or isinstance(delta, bool):
        raise TypeError(f"delta must be a Python int (static), got {type(delta).__name__}")
    if not 1 <= delta < n:
        raise ValueError(f"delta must satisfy 1 <= delta < num_poses = {n}, got {delta}")
    v = check_valid(valid, n)
    pv = v[:-delta] & v[delta:]
    zero = jnp.zeros((), dtype)
    est = jnp.where(v[:, None], est, zero)
    ref = jnp.where(v[:, None], ref, zero)
    t2, th = _pair_errors(est[:-delta], est[delta:], ref[:-delta], ref[delta:])
    w = pv.astype(dtype)
    t_abs = _safe_sqrt(t2)
    return RpeResult(
        translation_rmse=_safe_sqrt(_masked_mean(t2, w)[0]),
        translation_mean=_masked_mean(t_abs, w)[0],
        rotation_rmse=_safe_sqrt(_masked_mean(th * th, w)[0]),
        rotation_mean=_masked_mean(jnp.abs(th), w)[0],
        count=jnp.sum(w),
    )


class RelationError(eqx.Module):
    """Kümmerle et al. (2009) relation-based error statistics (:func:`relation_error`).

    Each ``*_mean``/``*_std`` pair is the mean and standard deviation over the valid relations of
    ``trans = ‖t_ε‖`` (m), ``trans² `` (m²), ``rot = |θ_ε|`` (rad) and ``rot²`` (rad²). The paper's
    tables print degrees: multiply ``rotation_*`` by ``180/π`` (``rotation_sq_*`` by its square).
    ``count`` is the number of relations used. ``per_relation`` holds ``(trans, rot)`` for each
    relation (zeros for invalid ones).
    """

    translation_mean: Float[Array, ""]
    translation_std: Float[Array, ""]
    translation_sq_mean: Float[Array, ""]
    translation_sq_std: Float[Array, ""]
    rotation_mean: Float[Array, ""]
    rotation_std: Float[Array, ""]
    rotation_sq_mean: Float[Array, ""]
    rotation_sq_std: Float[Array, ""]
    count: Float[Array, ""]
    per_relation: Float[Array, "num_relations 2"]


def _mean_std(x: Array, w: Array, ddof: int) -> tuple[Array, Array]:
    mean, count = _masked_mean(x, w)
    dev2 = jnp.where(w > 0, (x - mean) ** 2, jnp.zeros_like(x))
    denom = jnp.maximum(count - ddof, jnp.ones_like(count))
    return mean, _safe_sqrt(jnp.sum(dev2) / denom)


@functools.partial(jax.jit, static_argnames="ddof")
def relation_error(
    poses: Float[ArrayLike, "num_poses 3"],
    i: Int[ArrayLike, " num_relations"],
    j: Int[ArrayLike, " num_relations"],
    relative: Float[ArrayLike, "num_relations 3"],
    valid: Bool[ArrayLike, " num_relations"] | None = None,
    *,
    ddof: int = 1,
) -> RelationError:
    """Relation-based error of Kümmerle et al., "On measuring the accuracy of SLAM algorithms",
    Autonomous Robots 27(4), 2009.

    For each relation ``(i, j, δ*_ij)`` (the reference relative pose of pose ``j`` in the frame of
    pose ``i``) and the estimate's ``δ_ij = x_j ⊖ x_i = between(x_i, x_j)``:

        ε_ij = δ_ij ⊖ δ*_ij = between(δ*_ij, δ_ij),   trans(ε) = ‖t_ε‖ = ‖t_ij − t*_ij‖,
        rot(ε) = |wrap(θ_ij − θ*_ij)|

    i.e. the absolute values of the difference of the two relative poses, as the paper does; its
    ``ε(δ) = 1/N Σ trans(ε)² + rot(ε)²`` is ``translation_sq_mean + rotation_sq_mean``. The paper
    and its tools report translational and rotational parts separately, as absolute and as
    squared errors, each with mean and standard deviation; so does this. (Cartographer's
    ``compute_relations_metrics`` uses ``δ δ*⁻¹`` instead, whose translation is
    ``t_ij − R(θ_ij − θ*_ij) t*_ij``; that variant's TODO notes it is not symmetric.)

    No alignment is used: the metric is invariant to the global frame. For relations given by
    timestamps, map them to pose indices with :func:`match_timestamps` first, e.g. with
    ``rel = jaxslam.io.read_relations(path)``: ``i = match_timestamps(times, rel.t1)``,
    ``j = match_timestamps(times, rel.t2)``, ``relation_error(poses, i, j, rel.pose)``.

    Args:
        poses: the estimated trajectory ``(x, y, θ)``.
        i, j: pose indices of each relation (integers in ``[0, num_poses)``; a runtime error is
            raised, also under ``jit``, when a valid relation's index is out of range).
        relative: the reference relative poses ``δ*_ij = (x, y, θ)`` (metres, radians).
        valid: which relations are used (padding); default all.
        ddof: delta degrees of freedom of the standard deviations (static; 1 gives the sample
            standard deviation as in Cartographer's implementation, 0 the population one). With
            ``count ≤ ddof`` the divisor is clamped to 1.

    Static arguments: ``ddof`` and the shapes. Batch with
    ``jax.vmap(relation_error, in_axes=(0, None, None, None))(trajectories, i, j, relative)``.
    """
    x = _as_float(poses)
    _check_poses(x, "poses")
    z = _as_float(relative)
    i = jnp.asarray(i)
    j = jnp.asarray(j)
    m = i.shape[0] if i.ndim == 1 else -1
    if i.ndim != 1 or not jnp.issubdtype(i.dtype, jnp.integer):
        raise ValueError(
            f"i must be a 1-D integer array of pose indices, got shape {i.shape} dtype {i.dtype}"
        )
    if j.shape != i.shape or not jnp.issubdtype(j.dtype, jnp.integer):
        raise ValueError(
            f"j must be an integer array of shape {i.shape} like i, got {j.shape} dtype {j.dtype}"
        )
    if z.shape != (m, 3):
        raise ValueError(f"relative must have shape ({m}, 3) as (x, y, theta), got {z.shape}")
    dtype = jnp.promote_types(x.dtype, z.dtype)
    x, z = x.astype(dtype), z.astype(dtype)
    v = check_valid(valid, m)
    n = x.shape[0]
    bad = v & ((i < 0) | (i >= n) | (j < 0) | (j >= n))
    i = eqx.error_if(
        i,
        jnp.any(bad),
        f"relation_error: a valid relation has a pose index i or j outside [0, {n})",
    )
    zero = jnp.zeros((), dtype)
    z = jnp.where(v[:, None], z, zero)
    ic = jnp.where(v, i, 0)
    jc = jnp.where(v, j, 0)
    d_est = jax.vmap(geometry.between)(x[ic], x[jc])
    eps = jax.vmap(geometry.between)(z, d_est)
    w = v.astype(dtype)
    t2 = jnp.where(v, jnp.sum(eps[:, :2] ** 2, axis=1), zero)
    t = _safe_sqrt(t2)
    r = jnp.where(v, jnp.abs(eps[:, 2]), zero)
    r2 = r * r
    tm, ts = _mean_std(t, w, ddof)
    t2m, t2s = _mean_std(t2, w, ddof)
    rm, rs = _mean_std(r, w, ddof)
    r2m, r2s = _mean_std(r2, w, ddof)
    return RelationError(
        translation_mean=tm,
        translation_std=ts,
        translation_sq_mean=t2m,
        translation_sq_std=t2s,
        rotation_mean=rm,
        rotation_std=rs,
        rotation_sq_mean=r2m,
        rotation_sq_std=r2s,
        count=jnp.sum(w),
        per_relation=jnp.stack([t, r], axis=1),
    )


def match_timestamps(
    times: Float[ArrayLike, " num_poses"],
    query: Float[ArrayLike, " num_queries"],
    *,
    tolerance: float = 1e-3,
) -> np.ndarray:
    """Index of the pose whose timestamp is nearest each query time (NumPy, not traced).

    Use it to turn the timestamp pairs of a Kümmerle ``*.relations`` file into the ``i, j`` of
    :func:`relation_error`: ``i = match_timestamps(t, t1); j = match_timestamps(t, t2)``.

    Args:
        times: the trajectory's timestamps in seconds, non-decreasing.
        query: the times to look up, seconds.
        tolerance: the largest accepted ``|times[k] − query|`` in seconds.

    Returns:
        An ``int64`` NumPy array of indices, shape ``(num_queries,)``.

    Raises:
        ValueError: naming the argument, when ``times`` is not a non-decreasing 1-D array or a query
            has no timestamp within ``tolerance`` (its position and the gap are given).
    """
    t = np.asarray(times, dtype=np.float64)
    q = np.asarray(query, dtype=np.float64)
    if t.ndim != 1 or t.size == 0:
        raise ValueError(f"times must be a non-empty 1-D array, got shape {t.shape}")
    if q.ndim != 1:
        raise ValueError(f"query must be a 1-D array, got shape {q.shape}")
    if not np.all(np.isfinite(t)) or np.any(np.diff(t) < 0):
        raise ValueError("times must be finite and non-decreasing")
    if not np.all(np.isfinite(q)):
        raise ValueError("query must be finite")
    right = np.clip(np.searchsorted(t, q), 0, t.size - 1)
    left = np.clip(right - 1, 0, t.size - 1)
    pick_left = np.abs(t[left] - q) <= np.abs(t[right] - q)
    idx = np.where(pick_left, left, right)
    gap = np.abs(t[idx] - q)
    if np.any(gap > tolerance):
        k = int(np.argmax(gap > tolerance))
        raise ValueError(
            f"query[{k}] = {q[k]!r} has no timestamp in times within tolerance={tolerance} s "
            f"(nearest differs by {gap[k]:.6g} s)"
        )
    return idx.astype(np.int64)


class LandmarkResult(eqx.Module):
    """Map error (:func:`landmark_rmse`): ``rmse`` (m), the ``alignment`` applied to the estimate,
    and ``count`` (valid landmarks)."""

    rmse: Float[Array, ""]
    alignment: Alignment
    count: Float[Array, ""]


@functools.partial(jax.jit, static_argnames=("align", "with_scale"))
def landmark_rmse(
    estimate: Float[ArrayLike, "num_landmarks 2"],
    truth: Float[ArrayLike, "num_landmarks 2"],
    valid: Bool[ArrayLike, " num_landmarks"] | None = None,
    *,
    align: bool = True,
    with_scale: bool = False,
) -> LandmarkResult:
    """Landmark position RMSE after aligning the estimated map onto the true one.

    ``S = align(estimate, truth, valid)`` (the same SE(2)/Sim(2) fit as :func:`align`), then
    ``√(1/N Σ_valid ‖S(m̂_k) − m_k‖²)``. Rows are matched by slot (row ``k`` of both is the same
    landmark); ``valid`` marks slots that were initialised and have a truth (padding may be NaN).

    Static arguments: ``align``, ``with_scale`` and the shapes.
    Batch with ``jax.vmap(landmark_rmse)(estimates, truths, valids)``.
    """
    est, tru, dtype = paired_rows(estimate, truth, ("estimate", "truth"), 2, "(num_landmarks, 2)")
    v = check_valid(valid, est.shape[0])
    if align:
        S = _align(est, tru, v, with_scale=with_scale)
    else:
        S = _identity_alignment(dtype, jnp.sum(v.astype(dtype)))
    moved = apply_to_points(S, jnp.where(v[:, None], est, jnp.zeros((), dtype)))
    return LandmarkResult(rmse=rmse(moved - tru, v), alignment=S, count=jnp.sum(v.astype(dtype)))
