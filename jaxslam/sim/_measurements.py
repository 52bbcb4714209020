"""Range-bearing observations of point landmarks, padded to a static ``max_obs`` with a mask."""

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from .. import geometry, models
from .._types import PRNGKey
from ._checks import check_cov, check_static_int, check_value, float_array


class Observations(eqx.Module):
    """Range-bearing observations from one pose, padded to ``max_obs`` slots (vmap: a time axis).

    Slot order: the visible landmarks by increasing true range (ties by landmark id), then the
    padded slots. Padded slots have ``valid = False``, ``z = 0``, ``ids = true_ids = -1``.
    """

    z: Float[
        Array, "max_obs 2"
    ]  # [range (m), bearing (rad, wrapped)] — Probabilistic Robotics order
    ids: Int[Array, " max_obs"]  # landmark id as reported (true id when ids are known, else -1)
    true_ids: Int[
        Array, " max_obs"
    ]  # the landmark each valid slot came from (for scoring association)
    valid: Bool[Array, " max_obs"]
    outlier: Bool[Array, " max_obs"]  # valid slots whose z was replaced by clutter
    num_visible: Int[
        Array, ""
    ]  # landmarks in range and fov; > max_obs means the farthest were dropped


def observe_landmarks(
    pose: Float[ArrayLike, "3"],
    landmarks: Float[ArrayLike, "num_landmarks 2"],
    *,
    key: PRNGKey,
    R: Float[ArrayLike, "2 2"],
    max_range: float | Float[ArrayLike, ""],
    fov: float | Float[ArrayLike, ""],
    max_obs: int,
    outlier_prob: float | Float[ArrayLike, ""] = 0.0,
    known_ids: bool = True,
) -> Observations:
    """Noisy range-bearing observations of the landmarks visible from one pose.

    Landmark ``k`` is visible when its true range ``r_k <= max_range`` and its true bearing
    ``|b_k| <= fov / 2`` (``[r, b] = models.range_bearing(pose, landmarks[k])``). The nearest
    ``max_obs`` visible landmarks fill the slots in order of increasing true range (ties by id);
    if more are visible the farthest are dropped (``num_visible`` tells). Each valid slot gets
    ``z = [r + n_r, wrap(b + n_b)]``, ``(n_r, n_b) = chol(R) ε ~ N(0, R)``; then, with probability
    ``outlier_prob``, its ``z`` is replaced by clutter ``[U(0, max_range), U(-fov/2, fov/2)]``
    (``outlier = True``; ``true_ids`` still names the landmark the slot was for). The noisy range
    is not clipped (it can exceed ``max_range``; it is exactly Gaussian), but a slot whose noisy
    range is negative (a landmark within a few σ of the sensor) becomes padding: no return.

    Args:
        pose: robot pose ``(x, y, theta)`` in the world frame.
        landmarks: ``(L, 2)`` positions in the world frame; landmark ``k`` has id ``k``.
        key: PRNG key.
        R: measurement noise covariance in **[range, bearing]** order (m², rad²).
        max_range: sensor range (m).
        fov: total field of view (rad), centred on the heading; ``2 pi`` sees all round.
        max_obs: slots per pose (static).
        outlier_prob: probability that a valid slot is clutter.
        known_ids: report the true ids (True) or ``-1`` (False, unknown data association) (static).

    Example (a Monte Carlo batch over keys): ``jax.vmap(lambda k: observe_landmarks(x, lms, key=k,
    R=R, max_range=10.0, fov=jnp.pi, max_obs=8))(jr.split(key, 1000))``.

    Static arguments: ``max_obs``, ``known_ids``.
    """
    max_obs = check_static_int("max_obs", max_obs, 1)
    pose = float_array("pose", pose, (3,), "(x, y, theta)")
    dtype = pose.dtype
    landmarks = float_array("landmarks", landmarks, (None, 2), "rows (x, y)").astype(dtype)
    R = float_array("R", R, (2, 2), "a (2, 2) covariance in [range, bearing] order").astype(dtype)
    check_cov("R", R, 2)
    check_value("max_range", max_range, lambda v: v > 0, "> 0")
    check_value("fov", fov, lambda v: (v > 0) & (v <= 2 * jnp.pi + 1e-9), "in (0, 2 pi]")
    check_value("outlier_prob", outlier_prob, lambda p: (p >= 0) & (p <= 1), "in [0, 1]")
    max_range, fov, outlier_prob = (
        jnp.asarray(v).astype(dtype) for v in (max_range, fov, outlier_prob)
    )
    num_lm = landmarks.shape[0]

    zt = jax.vmap(models.range_bearing, in_axes=(None, 0))(pose, landmarks)  # (L, 2)
    visible = (zt[:, 0] <= max_range) & (jnp.abs(zt[:, 1]) <= 0.5 * fov)
    sort_key = jnp.where(visible, zt[:, 0], jnp.inf)
    order = jnp.argsort(sort_key, stable=True)  # visible by range (ties by id), then the rest
    if num_lm >= max_obs:
        idx = order[:max_obs]
        valid = visible[idx]
    else:  # fewer landmarks than slots: pad the index list
        idx = jnp.concatenate([order, jnp.zeros((max_obs - num_lm,), order.dtype)])
        valid = jnp.concatenate([visible[order], jnp.zeros((max_obs - num_lm,), bool)])
    z_true = zt[idx]

    k_noise, k_out, k_r, k_b = jr.split(key, 4)
    L = jnp.linalg.cholesky(R)
    n = jr.normal(k_noise, (max_obs, 2), dtype) @ L.T
    z = jnp.stack([z_true[:, 0] + n[:, 0], geometry.wrap_angle(z_true[:, 1] + n[:, 1])], axis=-1)
    outlier = valid & (jr.uniform(k_out, (max_obs,), dtype) < outlier_prob)
    clutter = jnp.stack(
        [
            jr.uniform(k_r, (max_obs,), dtype) * max_range,
            geometry.wrap_angle((jr.uniform(k_b, (max_obs,), dtype) - 0.5) * fov),
        ],
        axis=-1,
    )
    z = jnp.where(outlier[:, None], clutter, z)
    # a negative noisy range is no return (a sensor reports none); never hand it to a filter
    valid = valid & (z[:, 0] >= 0)
    outlier = outlier & valid
    z = jnp.where(valid[:, None], z, jnp.zeros_like(z))
    true_ids = jnp.where(valid, idx.astype(jnp.int32), -1)
    ids = true_ids if known_ids else jnp.full_like(true_ids, -1)
    return Observations(
        z=z,
        ids=ids,
        true_ids=true_ids,
        valid=valid,
        outlier=outlier,
        num_visible=jnp.sum(visible.astype(jnp.int32)),
    )
