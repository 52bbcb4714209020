"""A forgetful local map: recent sightings stay usable only while dead reckoning is still good
enough to say where they are relative to the robot."""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from .. import geometry, models
from ._integrate import turn_drive_motion


class LocalMap(eqx.Module):
    """Up to ``capacity`` remembered objects (arrays only; a ring buffer).

    ``points``: each object's position in the dead-reckoning frame, placed from the pose at its
    sighting. ``cov``: the covariance of the *current* pose relative to the pose at the sighting
    (zero at the sighting, grown by every step since, in the dead-reckoning frame). ``valid``:
    remembered and not yet forgotten. ``age``: steps since the sighting. ``next_slot``: where the
    next sighting goes (the oldest entry is overwritten when full).
    """

    points: Float[Array, "capacity 2"]
    cov: Float[Array, "capacity 3 3"]
    valid: Bool[Array, " capacity"]
    age: Int[Array, " capacity"]
    next_slot: Int[Array, ""]


class Query(eqx.Module):
    """What the local map says about each slot from the current pose."""

    relative: Float[Array, "capacity 2"]  # predicted object position in the robot frame (m)
    range: Float[Array, " capacity"]  # its distance (m)
    heading_sigma: Float[Array, " capacity"]  # σ of the heading change since the sighting (rad)
    distance_error: Float[Array, " capacity"]  # σ of the predicted relative position (m)
    usable: Bool[Array, " capacity"]


def local_map_init(capacity: int, *, dtype=None) -> LocalMap:
    """An empty local map with ``capacity`` slots (static)."""
    dtype = dtype or jnp.zeros(()).dtype
    return LocalMap(
        points=jnp.zeros((capacity, 2), dtype),
        cov=jnp.zeros((capacity, 3, 3), dtype),
        valid=jnp.zeros((capacity,), bool),
        age=jnp.zeros((capacity,), jnp.int32),
        next_slot=jnp.zeros((), jnp.int32),
    )


def local_map_add(
    m: LocalMap, pose: Float[ArrayLike, "3"], z: Float[ArrayLike, "2"], *, valid=True
):
    """Remember an object seen at ``z = [range, bearing]`` from the dead-reckoned ``pose``.

    ``valid=False`` is a no-op (padded sightings under jit/vmap).
    """
    p = models.inverse_range_bearing(jnp.asarray(pose), jnp.asarray(z))
    k = m.next_slot
    ok = jnp.asarray(valid)
    return LocalMap(
        points=jnp.where(ok, m.points.at[k].set(p), m.points),
        cov=jnp.where(ok, m.cov.at[k].set(jnp.zeros((3, 3), m.cov.dtype)), m.cov),
        valid=jnp.where(ok, m.valid.at[k].set(True), m.valid),
        age=jnp.where(ok, m.age.at[k].set(0), m.age),
        next_slot=jnp.where(ok, (k + 1) % m.valid.shape[0], k).astype(jnp.int32),
    )


def local_map_predict(
    m: LocalMap, pose: Float[ArrayLike, "3"], u: Float[ArrayLike, "2"], Q: Float[ArrayLike, "2 2"]
) -> LocalMap:
    """Grow every slot's relative covariance by one dead-reckoning step from ``pose`` with the
    odometry ``u = (d, Δθ)`` (:func:`turn_drive_motion`): ``Σ' = A Σ Aᵀ + W Q Wᵀ``, the same
    ``A``, ``W`` (``jax.jacfwd``) for every slot."""
    x = jnp.asarray(pose)
    A, W = jax.jacfwd(turn_drive_motion, argnums=(0, 2))(x, jnp.asarray(u), jnp.zeros(2, x.dtype))
    cov = A[None] @ m.cov @ A.T[None] + (W @ jnp.asarray(Q) @ W.T)[None]
    return eqx.tree_at(
        lambda t: (t.cov, t.age), m, (0.5 * (cov + jnp.swapaxes(cov, 1, 2)), m.age + 1)
    )


def local_map_query(
    m: LocalMap,
    pose: Float[ArrayLike, "3"],
    *,
    max_heading_sigma: float = math.radians(30.0),
    max_relative_error: float = 0.3,
) -> Query:
    """Where each remembered object is relative to the robot now, and whether that is still
    trustworthy: ``usable = valid & σ_θ < max_heading_sigma & e < max_relative_error · range``,
    with ``σ_θ = √Σ_θθ`` and ``e = √tr(J Σ Jᵀ)``, ``J = ∂ transform_to(x, p)/∂x`` (the predicted
    relative position's standard deviation from the pose uncertainty since the sighting).
    """
    x = jnp.asarray(pose)

    def one(p, P):
        q = geometry.transform_to(x, p)
        J = jax.jacfwd(geometry.transform_to)(x, p)
        e2 = jnp.trace(J @ P @ J.T)
        return q, jnp.sqrt(jnp.maximum(P[2, 2], 0.0)), jnp.sqrt(jnp.maximum(e2, 0.0))

    q, s_th, err = jax.vmap(one)(m.points, m.cov)
    r = jnp.linalg.norm(q, axis=-1)
    usable = m.valid & (s_th < max_heading_sigma) & (err < max_relative_error * r)
    return Query(relative=q, range=r, heading_sigma=s_th, distance_error=err, usable=usable)


def local_map_forget(m: LocalMap, query: Query) -> LocalMap:
    """Drop the slots that are no longer usable (the forgetful part)."""
    return eqx.tree_at(lambda t: t.valid, m, m.valid & query.usable)
