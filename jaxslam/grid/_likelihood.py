"""Distance maps (exact capped Euclidean distance transform) and the likelihood-field model."""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float

from ..sim._checks import check_value
from ._spec import GridSpec


def _window_cells(resolution: float, max_distance: float) -> int:
    resolution, max_distance = float(resolution), float(max_distance)
    if not (math.isfinite(resolution) and resolution > 0):
        raise ValueError(f"resolution must be a positive finite number, got {resolution}")
    if not (math.isfinite(max_distance) and max_distance > 0):
        raise ValueError(f"max_distance must be a positive finite number, got {max_distance}")
    return int(math.floor(max_distance / resolution + 1e-9))


def _min_plus_pass(f: Array, m: int, axis: int, big: float) -> Array:
    """``out[i] = min_{|d| <= m} (d² + f[i + d])`` along ``axis`` (outside the array: ``big``)."""
    pad = [(0, 0), (0, 0)]
    pad[axis] = (m, m)
    fp = jnp.pad(f, pad, constant_values=big)

    def body(k, acc):
        d = (k - m).astype(f.dtype)
        start = [jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32)]
        start[axis] = k.astype(jnp.int32)
        sl = jax.lax.dynamic_slice(fp, start, f.shape)
        return jnp.minimum(acc, sl + d * d)

    return jax.lax.fori_loop(0, 2 * m + 1, body, jnp.full_like(f, big))


def distance_transform(
    occupied: Bool[ArrayLike, "rows cols"],
    *,
    resolution: float,
    max_distance: float,
    dtype=None,
) -> Float[Array, "rows cols"]:
    """Euclidean distance (metres, cell centre to cell centre) to the nearest occupied cell,
    capped: ``D[i, j] = min(max_distance, r * min_{occupied (p, q)} sqrt((i-p)² + (j-q)²))``.

    Exact (not a chamfer approximation). Separable min-plus passes restricted to a window
    ``|d| <= m = floor(max_distance / r)`` cells: first ``g²[i, j] = min_{|d| <= m, occupied
    [i+d, j]} d²`` along rows, then ``D²[i, j] = min_{|d| <= m} (d² + g²[i, j+d])`` along columns.
    A nearest occupied cell within ``max_distance`` differs by at most ``m`` in row and in column,
    so it is among the candidates; farther ones only give values above the cap. Cost
    ``O(rows * cols * m)`` (vs Felzenszwalb–Huttenlocher's ``O(rows * cols)``, whose sequential
    lower-envelope loop maps poorly onto XLA); a grid without occupied cells gives ``max_distance``
    everywhere. Not differentiable in ``occupied`` (a boolean input).

    Args:
        occupied: ``(rows, cols)`` True where a cell is occupied (e.g. ``logodds > 0``).
        resolution: cell size in metres (static).
        max_distance: the cap in metres (static: it sets the window).
        dtype: floating dtype of the result (default: JAX's default float).

    Example (one distance map per particle): ``jax.vmap(lambda o: distance_transform(o,
    resolution=0.05, max_distance=2.0))(grids > 0)``.

    Static arguments: ``resolution``, ``max_distance``, ``dtype``.
    """
    occ = jnp.asarray(occupied)
    if occ.ndim != 2:
        raise ValueError(f"occupied must be a 2D (rows, cols) array, got shape {occ.shape}")
    if occ.dtype != jnp.bool_:
        raise ValueError(f"occupied must be a boolean array, got dtype {occ.dtype}")
    m = _window_cells(resolution, max_distance)
    dtype = dtype or jnp.zeros(()).dtype
    big = float(2 * (m + 1) ** 2 + 1)
    cap = float(max_distance)
    f = jnp.where(occ, jnp.zeros(occ.shape, dtype), jnp.full(occ.shape, big, dtype))
    if m > 0:
        f = _min_plus_pass(f, m, 0, big)
        f = _min_plus_pass(f, m, 1, big)
    d = jnp.sqrt(jnp.minimum(f, big)) * float(resolution)
    return jnp.minimum(d, jnp.asarray(cap, dtype))


class LikelihoodFieldParams(eqx.Module):
    """Likelihood-field model parameters (Probabilistic Robotics 6.4).

    Attributes:
        sigma_hit: std of the Gaussian on the endpoint's distance to the nearest obstacle, m.
        z_hit, z_rand, z_max: mixture weights (>= 0), ``z_hit > 0`` and ``z_rand + z_max > 0``.
        max_range: the sensor's maximum range / "no return" code in metres: readings
            ``r >= max_range`` are max-range readings, and ``z_rand`` is uniform on
            ``[0, max_range)``.
        max_distance: distance given to endpoints outside the map (should equal the cap of
            the distance map), metres.
    """

    sigma_hit: Float[Array, ""] = eqx.field(converter=jnp.asarray, default=0.1)
    z_hit: Float[Array, ""] = eqx.field(converter=jnp.asarray, default=0.9)
    z_rand: Float[Array, ""] = eqx.field(converter=jnp.asarray, default=0.1)
    z_max: Float[Array, ""] = eqx.field(converter=jnp.asarray, default=0.0)
    max_range: Float[Array, ""] = eqx.field(converter=jnp.asarray, default=30.0)
    max_distance: Float[Array, ""] = eqx.field(converter=jnp.asarray, default=2.0)

    def __check_init__(self):
        check_value("sigma_hit", self.sigma_hit, lambda v: v > 0, "> 0")
        check_value("z_hit", self.z_hit, lambda v: v > 0, "> 0")
        check_value("z_rand", self.z_rand, lambda v: v >= 0, ">= 0")
        check_value("z_max", self.z_max, lambda v: v >= 0, ">= 0")
        check_value("z_rand + z_max", self.z_rand + self.z_max, lambda v: v > 0, "> 0")
        check_value("max_range", self.max_range, lambda v: v > 0, "> 0")
        check_value("max_distance", self.max_distance, lambda v: v > 0, "> 0")


