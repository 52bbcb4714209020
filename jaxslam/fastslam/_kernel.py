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
Cells off the grid read as unknown (log-odds 0): occupied only when ``occupied_threshold < 0``.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from .. import grid
from ..sim._checks import check_static_int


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
    kernel_size = check_static_int("kernel_size", kernel_size, 0)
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
    return _kernel_score(
        g.reshape(-1),
        jnp.zeros((), jnp.int32),
        spec,
        (pose[0], pose[1], jnp.cos(pose[2]), jnp.sin(pose[2])),
        r,
        jnp.cos(a),
        jnp.sin(a),
        kernel_size=kernel_size,
        sigma=sigma,
        likelihood_sigma=likelihood_sigma,
        null_likelihood=null_likelihood,
        occupied_threshold=occupied_threshold,
    )


def _kernel_score(
    flat_g,
    base,
    spec,
    pose_cs,
    r,
    ca,
    sa,
    *,
    kernel_size,
    sigma,
    likelihood_sigma,
    null_likelihood,
    occupied_threshold,
):
    """:func:`kernel_score` on the grid stored at ``flat_g[base : base + rows * cols]`` (e.g. one
    particle's map in the flattened ``(N * rows * cols,)`` maps of all particles), at the pose
    ``pose_cs = (x, y, cos θ, sin θ)`` and with the beams' ``cos a_b``, ``sin a_b``.

    The caller supplies ``cos θ`` and ``sin θ`` (the hill climber carries them), so no
    trigonometry is left here."""
    dtype = flat_g.dtype
    c = lambda x: jnp.asarray(x).astype(dtype)
    valid = jnp.isfinite(r) & (r >= 0)
    r = jnp.where(valid, r, jnp.zeros_like(r))
    k = kernel_size
    h, w = spec.shape
    res = spec.resolution
    o = spec.origin.astype(dtype)
    # Endpoints e_b = (x, y) + r_b u_b and directions u_b = R(θ) (cos a_b, sin a_b) as one
    # small matrix product of v = (x - o_x, y - o_y, cos θ, sin θ) with a pose-independent
    # (4, 4, B) matrix: its result is materialised once per pose (as elementwise arithmetic it
    # would be fused into, and recomputed by, each of the kernel's 2 (2k + 1)² grid reads).
    one, zer = jnp.ones_like(r), jnp.zeros_like(r)
    inv = 1.0 / res
    A = jnp.stack(
        [
            jnp.stack([one * inv, zer, r * ca * inv, -r * sa * inv]),  # (e_x - o_x) / r
            jnp.stack([zer, one * inv, r * sa * inv, r * ca * inv]),  # (e_y - o_y) / r
            jnp.stack([zer, zer, ca, -sa]),  # u_x
            jnp.stack([zer, zer, sa, ca]),  # u_y
        ]
    )  # (4 outputs, 4 inputs, B)
    x, y, ct, st = pose_cs
    v = jnp.stack([x - o[0], y - o[1], ct, st]).astype(dtype)
    out = jnp.einsum("i,oib->ob", v, A, precision=jax.lax.Precision.HIGHEST)
    fx, fy, ux, uy = out[0], out[1], out[2], out[3]
    # The endpoint's cell (row, col) = floor((e - origin) / r); clipped only far enough off the
    # grid that the kernel cannot reach back into it.
    big = float(max(spec.shape) + 2 * k + 4)

    def cell_of(f):
        f = jnp.floor(f)
        return jnp.clip(jnp.where(jnp.isfinite(f), f, -big), -big, big).astype(jnp.int32)

    col, row = cell_of(fx), cell_of(fy)
    # Endpoint relative to its cell's centre, metres.
    dx0 = (fx - col.astype(dtype) - 0.5) * res
    dy0 = (fy - row.astype(dtype) - 0.5) * res
    bc = -jnp.round(math.sqrt(2.0) * ux).astype(jnp.int32)  # one step back toward the sensor
    br = -jnp.round(math.sqrt(2.0) * uy).astype(jnp.int32)
    thr = c(occupied_threshold)

    def occupied(rr, cc):  # off the grid: unknown (log-odds 0), occupied iff 0 > thr
        inside = (rr >= 0) & (rr < h) & (cc >= 0) & (cc < w)
        idx = jnp.where(inside, rr * w + cc, 0) + base
        v = jnp.where(inside, flat_g.at[idx].get(mode="promise_in_bounds"), jnp.zeros((), dtype))
        return v > thr

    bigd = jnp.asarray(1e6, dtype)
    best = jnp.full(r.shape, bigd)
    found = jnp.zeros(r.shape, bool)
    for dr in range(-k, k + 1):  # static unrolled kernel: one small gather per offset
        for dc in range(-k, k + 1):
            rr, cc = row + dr, col + dc
            cand = occupied(rr, cc) & ~occupied(rr + br, cc + bc)
            d2 = (dx0 - dc * res) ** 2 + (dy0 - dr * res) ** 2
            best = jnp.minimum(best, jnp.where(cand, d2, bigd))
            found = found | cand
    found = found & valid
    zero = jnp.zeros((), dtype)
    s = jnp.sum(jnp.where(found, jnp.exp(-jnp.where(found, best, zero) / c(sigma)), zero))
    ls = c(likelihood_sigma)
    per_beam = jnp.where(found, -jnp.where(found, best, zero) / ls, c(null_likelihood) / ls)
    l = jnp.sum(jnp.where(valid, per_beam, zero))
    return s, l
