"""Log-odds occupancy grid mapping with known poses (fixed-length ray sampling under jit).

Inverse sensor model of one range return ``r`` along a beam (Probabilistic Robotics, ch. 9):
free up to the hit, occupied at the hit cell, unknown beyond. Each beam is sampled at the fixed
distances ``s_k = k * step`` (``k = 0 .. K - 1``, ``step = resolution / 2`` by default,
``K = floor(usable_range / step) + 1``: a static number of samples), the cells of the samples are
scatter-added into the grid with ``.at[].add``.

Duplicates. A straight ray meets a (convex) cell in one interval, so the samples falling in one
cell are consecutive: a sample whose cell equals the previous sample's is dropped, which makes
each beam update each cell at most once (exact per-beam dedupe). Different beams of one scan are
independent updates (a cell crossed by five beams gets ``5 l_free``), as in the usual per-beam
implementations (GMapping, OctoMap's per-ray insertion). The cell of the hit gets ``l_occ`` only
(its own free samples are dropped). Clamping to ``[l_min, l_max]`` is applied once per scan, at
the cells the scan touched (cost ``O(beams * K)``, not ``O(rows * cols)``).
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int

from ..sim._checks import check_value, concrete
from ._spec import GridSpec, in_bounds, world_to_cell


def _scalar(x) -> Array:
    a = jnp.asarray(x)
    if not jnp.issubdtype(a.dtype, jnp.floating):
        a = a.astype(jnp.zeros(()).dtype)
    return a


class MappingParams(eqx.Module):
    """Inverse sensor model parameters (log-odds, metres).

    Attributes:
        l_occ: log-odds added to the hit cell (> 0); default ``log(0.7 / 0.3) = 0.847``.
        l_free: log-odds added to a traversed cell (< 0); default ``log(0.4 / 0.6) = -0.405``.
        l_min, l_max: clamping bounds, ``l_min < 0 < l_max``; default ``-2`` and ``3.5`` (OctoMap's
            0.12 / 0.97 probabilities), so a cell can change its mind after a few scans.
        max_range: the sensor's "no return" code: a reading ``r >= max_range`` has no hit and only
            clears space up to ``min(r, usable_range)`` (default ``inf``: every finite reading is a
            return; CARMEN Intel logs write no-return as 81.83 m).
        usable_range: static; hits farther than this are ignored and every beam clears space up
            to ``min(r, usable_range)`` (GMapping's ``maxUrange``); it fixes the number of samples.
        step: static ray sampling step in metres; ``None`` = half the grid resolution.

    Static fields: ``usable_range``, ``step``.
    """

    l_occ: Float[Array, ""] = eqx.field(converter=_scalar, default=0.8472978603872037)
    l_free: Float[Array, ""] = eqx.field(converter=_scalar, default=-0.4054651081081644)
    l_min: Float[Array, ""] = eqx.field(converter=_scalar, default=-2.0)
    l_max: Float[Array, ""] = eqx.field(converter=_scalar, default=3.5)
    max_range: Float[Array, ""] = eqx.field(converter=_scalar, default=math.inf)
    usable_range: float = eqx.field(static=True, converter=float, default=30.0)
    step: float | None = eqx.field(static=True, default=None)

    def __check_init__(self):
        for name in ("l_occ", "l_free", "l_min", "l_max", "max_range"):
            if getattr(self, name).shape != ():
                raise ValueError(f"{name} must be a scalar, got shape {getattr(self, name).shape}")
        check_value("l_occ", self.l_occ, lambda v: v > 0, "> 0")
        check_value("l_free", self.l_free, lambda v: v < 0, "< 0")
        check_value("l_min", self.l_min, lambda v: v < 0, "< 0")
        check_value("l_max", self.l_max, lambda v: v > 0, "> 0")
        check_value("max_range", self.max_range, lambda v: v > 0, "> 0")
        if not (math.isfinite(self.usable_range) and self.usable_range > 0):
            raise ValueError(
                f"usable_range must be a positive finite number, got {self.usable_range}"
            )
        if self.step is not None and not (math.isfinite(self.step) and self.step > 0):
            raise ValueError(f"step must be None or a positive finite number, got {self.step}")


def _step(spec: GridSpec, params: MappingParams) -> tuple[float, int]:
    step = 0.5 * spec.resolution if params.step is None else float(params.step)
    return step, int(math.floor(params.usable_range / step + 1e-9)) + 1


def num_ray_samples(spec: GridSpec, params: MappingParams) -> int:
    """``K``, the static number of samples along each beam: ``floor(usable_range / step) + 1``."""
    return _step(spec, params)[1]


def inverse_sensor_model(
    spec: GridSpec,
    pose: Float[ArrayLike, "3"],
    range_: Float[ArrayLike, ""],
    angle: Float[ArrayLike, ""],
    params: MappingParams,
) -> tuple[Int[Array, "K+1 2"], Float[Array, " K+1"]]:
    """The log-odds updates of one beam: cells ``(row, col)`` and the value to add to each.

    With ``u = (cos(theta + angle), sin(theta + angle))`` and samples ``s_k = k step``:

    - hit: ``r < max_range`` and ``r <= usable_range``; the cell of ``x + r u`` gets ``l_occ``
      (the last row of the output);
    - free: the first sample of each cell run with ``s_k < min(r, usable_range)``, except the hit
      cell, gets ``l_free``;
    - everything else (beyond the hit, out of the grid, duplicate samples) gets ``0``.

    A non-finite or negative range updates nothing. Rows with a ``0`` update may hold any cell
    (also one outside the grid): add them with a mask, as :func:`integrate_scan` does.

    Args:
        spec: the grid.
        pose: sensor pose ``(x, y, theta)`` in the world frame (metres, radians).
        range_: measured range, metres.
        angle: beam angle in the sensor frame (counter-clockwise, radians).
        params: the model.

    Returns:
        ``(cells, delta)``: ``(K + 1, 2)`` int32 ``(row, col)`` and ``(K + 1,)`` log-odds updates in
        the pose's dtype (``K`` = :func:`num_ray_samples`).

    Static arguments: ``spec.resolution``, ``spec.shape``, ``params.usable_range``, ``params.step``.
    """
    pose = jnp.asarray(pose)
    if pose.shape != (3,):
        raise ValueError(f"pose must have shape (3,) as (x, y, theta), got {pose.shape}")
    if not jnp.issubdtype(pose.dtype, jnp.floating):
        pose = pose.astype(jnp.zeros(()).dtype)
    dtype = pose.dtype
    r = jnp.asarray(range_).astype(dtype)
    a = jnp.asarray(angle).astype(dtype)
    step, num = _step(spec, params)
    usable = params.usable_range
    valid = jnp.isfinite(r) & (r >= 0)
    r = jnp.where(valid, r, jnp.zeros_like(r))
    hit = valid & (r < params.max_range.astype(dtype)) & (r <= usable)
    free_len = jnp.minimum(r, usable)
    phi = pose[2] + a
    u = jnp.stack([jnp.cos(phi), jnp.sin(phi)])
    s = jnp.arange(num, dtype=dtype) * step
    cells = world_to_cell(spec, pose[None, :2] + s[:, None] * u[None, :])  # (K, 2)
    end = world_to_cell(spec, pose[:2] + r * u)  # (2,)
    repeat = jnp.concatenate(
        [jnp.zeros((1,), bool), jnp.all(cells[1:] == cells[:-1], axis=-1)], axis=0
    )
    in_hit_cell = jnp.all(cells == end[None, :], axis=-1) & hit
    free = valid & (s < free_len) & ~repeat & ~in_hit_cell & in_bounds(spec, cells)
    occ = hit & in_bounds(spec, end)
    l_free = params.l_free.astype(dtype)
    l_occ = params.l_occ.astype(dtype)
    delta = jnp.concatenate(
        [jnp.where(free, l_free, jnp.zeros_like(l_free)), jnp.where(occ, l_occ, 0.0 * l_occ)[None]]
    )
    return jnp.concatenate([cells, end[None]], axis=0), delta


def _check_grid(grid, spec: GridSpec) -> Array:
    grid = jnp.asarray(grid)
    if grid.shape != spec.shape:
        raise ValueError(f"grid_logodds must have the spec's shape {spec.shape}, got {grid.shape}")
    if not jnp.issubdtype(grid.dtype, jnp.floating):
        raise ValueError(f"grid_logodds must be a floating array, got dtype {grid.dtype}")
    return grid


def integrate_scan(
    grid_logodds: Float[ArrayLike, "rows cols"],
    spec: GridSpec,
    pose: Float[ArrayLike, "3"],
    ranges: Float[ArrayLike, " num_beams"],
    angles: Float[ArrayLike, " num_beams"],
    params: MappingParams,
) -> Float[Array, "rows cols"]:
    """Add one scan to a log-odds grid: ``l <- clip(l + sum_beams delta, l_min, l_max)``.

    ``delta`` per beam from :func:`inverse_sensor_model` (free to the hit, ``l_occ`` at the hit,
    unknown beyond; no-return beams only clear). Samples outside the grid are dropped, never
    wrapped or clipped onto the border. Clamping is applied after the whole scan, at the touched
    cells only (a cell outside ``[l_min, l_max]`` that the scan does not touch keeps its value).

    Args:
        grid_logodds: ``(rows, cols)`` log-odds (0 = unknown), ``grid[row, col]`` as in
            :class:`GridSpec`.
        spec: the grid.
        pose: sensor pose ``(x, y, theta)`` in the world frame.
        ranges: ranges in metres (non-finite or negative ones are ignored).
        angles: beam angles in the sensor frame, radians.
        params: the inverse sensor model.

    Returns:
        The updated grid (same dtype).

    Example (one map per particle): ``jax.vmap(integrate_scan, in_axes=(0, None, 0, None, None,
    None))(grids, spec, poses, ranges, angles, params)``.

    Static arguments: ``spec.resolution``, ``spec.shape``, ``params.usable_range``,
    ``params.step``; the number of beams is a shape.
    """
    grid = _check_grid(grid_logodds, spec)
    ranges = jnp.asarray(ranges)
    angles = jnp.asarray(angles)
    if ranges.ndim != 1 or angles.shape != ranges.shape:
        raise ValueError(
            f"ranges and angles must be 1D of equal length, got {ranges.shape} and {angles.shape}"
        )
    cells, delta = jax.vmap(lambda r, a: inverse_sensor_model(spec, pose, r, a, params))(
        ranges, angles
    )
    h, w = spec.shape
    touched = (delta != 0) & in_bounds(spec, cells)
    flat = jnp.where(touched, cells[..., 0] * w + cells[..., 1], h * w).reshape(-1)
    g = grid.reshape(-1).at[flat].add(delta.reshape(-1).astype(grid.dtype), mode="drop")
    lo, hi = params.l_min.astype(grid.dtype), params.l_max.astype(grid.dtype)
    vals = g.at[flat].get(mode="fill", fill_value=0)
    g = g.at[flat].set(jnp.clip(vals, lo, hi), mode="drop")
    return g.reshape(h, w)


def _check_scans_concrete(scans: Array) -> None:
    v = concrete(scans)
    if v is None:
        return
    bad = ~np.isfinite(v) | (v < 0)
    if np.any(bad):
        t, b = (int(i) for i in np.argwhere(bad)[0])
        raise ValueError(
            f"scans must hold finite ranges >= 0 (metres), got scans[{t}, {b}] = {v[t, b]!r}"
        )


def build_map(
    spec: GridSpec,
    poses: Float[ArrayLike, "num_scans 3"],
    scans: Float[ArrayLike, "num_scans num_beams"],
    angles: Float[ArrayLike, " num_beams"] | Float[ArrayLike, "num_scans num_beams"],
    params: MappingParams,
    *,
    initial: Float[ArrayLike, "rows cols"] | None = None,
) -> Float[Array, "rows cols"]:
    """Occupancy mapping with known poses: :func:`integrate_scan` over a log in a ``lax.scan``.

    Args:
        spec: the grid (see :func:`spec_from_poses` and :func:`check_extent`).
        poses: sensor pose at each scan, world frame.
        scans: ranges in metres, one row per scan. Concrete (untraced) scans are checked: a NaN,
            infinite or negative range is a ``ValueError`` naming ``scans[t, b]``; traced ones are
            not, and such beams update nothing.
        angles: beam angles in the sensor frame, shared ``(num_beams,)`` or per scan.
        params: the inverse sensor model.
        initial: starting log-odds grid (default zeros of the poses' dtype).

    Returns:
        The ``(rows, cols)`` log-odds grid after all scans.

    Example (several runs): ``jax.vmap(lambda p, z: build_map(spec, p, z, angles, params))(P, Z)``.

    Static arguments: ``spec.resolution``, ``spec.shape``, ``params.usable_range``,
    ``params.step``.
    """
    poses = jnp.asarray(poses)
    if not jnp.issubdtype(poses.dtype, jnp.floating):
        poses = poses.astype(jnp.zeros(()).dtype)
    scans = jnp.asarray(scans)
    angles = jnp.asarray(angles)
    if poses.ndim != 2 or poses.shape[1] != 3:
        raise ValueError(f"poses must have shape (num_scans, 3), got {poses.shape}")
    if scans.ndim != 2 or scans.shape[0] != poses.shape[0]:
        raise ValueError(
            f"scans must have shape (num_scans, num_beams) with num_scans = {poses.shape[0]} "
            f"(one per pose), got {scans.shape}"
        )
    if angles.shape not in ((scans.shape[1],), scans.shape):
        raise ValueError(
            f"angles must have shape ({scans.shape[1]},) or {scans.shape} (one per beam), "
            f"got {angles.shape}"
        )
    _check_scans_concrete(scans)
    grid = jnp.zeros(spec.shape, poses.dtype) if initial is None else _check_grid(initial, spec)
    per_scan = angles.ndim == 2

    def body(g, xs):
        if per_scan:
            p, z, a = xs
        else:
            (p, z), a = xs, angles
        return integrate_scan(g, spec, p, z, a, params), None

    xs = (poses, scans, angles) if per_scan else (poses, scans)
    grid, _ = jax.lax.scan(body, grid, xs)
    return grid


def occupancy_probability(grid_logodds: Float[ArrayLike, "*shape"]) -> Float[Array, "*shape"]:
    """``p = 1 / (1 + exp(-l))``, the occupancy probability of log-odds ``l``."""
    return jax.nn.sigmoid(jnp.asarray(grid_logodds))
