"""Closed-form SE(2) / Sim(2) alignment of two point sets (Horn / Umeyama in 2D)."""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float

from .. import geometry
from ._checks import as_float as _as_float, check_rows, check_valid


class Alignment(eqx.Module):
    """A 2D similarity ``p ↦ s R(θ) p + t`` found by :func:`align`.

    Fields:
        pose: ``(t_x, t_y, θ)``, the rigid part as an SE(2) pose (metres, radians in [-π, π)).
        scale: ``s`` (1 unless :func:`align` was called with ``with_scale=True``).
        count: the number of valid point pairs the fit used (a float, so it can be averaged).
    """

    pose: Float[Array, "3"]
    scale: Float[Array, ""]
    count: Float[Array, ""]


@functools.partial(jax.jit, static_argnames="with_scale")
def align(
    source: Float[ArrayLike, "num_points 2"],
    target: Float[ArrayLike, "num_points 2"],
    valid: Bool[ArrayLike, " num_points"] | None = None,
    *,
    with_scale: bool = False,
) -> Alignment:
    """Least-squares alignment of ``source`` onto ``target`` (Horn 1987 / Umeyama 1991 in 2D).

    Minimises ``Σ_k w_k ‖target_k − (s R(θ) source_k + t)‖²`` over θ, t (and s when
    ``with_scale``), with ``w_k = valid_k``. In 2D the optimum has a closed form without an SVD:
    with centroids ``μ_s, μ_t`` and centred points ``x_k, y_k``,

        a = Σ w x_k·y_k,   b = Σ w x_k × y_k,   θ = atan2(b, a),
        s = √(a² + b²) / Σ w ‖x_k‖²  (else 1),    t = μ_t − s R(θ) μ_s.

    Robustness: the rotation is unique whenever the valid source points are not all coincident,
    so collinear point sets (a straight trajectory) and two points are fine. With one valid point
    (or all coincident), ``a = b = 0`` and the rotation is undetermined: the identity rotation is
    returned (``θ = 0``, ``s = 1``) and ``t`` matches the centroids. With no valid point the
    identity is returned and ``count = 0``. Invalid rows may hold any value, even NaN.

    Differentiable: gradients are finite everywhere (double-``where`` at ``a = b = 0``).

    Args:
        source: points to be moved (e.g. an estimate), metres.
        target: reference points (e.g. ground truth), metres, row-matched to ``source``.
        valid: which rows take part (default: all).
        with_scale: also fit a scale (Sim(2)); static.

    Returns:
        An :class:`Alignment` with ``target ≈ apply_to_points(alignment, source)``.

    Static arguments: ``with_scale`` and the shapes. Batch with
    ``jax.vmap(align)(sources, targets, valids)``.
    """
    source = _as_float(source)
    target = _as_float(target)
    check_rows(source, "source", 2, "(num_points, 2)")
    check_rows(target, "target", 2, "(num_points, 2)")
    if source.shape != target.shape:
        raise ValueError(
            f"source and target must have the same shape, got {source.shape} and {target.shape}"
        )
    dtype = jnp.promote_types(source.dtype, target.dtype)
    source = source.astype(dtype)
    target = target.astype(dtype)
    valid = check_valid(valid, source.shape[0])
    vcol = valid[:, None]
    src = jnp.where(vcol, source, jnp.zeros((), dtype))
    tgt = jnp.where(vcol, target, jnp.zeros((), dtype))
    w = valid.astype(dtype)
    count = jnp.sum(w)
    denom = jnp.maximum(count, jnp.ones((), dtype))
    mu_s = jnp.sum(src, axis=0) / denom
    mu_t = jnp.sum(tgt, axis=0) / denom
    x = jnp.where(vcol, src - mu_s[None, :], jnp.zeros((), dtype))
    y = jnp.where(vcol, tgt - mu_t[None, :], jnp.zeros((), dtype))
    a = jnp.sum(x[:, 0] * y[:, 0] + x[:, 1] * y[:, 1])
    b = jnp.sum(x[:, 0] * y[:, 1] - x[:, 1] * y[:, 0])
    sxx = jnp.sum(x * x)
    # Degenerate when the centred cross terms vanish (≤ 1 distinct point): use θ = 0, s = 1.
    tiny = jnp.finfo(dtype).tiny
    norm2 = a * a + b * b
    scale_ref = sxx * jnp.sum(y * y)
    degenerate = norm2 <= jnp.maximum(scale_ref * jnp.finfo(dtype).eps ** 2, tiny)
    a_safe = jnp.where(degenerate, jnp.ones((), dtype), a)
    b_safe = jnp.where(degenerate, jnp.zeros((), dtype), b)
    theta = jnp.where(degenerate, jnp.zeros((), dtype), jnp.arctan2(b_safe, a_safe))
    if with_scale:
        sxx_safe = jnp.where(degenerate, jnp.ones((), dtype), sxx)
        s = jnp.sqrt(a_safe * a_safe + b_safe * b_safe) / sxx_safe
        s = jnp.where(degenerate, jnp.ones((), dtype), s)
    else:
        s = jnp.ones((), dtype)
    t = mu_t - s * (geometry.rotation_matrix(theta) @ mu_s)
    return Alignment(pose=jnp.stack([t[0], t[1], theta]), scale=s, count=count)


def apply_to_points(
    alignment: Alignment, points: Float[ArrayLike, "num_points 2"]
) -> Float[Array, "num_points 2"]:
    """Map points by the alignment: ``p ↦ s R(θ) p + t``. Static arguments: none."""
    points = _as_float(points)
    check_rows(points, "points", 2, "(num_points, 2)")
    R = geometry.rotation_matrix(alignment.pose[2])
    return alignment.scale * (points @ R.T) + alignment.pose[None, :2]


def apply_to_poses(
    alignment: Alignment, poses: Float[ArrayLike, "num_poses 3"]
) -> Float[Array, "num_poses 3"]:
    """Map poses by the alignment: positions as :func:`apply_to_points`, ``θ ↦ wrap(θ + θ_align)``.

    With ``scale = 1`` this is ``compose(alignment.pose, pose)`` for each pose. Static: none.
    """
    poses = _as_float(poses)
    if poses.ndim != 2 or poses.shape[1] != 3:
        raise ValueError(
            f"poses must have shape (num_poses, 3) as (x, y, theta), got {poses.shape}"
        )
    xy = apply_to_points(alignment, poses[:, :2])
    th = geometry.wrap_angle(poses[:, 2] + alignment.pose[2])
    return jnp.concatenate([xy, th[:, None]], axis=1)
