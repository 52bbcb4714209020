"""GMapping's scan score on the raw occupancy grid: nearest occupied cell in a small kernel.

No distance map is built. For each beam endpoint ``e_b = p + r_b u_b`` (``u_b = (cos(θ + a_b),
sin(θ + a_b))``) the cells ``c`` of a ``(2k + 1) x (2k + 1)`` kernel around ``e_b``'s cell are
candidates when ``c`` is occupied (log-odds ``> occupied_threshold``) and the cell one step back
toward the sensor, ``c + f_b`` with ``f_b = -round(√2 u_b)`` (one of the 8 neighbours), is not
(GMapping's free-cell test: a wall seen from its other side does not match). With
``d_b² = min_c |e_b - centre(c)|²`` over the candidates (Grisetti et al. 2007; GMapping
``ScanMatcher::likelihoodAndScore``):

- score ``s = Σ_b [found_b] exp(-d_b² / σ)`` (what the hill climber maximises; GMapping's
  ``sigma``, in m², default 0.05);
- log-likelihood ``l = Σ_b (found_b ? -d_b² / σ_l : ν / σ_l)`` (GMapping's ``lsigma`` = 0.075 and
  ``nullLikelihood`` ν = -0.5), used for the particle weights.

Cost per evaluation: ``beams * (2k + 1)² * 2`` grid reads, no per-scan transform of the map.
Cells off the grid read as unknown (log-odds 0).
"""

from __future__ import annotations

import math

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from .. import grid


def kernel_score(
    grid_logodds: Float[ArrayLike, "rows cols"],
    spec: grid.GridSpec,
    pose: Float[ArrayLike, "3"],
    ranges: Float[ArrayLike, " num_beams"],
    angles: Float[ArrayLike, " num_beams"],
    *,
    kernel_size: int = 1,
    sigma: Float[ArrayLike, ""] = 0.05,
    likelihood_sigma: Float[ArrayLike, ""] = 0.075,
    null_likelihood: Float[ArrayLike, ""] = -0.5,
    occupied_threshold: Float[ArrayLike, ""] = 0.0,
) -> tuple[Float[Array, ""], Float[Array, ""]]:
    """``(s, l)``: GMapping's matching score and log-likelihood of a scan at ``pose`` (see the
    module docstring for the formulas).

    Args:
        grid_logodds: ``(rows, cols)`` log-odds grid of ``spec``.
        spec: its grid.
        pose: sensor pose ``(x, y, theta)``, world frame.
        ranges: ranges in metres; non-finite (e.g. NaN for beams left out) or negative ones are
            ignored (they add nothing to ``s`` or ``l``).
        angles: beam angles in the sensor frame.
        kernel_size: static ``k``: the kernel is ``(2k + 1)²`` cells.
        sigma: ``σ`` of the score, m².
        likelihood_sigma: ``σ_l`` of the log-likelihood, m².
        null_likelihood: ``ν``, the log-likelihood (times ``σ_l``) of a beam without a match.
        occupied_threshold: log-odds above which a cell is occupied.

    Piecewise constant in the pose's cell and smooth within it (not useful for gradients; the
    matcher is derivative-free). Static arguments: ``kernel_size``, ``spec.resolution``,
    ``spec.shape``; the number of beams is a shape.
    """
    g = jnp.asarray(grid_logodds)
    if g.shape != spec.shape:
        raise ValueError(f"grid_logodds must have the spec's shape {spec.shape}, got {g.shape}")
    if not (isinstance(kernel_size, int) and kernel_size >= 0):
        raise ValueError(f"kernel_size must be an int >= 0, got {kernel_size!r}")
    dtype = g.dtype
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
    valid = jnp.isfinite(r) & (r >= 0)
    r = jnp.where(valid, r, jnp.zeros_like(r))
    phi = pose[2] + a
    u = jnp.stack([jnp.cos(phi), jnp.sin(phi)], axis=-1)  # (B, 2) as (x, y)
    e = pose[None, :2] + r[:, None] * u
    # The endpoint's cell (row, col) = floor((e - origin) / r); clipped only far enough off the
    # grid that the kernel cannot reach back into it (world_to_cell clips closer to the border).
    k = kernel_size
    big = float(max(spec.shape) + 2 * k + 4)
    f = jnp.floor((e[:, ::-1] - spec.origin[::-1].astype(dtype)[None, :]) / spec.resolution)
    cell = jnp.clip(jnp.where(jnp.isfinite(f), f, -big), -big, big).astype(jnp.int32)
    back = -jnp.round(math.sqrt(2.0) * u[:, ::-1]).astype(jnp.int32)  # (row, col) toward sensor
    off = jnp.stack(
        jnp.meshgrid(jnp.arange(-k, k + 1), jnp.arange(-k, k + 1), indexing="ij"), axis=-1
    ).reshape(-1, 2)  # (K, 2)
    cells = cell[:, None, :] + off[None, :, :].astype(jnp.int32)  # (B, K, 2)
    fcells = cells + back[:, None, :]
    h, w = spec.shape
    flat_g = g.reshape(-1)

    def read(cc):
        inside = grid.in_bounds(spec, cc)
        idx = jnp.where(inside, cc[..., 0] * w + cc[..., 1], 0)
        return jnp.where(inside, flat_g[idx], jnp.zeros((), dtype))

    thr = c(occupied_threshold)
    cand = (read(cells) > thr) & ~(read(fcells) > thr)
    centre = grid.cell_to_world(spec, cells).astype(dtype)  # (B, K, 2)
    d2 = jnp.sum((e[:, None, :] - centre) ** 2, axis=-1)
    big = jnp.asarray(1e6, dtype)
    best = jnp.min(jnp.where(cand, d2, big), axis=-1)
    found = jnp.any(cand, axis=-1) & valid
    zero = jnp.zeros((), dtype)
    s = jnp.sum(jnp.where(found, jnp.exp(-jnp.where(found, best, zero) / c(sigma)), zero))
    ls = c(likelihood_sigma)
    per_beam = jnp.where(found, -jnp.where(found, best, zero) / ls, c(null_likelihood) / ls)
    l = jnp.sum(jnp.where(valid, per_beam, zero))
    return s, l
