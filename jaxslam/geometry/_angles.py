"""Angle helpers."""

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float


def wrap_angle(theta: Float[ArrayLike, "*batch"]) -> Float[Array, "*batch"]:
    """Wrap angles to [-pi, pi).

    ``wrap(theta) = ((theta + pi) mod 2 pi) - pi``. Elementwise, so any shape works. The
    derivative is 1 everywhere (the jump at the wrap has measure zero).

    In floating point the formula can round to exactly ``+pi`` (e.g. ``theta`` one ulp below
    ``-pi``, where ``theta + pi`` is a tiny negative number and its ``mod 2 pi`` rounds up to
    ``2 pi``); such results are moved to ``-pi`` by subtracting ``2 pi``, so the range really is
    half-open and the derivative stays 1. Angles already in [-pi, pi) are returned bit for bit
    (the formula alone would perturb them by an ulp or two).

    Static arguments: none.
    """
    theta = jnp.asarray(theta)
    wrapped = jnp.mod(theta + jnp.pi, 2.0 * jnp.pi) - jnp.pi
    wrapped = jnp.where(wrapped >= jnp.pi, wrapped - 2.0 * jnp.pi, wrapped)
    inside = (theta >= -jnp.pi) & (theta < jnp.pi)
    return jnp.where(inside, theta, wrapped)


def angle_diff(
    a: Float[ArrayLike, "*batch"], b: Float[ArrayLike, "*batch"]
) -> Float[Array, "*batch"]:
    """The wrapped difference ``wrap(a - b)`` in [-pi, pi): use it for every bearing residual."""
    return wrap_angle(jnp.asarray(a) - jnp.asarray(b))


def rotation_matrix(theta: Float[ArrayLike, ""]) -> Float[Array, "2 2"]:
    """The 2x2 rotation ``R(theta) = [[cos, -sin], [sin, cos]]`` (frame ``b`` to frame ``a``)."""
    theta = jnp.asarray(theta)
    c, s = jnp.cos(theta), jnp.sin(theta)
    return jnp.stack([jnp.stack([c, -s]), jnp.stack([s, c])])