def lookup_distance(
    dist_map: Float[ArrayLike, "rows cols"],
    spec: GridSpec,
    points: Float[ArrayLike, "*batch 2"],
    outside: Float[ArrayLike, ""],
) -> Float[Array, " *batch"]:
    """Bilinear interpolation of a distance map at world points (cell values sit at cell centres).

    Corners outside the grid take the value ``outside``. Piecewise differentiable in the points
    (what a Gauss-Newton scan matcher needs).

    Static arguments: ``spec.resolution``, ``spec.shape``.
    """
    D = jnp.asarray(dist_map)
    if D.shape != spec.shape:
        raise ValueError(f"dist_map must have the spec's shape {spec.shape}, got {D.shape}")
    p = jnp.asarray(points).astype(D.dtype)
    outside = jnp.asarray(outside).astype(D.dtype)
    h, w = spec.shape
    fx = (p[..., 0] - spec.origin[0].astype(D.dtype)) / spec.resolution - 0.5
    fy = (p[..., 1] - spec.origin[1].astype(D.dtype)) / spec.resolution - 0.5
    ok = jnp.isfinite(fx) & jnp.isfinite(fy)
    big = float(max(h, w) + 2)
    fx = jnp.clip(jnp.where(ok, fx, -big), -big, big)
    fy = jnp.clip(jnp.where(ok, fy, -big), -big, big)
    c0, r0 = jnp.floor(fx), jnp.floor(fy)
    tx, ty = fx - c0, fy - r0
    c0, r0 = c0.astype(jnp.int32), r0.astype(jnp.int32)

    def at(r, c):
        inside = (r >= 0) & (r < h) & (c >= 0) & (c < w)
        v = D[jnp.clip(r, 0, h - 1), jnp.clip(c, 0, w - 1)]
        return jnp.where(inside, v, outside)

    v = (
        (1 - tx) * (1 - ty) * at(r0, c0)
        + tx * (1 - ty) * at(r0, c0 + 1)
        + (1 - tx) * ty * at(r0 + 1, c0)
        + tx * ty * at(r0 + 1, c0 + 1)
    )
    return jnp.where(ok, v, outside)


def likelihood_field_log_prob(
    dist_map: Float[ArrayLike, "rows cols"],
    spec: GridSpec,
    pose: Float[ArrayLike, "3"],
    ranges: Float[ArrayLike, " num_beams"],
    angles: Float[ArrayLike, " num_beams"],
    params: LikelihoodFieldParams,
) -> Float[Array, ""]:
    """``log p(scan | pose, map)`` of the likelihood-field model, beams independent.

    Beam ``k`` with ``r_k < max_range`` ends at ``e_k = (x, y) + r_k (cos(theta + a_k),
    sin(theta + a_k))``; with ``d_k`` the map's distance at ``e_k`` (:func:`lookup_distance`),
    ``p_k = z_hit N(d_k; 0, sigma_hit²) + z_rand / max_range``. A max-range beam
    (``r_k >= max_range``) has ``p_k = z_max + z_rand / max_range`` (its point mass; it does
    not depend on the pose). A non-finite or negative range contributes 0. Returns
    ``sum_k log p_k``. Differentiable in the pose (bilinear distance lookup).

    Args:
        dist_map: ``(rows, cols)`` distance map in metres (:func:`distance_transform`).
        spec: its grid.
        pose: sensor pose ``(x, y, theta)``, world frame.
        ranges: ranges in metres.
        angles: beam angles in the sensor frame, radians.
        params: the model.

    Example (weights of many particles): ``jax.vmap(lambda p: likelihood_field_log_prob(D, spec,
    p, ranges, angles, params))(poses)``.

    Static arguments: ``spec.resolution``, ``spec.shape``; the number of beams is a shape.
    """
    D = jnp.asarray(dist_map)
    dtype = D.dtype
    pose = jnp.asarray(pose).astype(dtype)
    if pose.shape != (3,):
        raise ValueError(f"pose must have shape (3,) as (x, y, theta), got {pose.shape}")
    r = jnp.asarray(ranges).astype(dtype)
    a = jnp.asarray(angles).astype(dtype)
    if r.ndim != 1 or a.shape != r.shape:
        raise ValueError(
            f"ranges and angles must be 1D of equal length, got {r.shape} and {a.shape}"
        )
    c = lambda x: jnp.asarray(x).astype(dtype)
    sigma, z_hit, z_rand, z_max = (
        c(params.sigma_hit),
        c(params.z_hit),
        c(params.z_rand),
        c(params.z_max),
    )
    r_max = c(params.max_range)
    valid = jnp.isfinite(r) & (r >= 0)
    r = jnp.where(valid, r, jnp.zeros_like(r))
    is_max = r >= r_max
    phi = pose[2] + a
    e = pose[None, :2] + r[:, None] * jnp.stack([jnp.cos(phi), jnp.sin(phi)], axis=-1)
    d = lookup_distance(D, spec, e, c(params.max_distance))
    p_hit = z_hit * jnp.exp(-0.5 * (d / sigma) ** 2) / (sigma * math.sqrt(2 * math.pi))
    p = jnp.where(is_max, z_max, p_hit) + z_rand / r_max
    return jnp.sum(jnp.where(valid, jnp.log(p), jnp.zeros_like(p)))
