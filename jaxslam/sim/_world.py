"""Landmark worlds: uniform random (optionally a minimum separation), grids, Bailey map files."""

import os

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
from jaxtyping import Array, ArrayLike, Float

from .._types import PRNGKey
from ._checks import check_static_int, check_value, float_array


class LandmarkWorld(eqx.Module):
    """Point landmarks and the waypoints a simulated vehicle steers through (world frame, metres).

    Landmark ``k`` (row ``k`` of ``landmarks``) has id ``k``.
    """

    landmarks: Float[Array, "num_landmarks 2"]
    waypoints: Float[Array, "num_waypoints 2"]


def random_landmarks(
    num_landmarks: int,
    lower: Float[ArrayLike, "2"] | tuple[float, float],
    upper: Float[ArrayLike, "2"] | tuple[float, float],
    *,
    key: PRNGKey,
    min_separation: float | None = None,
    num_tries: int = 64,
    dtype=None,
) -> Float[Array, "num_landmarks 2"]:
    """Landmarks drawn uniformly in the box ``[lower, upper]`` (metres), optionally kept apart.

    Without ``min_separation`` every landmark is an independent ``U(lower, upper)`` draw. With it,
    landmarks are placed one at a time (``lax.scan``): landmark ``i`` is the first of ``num_tries``
    uniform candidates whose distance to every landmark placed before it is at least
    ``min_separation``. If no candidate qualifies for some landmark the call fails at run time
    (``eqx.error_if``, also under ``jit``/``vmap``) rather than returning a crowded world; a box
    of area ``A`` holds about ``A / (0.9 min_separation²)`` such points at most, so stay well below.

    Args:
        num_landmarks: number of landmarks (static).
        lower, upper: corners ``(x_min, y_min)``, ``(x_max, y_max)`` of the box.
        key: PRNG key.
        min_separation: minimum pairwise distance in metres, or ``None``.
        num_tries: candidates per landmark (static).
        dtype: floating dtype (default: JAX's default float).

    Example (a Monte Carlo batch of worlds):
    ``jax.vmap(lambda k: random_landmarks(20, lo, hi, key=k))(jr.split(key, 100))``.

    Static arguments: ``num_landmarks``, ``num_tries``, ``dtype``, and whether ``min_separation``
    is ``None``.
    """
    num_landmarks = check_static_int("num_landmarks", num_landmarks, 1)
    num_tries = check_static_int("num_tries", num_tries, 1)
    dtype = dtype or jnp.zeros(()).dtype
    lower = float_array("lower", lower, (2,), "(x_min, y_min)").astype(dtype)
    upper = float_array("upper", upper, (2,), "(x_max, y_max)").astype(dtype)
    check_value("upper", upper - lower, lambda d: d > 0, "greater than lower in both coordinates")
    if min_separation is None:
        return jr.uniform(key, (num_landmarks, 2), dtype, lower, upper)
    check_value("min_separation", min_separation, lambda s: s >= 0, ">= 0")
    sep = jnp.asarray(min_separation).astype(dtype)

    def place(carry, inp):
        placed, feasible = carry
        i, k = inp
        cand = jr.uniform(k, (num_tries, 2), dtype, lower, upper)
        diff = cand[:, None, :] - placed[None, :, :]
        d = jnp.sqrt(jnp.sum(diff * diff, axis=-1))  # (tries, L); no gradient flows here
        earlier = (jnp.arange(num_landmarks) < i)[None, :]
        dmin = jnp.min(jnp.where(earlier, d, jnp.inf), axis=1)
        ok = dmin >= sep
        pick = jnp.where(jnp.any(ok), jnp.argmax(ok), jnp.argmax(dmin))
        placed = placed.at[i].set(cand[pick])
        return (placed, feasible & jnp.any(ok)), None

    init = (jnp.zeros((num_landmarks, 2), dtype), jnp.array(True))
    (placed, feasible), _ = jax.lax.scan(
        place, init, (jnp.arange(num_landmarks), jr.split(key, num_landmarks))
    )
    return eqx.error_if(
        placed,
        ~feasible,
        "random_landmarks: could not keep min_separation (box too small for that many landmarks, "
        "or raise num_tries)",
    )


def grid_landmarks(
    shape: tuple[int, int],
    spacing: float | Float[ArrayLike, "2"] | tuple[float, float],
    origin: Float[ArrayLike, "2"] | tuple[float, float] = (0.0, 0.0),
    *,
    dtype=None,
) -> Float[Array, "num_landmarks 2"]:
    """Landmarks on a regular grid of ``nx x ny`` points (metres).

    Landmark ``k = row * nx + col`` sits at ``origin + (col * spacing_x, row * spacing_y)`` (x
    varies fastest), ``col < nx``, ``row < ny``.

    Args:
        shape: ``(nx, ny)``, points along x and along y (static).
        spacing: grid step, a scalar or ``(spacing_x, spacing_y)``.
        origin: position of landmark 0.
        dtype: floating dtype (default: JAX's default float).

    Static arguments: ``shape``, ``dtype``.
    """
    if len(shape) != 2:
        raise ValueError(f"shape must be (nx, ny), got {shape!r}")
    nx = check_static_int("shape[0] (nx)", shape[0], 1)
    ny = check_static_int("shape[1] (ny)", shape[1], 1)
    dtype = dtype or jnp.zeros(()).dtype
    spacing = jnp.broadcast_to(jnp.asarray(spacing, dtype=dtype), (2,))
    check_value("spacing", spacing, lambda s: s > 0, "> 0")
    origin = float_array("origin", origin, (2,), "(x, y)").astype(dtype)
    col = jnp.tile(jnp.arange(nx, dtype=dtype), ny)
    row = jnp.repeat(jnp.arange(ny, dtype=dtype), nx)
    return jnp.stack([origin[0] + col * spacing[0], origin[1] + row * spacing[1]], axis=-1)


def world_from_bailey(path: str | os.PathLike[str], *, dtype=None) -> LandmarkWorld:
    """A landmark world from one of Tim Bailey's simulator map files (``lm``/``wp`` text blocks).

    Reads the file with :func:`jaxslam.io.read_bailey_map` (which raises
    :class:`jaxslam.io.DataFormatError` ``FILE:LINE: ...`` on bad input) and returns its landmarks
    and waypoints as arrays. The file carries no vehicle or sensor parameters: take them from a
    :class:`LandmarkConfig` (e.g. ``dataclasses.replace(default_landmark_config(),
    landmarks=w.landmarks, waypoints=w.waypoints, x0=...)``).

    Not traceable (reads a file).
    """
    from ..io import read_bailey_map  # the reader lives in the io slice; import lazily

    out = read_bailey_map(path)
    if hasattr(out, "landmarks"):
        landmarks, waypoints = out.landmarks, out.waypoints
    else:
        landmarks, waypoints = out
    dtype = dtype or jnp.zeros(()).dtype
    return LandmarkWorld(
        landmarks=jnp.asarray(landmarks, dtype=dtype), waypoints=jnp.asarray(waypoints, dtype=dtype)
    )
