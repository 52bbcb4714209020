"""RANSAC rigid-body (SE(2)) alignment of two 2D point sets with unknown correspondence."""

import functools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from .. import geometry, metrics
from .._types import PRNGKey


class RansacResult(eqx.Module):
    """The outcome of :func:`ransac_align` (arrays only; a plain ``jax.jit`` can return it).

    Fields:
        pose: ``(t_x, t_y, θ)``, the SE(2) transform with ``target ≈ R(θ) source + t`` (metres,
            radians in [-π, π)), refitted on the inliers of the best trial.
        inliers: which source points have a target point within ``threshold`` under ``pose``.
        num_inliers: their number (an int).
        rmse: RMS nearest-neighbour distance of the inliers under ``pose`` (metres; 0 if none).
        trial_pose: the 2-point hypothesis of the best trial, before the refit.
        trial_inliers: the inlier count of that hypothesis.
        matches: for each source point the index of its nearest valid target point under ``pose``.
    """

    pose: Float[Array, "3"]
    inliers: Bool[Array, " num_source"]
    num_inliers: Int[Array, ""]
    rmse: Float[Array, ""]
    trial_pose: Float[Array, "3"]
    trial_inliers: Int[Array, ""]
    matches: Int[Array, " num_source"]


def ransac_trials(success_prob: float, inlier_ratio: float, sample_size: int = 2) -> int:
    """Number of RANSAC trials ``k`` that draw at least one all-inlier sample with probability p.

    ``k = ⌈log(1 − p) / log(1 − w^s)⌉`` (Fischler & Bolles 1981; Hartley & Zisserman, table 4.3:
    ``s = 2`` and 50 % outliers give 17 trials for p = 0.99), assuming the ``s`` elements of a
    sample are inliers independently with probability ``w``. With ``w = 1`` one trial is enough.

    Args:
        success_prob: ``p`` in (0, 1).
        inlier_ratio: ``w`` in (0, 1], the fraction of inlier candidates (correct pairs).
        sample_size: ``s >= 1``, elements per minimal sample (2 pairs for SE(2)).

    Host Python (not traced).
    """
    p, w, s = float(success_prob), float(inlier_ratio), int(sample_size)
    if not 0.0 < p < 1.0:
        raise ValueError(f"success_prob must be in (0, 1), got {success_prob!r}")
    if not 0.0 < w <= 1.0:
        raise ValueError(f"inlier_ratio must be in (0, 1], got {inlier_ratio!r}")
    if s < 1 or s != sample_size:
        raise ValueError(f"sample_size must be a positive integer, got {sample_size!r}")
    good = w**s
    if good >= 1.0:
        return 1
    if good <= 0.0:
        raise ValueError(f"inlier_ratio ** sample_size underflows to 0 (w={w}, s={s})")
    return max(1, math.ceil(math.log1p(-p) / math.log1p(-good)))


def ransac_success_prob(num_trials: int, inlier_ratio: float, sample_size: int = 2) -> float:
    """Probability that ``k`` trials draw at least one all-inlier sample: ``1 − (1 − w^s)^k``.

    The inverse of :func:`ransac_trials` (host Python).
    """
    k, w, s = int(num_trials), float(inlier_ratio), int(sample_size)
    if k < 1:
        raise ValueError(f"num_trials must be >= 1, got {num_trials!r}")
    if not 0.0 <= w <= 1.0:
        raise ValueError(f"inlier_ratio must be in [0, 1], got {inlier_ratio!r}")
    return 1.0 - (1.0 - w**s) ** k


def _float(x, name: str) -> Array:
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.result_type(float))
    return x


def _points(x, name: str) -> Array:
    x = _float(x, name)
    if x.ndim != 2 or x.shape[1] != 2 or x.shape[0] < 2:
        raise ValueError(
            f"{name} must have shape (num_points >= 2, 2) as rows (x, y), got {x.shape}"
        )
    return x


def _mask(m, n: int, name: str) -> Array:
    if m is None:
        return jnp.ones((n,), bool)
    m = jnp.asarray(m)
    if m.shape != (n,) or m.dtype != jnp.bool_:
        raise ValueError(f"{name} must be a boolean array of shape ({n},), got {m.dtype}{m.shape}")
    return m


def _nearest(source_moved, target, target_valid):
    """Squared distance to, and index of, the nearest valid target of each moved source point."""
    d = source_moved[:, None, :] - target[None, :, :]
    d2 = jnp.sum(d * d, axis=-1)
    d2 = jnp.where(target_valid[None, :], d2, jnp.full_like(d2, jnp.inf))
    return jnp.min(d2, axis=1), jnp.argmin(d2, axis=1)


def _move(pose, pts):
    return pts @ geometry.rotation_matrix(pose[2]).T + pose[None, :2]


def _pick_distinct(key, valid):
    """Two distinct indices drawn uniformly from the True entries of ``valid`` (>= 2 needed)."""
    k1, k2 = jr.split(key)
    n = valid.shape[0]
    zero = jnp.zeros((n,), jnp.float32)
    ninf = jnp.full((n,), -jnp.inf, jnp.float32)
    i0 = jr.categorical(k1, jnp.where(valid, zero, ninf))
    i1 = jr.categorical(k2, jnp.where(valid & (jnp.arange(n) != i0), zero, ninf))
    return i0, i1


@functools.partial(jax.jit, static_argnames=("num_trials", "num_refits", "batch_size"))
def ransac_align(
    source: Float[ArrayLike, "num_source 2"],
    target: Float[ArrayLike, "num_target 2"],
    *,
    key: PRNGKey,
    num_trials: int,
    threshold: float | Float[ArrayLike, ""],
    candidates: Int[ArrayLike, "num_candidates 2"] | None = None,
    candidate_valid: Bool[ArrayLike, " num_candidates"] | None = None,
    source_valid: Bool[ArrayLike, " num_source"] | None = None,
    target_valid: Bool[ArrayLike, " num_target"] | None = None,
    num_refits: int = 3,
    batch_size: int | None = None,
) -> RansacResult:
    """Find the SE(2) transform ``T`` with ``target ≈ T(source)`` by RANSAC (no correspondences).

    Each of ``num_trials`` trials draws a minimal sample of 2 pairs ``(s_a ↔ t_a, s_b ↔ t_b)``,
    computes the implied transform in closed form (:func:`jaxslam.metrics.align` on the 2 pairs:
    ``θ = atan2(d_s × d_t, d_s · d_t)`` with ``d = p_b − p_a``, ``t = t̄ − R(θ) s̄``) and scores it
    by its inliers: source points whose nearest valid target under ``T`` is closer than
    ``threshold`` (score = inlier count, ties broken by the smaller sum of squared inlier
    distances). The best trial is refitted ``num_refits`` times: nearest-neighbour matches of its
    inliers, then :func:`~jaxslam.metrics.align` on them, then the inliers recomputed.

    Samples. With ``candidates`` (putative matches ``[source_index, target_index]``, e.g. from
    descriptors or ids) a trial draws 2 distinct valid candidates; if a fraction ``w`` of them is
    correct, :func:`ransac_trials` gives the trials needed. Without, a trial draws 2 distinct
    valid source points and one valid target point ``t_a`` for ``s_a`` uniformly, and then ``t_b``
    uniformly among the targets whose distance to ``t_a`` matches ``‖s_b − s_a‖`` within
    ``2 · threshold`` (a rigid motion preserves distances; falls back to any target when none
    does). A trial is all-inlier with probability about ``w_s² / (M · c)`` for an inlier ratio
    ``w_s`` of the source, ``M`` targets and ``c`` distance-consistent targets on average.

    Trials are vectorised with ``jax.vmap`` (memory ``num_trials · num_source · num_target``;
    ``batch_size`` runs them through ``lax.map`` in batches of that many instead). A sample with
    coincident source points gives the identity rotation (see :func:`~jaxslam.metrics.align`).
    The result is a hard selection: no useful gradient flows to the inputs.

    Args:
        source: points to be moved, metres.
        target: reference points, metres.
        key: PRNG key (keyword only).
        num_trials: number of trials (static).
        threshold: inlier distance in metres (> 0), e.g. 3 σ of the point noise.
        candidates: optional putative correspondences, rows ``[i_source, i_target]`` (int).
        candidate_valid: which candidate rows take part (default all; needs >= 2).
        source_valid, target_valid: which points take part (default all; needs >= 2 sources).
        num_refits: refit iterations on the inliers (static, >= 0).
        batch_size: trials per vectorised batch (static), default all at once.

    Returns:
        A :class:`RansacResult`.

    Static arguments: ``num_trials``, ``num_refits``, ``batch_size`` and the shapes. Batch
    problems with ``jax.vmap(lambda s, t, k: ransac_align(s, t, key=k, num_trials=200,
    threshold=0.05))(sources, targets, keys)``.
    """
    source = _points(source, "source")
    target = _points(target, "target")
    dtype = jnp.promote_types(source.dtype, target.dtype)
    source, target = source.astype(dtype), target.astype(dtype)
    n_s, n_t = source.shape[0], target.shape[0]
    if not (isinstance(num_trials, int) and num_trials >= 1):
        raise ValueError(f"num_trials must be a positive int, got {num_trials!r}")
    if not (isinstance(num_refits, int) and num_refits >= 0):
        raise ValueError(f"num_refits must be a non-negative int, got {num_refits!r}")
    threshold = _float(threshold, "threshold").astype(dtype)
    if threshold.shape != ():
        raise ValueError(
            f"threshold must be a scalar distance in metres, got shape {threshold.shape}"
        )
    threshold = eqx.error_if(threshold, ~(threshold > 0), "threshold must be > 0 metres")
    src_ok = _mask(source_valid, n_s, "source_valid")
    tgt_ok = _mask(target_valid, n_t, "target_valid")
    tau2 = threshold * threshold
    src_ok = eqx.error_if(
        src_ok, jnp.sum(src_ok.astype(jnp.int32)) < 2, "source_valid must keep >= 2 points"
    )
    tgt_ok = eqx.error_if(
        tgt_ok, jnp.sum(tgt_ok.astype(jnp.int32)) < 2, "target_valid must keep >= 2 points"
    )

    if candidates is not None:
        cand = jnp.asarray(candidates)
        if cand.ndim != 2 or cand.shape[1] != 2 or cand.shape[0] < 2:
            raise ValueError(
                "candidates must have shape (num_candidates >= 2, 2) as rows "
                f"[source_index, target_index], got {cand.shape}"
            )
        if not jnp.issubdtype(cand.dtype, jnp.integer):
            raise ValueError(f"candidates must be integer indices, got dtype {cand.dtype}")
        cand_ok = _mask(candidate_valid, cand.shape[0], "candidate_valid")
        in_range = (cand[:, 0] >= 0) & (cand[:, 0] < n_s) & (cand[:, 1] >= 0) & (cand[:, 1] < n_t)
        cand = eqx.error_if(
            cand, jnp.any(cand_ok & ~in_range), "candidates hold an index out of range"
        )
        cs = jnp.clip(cand[:, 0], 0, n_s - 1)
        ct = jnp.clip(cand[:, 1], 0, n_t - 1)
        cand_ok = cand_ok & src_ok[cs] & tgt_ok[ct]
        cand_ok = eqx.error_if(
            cand_ok,
            jnp.sum(cand_ok.astype(jnp.int32)) < 2,
            "candidates must hold >= 2 valid rows (with valid source and target points)",
        )

        def sample(k):
            a, b = _pick_distinct(k, cand_ok)
            return cs[a], cs[b], ct[a], ct[b]
    elif candidate_valid is not None:
        raise ValueError("candidate_valid needs candidates")
    else:
        td = target[:, None, :] - target[None, :, :]
        tdist = jnp.sqrt(jnp.sum(td * td, axis=-1) + jnp.eye(n_t, dtype=dtype))  # no sqrt(0)
        zero_t = jnp.zeros((n_t,), jnp.float32)
        ninf_t = jnp.full((n_t,), -jnp.inf, jnp.float32)

        def sample(k):
            k1, k2, k3 = jr.split(k, 3)
            i0, i1 = _pick_distinct(k1, src_ok)
            j0 = jr.categorical(k2, jnp.where(tgt_ok, zero_t, ninf_t))
            ds = source[i1] - source[i0]
            d_s = jnp.sqrt(jnp.sum(ds * ds))
            other = tgt_ok & (jnp.arange(n_t) != j0)
            consistent = other & (jnp.abs(tdist[j0] - d_s) <= 2.0 * threshold)
            pool = jnp.where(jnp.any(consistent), consistent, other)
            j1 = jr.categorical(k3, jnp.where(pool, zero_t, ninf_t))
            return i0, i1, j0, j1

    def score(pose):
        d2, nn = _nearest(_move(pose, source), target, tgt_ok)
        inl = src_ok & (d2 < tau2)
        sse = jnp.sum(jnp.where(inl, d2, jnp.zeros_like(d2)))
        return inl, sse, nn, d2

    def trial(k):
        i0, i1, j0, j1 = sample(k)
        fit = metrics.align(
            jnp.stack([source[i0], source[i1]]), jnp.stack([target[j0], target[j1]])
        )
        inl, sse, _, _ = score(fit.pose)
        return fit.pose, jnp.sum(inl.astype(jnp.int32)), sse

    keys = jr.split(key, num_trials)
    if batch_size is None:
        poses, counts, sses = jax.vmap(trial)(keys)
    else:
        poses, counts, sses = jax.lax.map(trial, keys, batch_size=int(batch_size))
    # Lexicographic best: most inliers, then the smallest squared error.
    best_count = jnp.max(counts)
    sses_tied = jnp.where(counts == best_count, sses, jnp.full_like(sses, jnp.inf))
    best = jnp.argmin(sses_tied)
    trial_pose = poses[best]

    def refit(pose, _):
        inl, _, nn, _ = score(pose)
        fit = metrics.align(source, target[nn], inl)
        ok = jnp.sum(inl.astype(jnp.int32)) >= 2
        new = jnp.where(ok, fit.pose, pose)
        # Keep the refit only if it does not lose inliers (a refit on NN matches can drift).
        new_inl, _, _, _ = score(new)
        keep = jnp.sum(new_inl.astype(jnp.int32)) >= jnp.sum(inl.astype(jnp.int32))
        return jnp.where(keep, new, pose), None

    pose, _ = jax.lax.scan(refit, trial_pose, None, length=num_refits)
    inl, sse, nn, _ = score(pose)
    num = jnp.sum(inl.astype(jnp.int32))
    rmse = jnp.sqrt(sse / jnp.maximum(num, 1).astype(dtype))
    return RansacResult(
        pose=pose,
        inliers=inl,
        num_inliers=num,
        rmse=rmse,
        trial_pose=trial_pose,
        trial_inliers=best_count,
        matches=nn.astype(jnp.int32),
    )


def plot_alignment(result: RansacResult, source, target, *, ax=None):
    """Draw ``target`` and the source moved by ``result.pose``, inliers and outliers apart.

    Returns the axes (host matplotlib; not traced).
    """
    import matplotlib.pyplot as plt
    import numpy as np

    if ax is None:
        _, ax = plt.subplots()
    src = np.asarray(source, dtype=np.float64)
    tgt = np.asarray(target, dtype=np.float64)
    pose = np.asarray(result.pose, dtype=np.float64)
    c, s = math.cos(pose[2]), math.sin(pose[2])
    moved = src @ np.array([[c, -s], [s, c]]).T + pose[:2]
    inl = np.asarray(result.inliers, dtype=bool)
    if inl.shape != (src.shape[0],):
        raise ValueError(f"result.inliers has shape {inl.shape}, source has {src.shape[0]} points")
    ax.plot(*tgt.T, "o", mfc="none", color="0.5", label="target")
    ax.plot(*moved[inl].T, "x", color="tab:green", label="aligned source, inliers")
    ax.plot(*moved[~inl].T, "x", color="tab:red", label="aligned source, outliers")
    ax.set_aspect("equal")
    return ax
