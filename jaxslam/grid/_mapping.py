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
(its own free samples are dropped). Clamping to ``[l_min, l_max]`` is applied per scan, at the
cells the scan touched (cost ``O(beams * K)``, not ``O(rows * cols)``): the hit cells are
clamped to ``[l_min, l_max]``; since ``l_free < 0`` only lowers a cell, the free cells are
clamped below, at ``l_min``. On a grid within ``[l_min, l_max]`` (every grid built here from a
blank one) that is ``clip`` of every touched cell; a free cell of an input grid above ``l_max``
is only lowered by its free updates, not capped.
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
            The signs are checked on concrete values only; the clamping of
            :func:`integrate_scans` relies on ``l_free < 0`` (a traced value is not checked).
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
    pose = _check_pose(pose)
    r = jnp.asarray(range_).astype(pose.dtype)
    a = jnp.asarray(angle).astype(pose.dtype)
    if r.shape != () or a.shape != ():
        raise ValueError(f"range_ and angle must be scalars, got shapes {r.shape} and {a.shape}")
    cells, delta = _beam_updates(spec, pose, r[None], a[None], params)
    return cells[0], delta[0]


def _check_pose(pose) -> Array:
    pose = jnp.asarray(pose)
    if pose.shape != (3,):
        raise ValueError(f"pose must have shape (3,) as (x, y, theta), got {pose.shape}")
    if not jnp.issubdtype(pose.dtype, jnp.floating):
        pose = pose.astype(jnp.zeros(()).dtype)
    return pose


def _beam_updates(
    spec: GridSpec, pose: Array, r: Array, a: Array, params: MappingParams
) -> tuple[Int[Array, "B K+1 2"], Float[Array, "B K+1"]]:
    """:func:`inverse_sensor_model` of ``B`` beams at once (rows: beams)."""
    dtype = pose.dtype
    step, num = _step(spec, params)
    usable = params.usable_range
    valid = jnp.isfinite(r) & (r >= 0)
    r = jnp.where(valid, r, jnp.zeros_like(r))
    hit = valid & (r < params.max_range.astype(dtype)) & (r <= usable)
    free_len = jnp.minimum(r, usable)
    # Beam directions u_b = R(theta) (cos a_b, sin a_b) as a small matrix product of (cos theta,
    # sin theta): the product is materialised once per pose, where cos(theta + a_b) per beam would
    # be fused by XLA:CPU into (and recomputed at) every one of the K samples of the beam.
    ca, sa = jnp.cos(a), jnp.sin(a)
    rot = jnp.stack([jnp.stack([ca, -sa]), jnp.stack([sa, ca])])  # (2 out, 2 in, B)
    cs = jnp.stack([jnp.cos(pose[2]), jnp.sin(pose[2])])
    u = jnp.einsum("i,oib->bo", cs, rot, precision=jax.lax.Precision.HIGHEST)  # (B, 2)
    s = jnp.arange(num, dtype=dtype) * step
    cells = world_to_cell(spec, pose[None, None, :2] + s[None, :, None] * u[:, None, :])
    end = world_to_cell(spec, pose[None, :2] + r[:, None] * u)  # (B, 2)
    repeat = jnp.concatenate(
        [jnp.zeros(r.shape + (1,), bool), jnp.all(cells[:, 1:] == cells[:, :-1], axis=-1)], axis=1
    )
    in_hit_cell = jnp.all(cells == end[:, None, :], axis=-1) & hit[:, None]
    free = (
        valid[:, None]
        & (s[None, :] < free_len[:, None])
        & ~repeat
        & ~in_hit_cell
        & in_bounds(spec, cells)
    )
    occ = hit & in_bounds(spec, end)
    l_free = params.l_free.astype(dtype)
    l_occ = params.l_occ.astype(dtype)
    zero = jnp.zeros((), dtype)
    delta = jnp.concatenate(
        [jnp.where(free, l_free, zero), jnp.where(occ, l_occ, zero)[:, None]], axis=1
    )
    return jnp.concatenate([cells, end[:, None, :]], axis=1), delta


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
    """Add one scan to a log-odds grid: ``l <- clip(l + sum_beams delta, l_min, l_max)`` (for a
    grid within ``[l_min, l_max]``).

    ``delta`` per beam from :func:`inverse_sensor_model` (free to the hit, ``l_occ`` at the hit,
    unknown beyond; no-return beams only clear). Samples outside the grid are dropped, never
    wrapped or clipped onto the border. The result is clamped as after the whole scan, at the
    touched cells only (a cell outside ``[l_min, l_max]`` that the scan does not touch keeps its
    value): to ``[l_min, l_max]`` at the hit cells, and at ``l_min`` at the free cells (a free
    update only lowers a cell: the same as ``clip`` unless the input is above ``l_max`` there;
    see the module docstring).
    This is :func:`integrate_scans` with one map.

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

    Example (one map per particle): ``integrate_scans(grids, spec, poses, ranges, angles,
    params)``; ``jax.vmap(integrate_scan, in_axes=(0, None, 0, None, None, None))`` gives the same
    maps, more slowly on CPU (a batched scatter).

    Static arguments: ``spec.resolution``, ``spec.shape``, ``params.usable_range``,
    ``params.step``; the number of beams is a shape.
    """
    grid = _check_grid(grid_logodds, spec)
    pose = _check_pose(pose)
    return integrate_scans(grid[None], spec, pose[None], ranges, angles, params)[0]


_PASS_SAMPLES = 16384  # ray samples per map and pass of integrate_scans


def integrate_scans(
    grids_logodds: Float[ArrayLike, "num_maps rows cols"],
    spec: GridSpec,
    poses: Float[ArrayLike, "num_maps 3"],
    ranges: Float[ArrayLike, " num_beams"],
    angles: Float[ArrayLike, " num_beams"],
    params: MappingParams,
) -> Float[Array, "num_maps rows cols"]:
    """Add one scan to each of ``num_maps`` log-odds grids, taken at one pose per map (e.g. the
    particles of a grid FastSLAM filter): :func:`integrate_scan` of every map.

    The samples of all beams are laid end to end (beam ``b`` has ``min(K, floor(L_b / step) +
    2)`` of them, ``L_b = min(r_b, usable_range)``) and processed ``16384`` at a time in a
    ``lax.while_loop`` whose trip count depends on the ranges only: a scan of short ranges costs
    a fraction of ``num_beams * K`` samples. Each pass adds its samples to each map in turn with a
    scatter into the flattened ``(num_maps * rows * cols,)`` array, then a scatter-``max`` with
    the same indices clamps those cells at ``l_min``; the hit cells are clamped to ``[l_min,
    l_max]`` at the end.

    Args:
        grids_logodds: ``(num_maps, rows, cols)`` log-odds grids of ``spec``.
        spec: the grid.
        poses: ``(num_maps, 3)`` sensor pose of the scan in each map.
        ranges, angles: the scan (shared by the maps), as in :func:`integrate_scan`.
        params: the inverse sensor model.

    Returns:
        The updated ``(num_maps, rows, cols)`` grids.

    Static arguments: as :func:`integrate_scan`; ``num_maps`` is a shape
    (``num_maps * rows * cols < 2**31``).
    """
    return _integrate_scans(grids_logodds, spec, poses, ranges, angles, params, True)


def _integrate_scans(grids_logodds, spec, poses, ranges, angles, params, active) -> Array:
    """:func:`integrate_scans`; with a false boolean scalar ``active`` the grids are returned
    unchanged at the cost of the setup only (no ``lax.cond``: the pass loops run zero times)."""
    grids = jnp.asarray(grids_logodds)
    if grids.ndim != 3 or grids.shape[1:] != spec.shape:
        raise ValueError(
            f"grids_logodds must have shape (num_maps, {spec.shape[0]}, {spec.shape[1]}) (the "
            f"spec's), got {grids.shape}"
        )
    if not jnp.issubdtype(grids.dtype, jnp.floating):
        raise ValueError(f"grids_logodds must be a floating array, got dtype {grids.dtype}")
    poses = jnp.asarray(poses)
    if not jnp.issubdtype(poses.dtype, jnp.floating):
        poses = poses.astype(jnp.zeros(()).dtype)
    n = grids.shape[0]
    if poses.shape != (n, 3):
        raise ValueError(f"poses must have shape ({n}, 3) (one pose per map), got {poses.shape}")
    ranges = jnp.asarray(ranges)
    angles = jnp.asarray(angles)
    if ranges.ndim != 1 or angles.shape != ranges.shape:
        raise ValueError(
            f"ranges and angles must be 1D of equal length, got {ranges.shape} and {angles.shape}"
        )
    h, w = spec.shape
    cells_total = n * h * w
    if cells_total >= 2**31:
        raise ValueError(
            f"grids_logodds: {n} maps of {h} x {w} cells exceed int32 cell indices (2**31); use "
            f"fewer maps or a coarser grid"
        )
    dtype = poses.dtype
    r = ranges.astype(dtype)
    a = angles.astype(dtype)
    nb = r.shape[0]
    step, num = _step(spec, params)
    usable = params.usable_range
    valid = jnp.isfinite(r) & (r >= 0)
    r = jnp.where(valid, r, jnp.zeros_like(r))
    hit = valid & (r < params.max_range.astype(dtype)) & (r <= usable)
    free_len = jnp.minimum(r, usable)
    # samples per beam: every k with k * step < free_len (one spare against rounding)
    count = jnp.where(
        valid & (free_len > 0),
        jnp.minimum(num, jnp.floor(free_len / step).astype(jnp.int32) + 2),
        0,
    ).astype(jnp.int32)
    ends = jnp.cumsum(count)
    starts = ends - count
    total = ends[-1]
    size = min(_PASS_SAMPLES, nb * num)  # samples per map and pass
    # Per map: cos/sin of the heading through a small matrix product, which XLA:CPU materialises
    # (an elementwise cos would be fused into, and recomputed at, every sample of every pass);
    # per beam: cos/sin of the angle. A sample's direction is R(theta_n) (cos a_b, sin a_b), so
    # the per-sample work is arithmetic on (size,) arrays and the map's scalars, with gathers only
    # of (size,) per-sample beam data shared by all maps.
    cs = jnp.einsum(
        "ni,ij->jn",
        jnp.stack([jnp.cos(poses[:, 2]), jnp.sin(poses[:, 2])], axis=-1),
        jnp.eye(2, dtype=dtype),
        precision=jax.lax.Precision.HIGHEST,
    )
    ct, st = cs[0][:, None], cs[1][:, None]
    px = poses[:, 0][:, None]
    py = poses[:, 1][:, None]
    base = (jnp.arange(n, dtype=jnp.int32) * (h * w))[:, None]  # (n, 1)
    drop = jnp.asarray(cells_total, jnp.int32)
    beam_ca, beam_sa = jnp.cos(a), jnp.sin(a)
    o = spec.origin.astype(dtype)
    res = spec.resolution

    def cell(x, y):
        """``floor((y - o_y) / r), floor((x - o_x) / r)`` as floats (as :func:`world_to_cell`;
        compared as floats, a NaN or infinite point is never inside)."""
        return jnp.floor((y - o[1]) / res), jnp.floor((x - o[0]) / res)

    # hit cells, one per beam and map: (n, B)
    bca, bsa = beam_ca[None, :], beam_sa[None, :]
    ux0, uy0 = ct * bca - st * bsa, st * bca + ct * bsa
    er, ec = cell(px + r[None, :] * ux0, py + r[None, :] * uy0)
    occ = active & hit[None, :] & (er >= 0) & (er < h) & (ec >= 0) & (ec < w)
    end_idx = jnp.where(occ, base + er.astype(jnp.int32) * w + ec.astype(jnp.int32), drop).reshape(
        -1
    )

    def slot_data(p):
        """Per-sample beam data of pass ``p``, shared by all maps: ``(size,)`` arrays."""
        j = p * size + jnp.arange(size, dtype=jnp.int32)
        b = jnp.minimum(
            jnp.searchsorted(ends, j, side="right", method="scan_unrolled"), nb - 1
        ).astype(jnp.int32)
        k = j - starts[b]
        sk = k.astype(dtype) * step
        live = (j < total) & (k < count[b]) & (sk < free_len[b])
        return sk, beam_ca[b], beam_sa[b], r[b], live, hit[b] & live, live & (k > 0)

    def samples(data, i):
        """Flat cell index of the free samples in map ``i`` (``cells_total`` = none): ``(size,)``.

        One map at a time (in a ``fori_loop``): with the map's pose as scalars the arithmetic
        vectorises; on ``(n, 1) x (1, size)`` broadcasts XLA:CPU runs it ~8x slower."""
        sk, ca, sa, rb, live, hit_b, has_prev = data
        c, s_, x0, y0 = (
            jax.lax.dynamic_index_in_dim(v[:, 0], i, 0, False) for v in (ct, st, px, py)
        )
        ux, uy = c * ca - s_ * sa, s_ * ca + c * sa
        cr, cc = cell(x0 + sk * ux, y0 + sk * uy)
        sp = sk - step
        pr, pc = cell(x0 + sp * ux, y0 + sp * uy)
        hr, hc = cell(x0 + rb * ux, y0 + rb * uy)
        repeat = has_prev & (cr == pr) & (cc == pc)
        in_hit = hit_b & (cr == hr) & (cc == hc)
        inside = (cr >= 0) & (cr < h) & (cc >= 0) & (cc < w)
        free = live & inside & ~repeat & ~in_hit
        flat = i * (h * w) + cr.astype(jnp.int32) * w + cc.astype(jnp.int32)
        return jnp.where(free, flat, drop)

    l_free = params.l_free.astype(grids.dtype)
    l_occ = params.l_occ.astype(grids.dtype)
    passes = jnp.where(active, (total + size - 1) // size, 0)
    flat = grids.reshape(-1)
    flat = flat.at[end_idx].add(jnp.full(end_idx.shape, l_occ), mode="drop")
    lo, hi = params.l_min.astype(grids.dtype), params.l_max.astype(grids.dtype)

    def add_one(data, i, g):
        # l_free < 0: a free update only lowers a cell, and max(max(x + l, lo) + l, lo) =
        # max(x + 2 l, lo), so clamping below right after each map's pass equals one clamp after
        # the whole scan; the same indices serve both scatters (no read of the map, no second
        # pass over the samples).
        idx = samples(data, i)
        g = g.at[idx].add(jnp.full((size,), l_free), mode="drop")
        return g.at[idx].max(jnp.full((size,), lo), mode="drop")

    def clamp_at(g, idx):
        vals = g.at[idx].get(mode="clip")  # dropped indices (cells_total) read some cell
        return g.at[idx].set(jnp.clip(vals, lo, hi), mode="drop")

    # Each pass uses beam data gathered by the previous pass (a loop-carried array: gathered in
    # the same iteration, XLA:CPU fuses the gathers into the index arithmetic, which then does
    # not vectorise).
    def loop(update, g):
        def body(carry):
            p, g, data = carry
            g = jax.lax.fori_loop(0, n, lambda i, g: update(data, i, g), g)
            return p + 1, g, slot_data(p + 1)

        init = (jnp.int32(0), g, slot_data(jnp.int32(0)))
        return jax.lax.while_loop(lambda c: c[0] < passes, body, init)[1]

    flat = loop(add_one, flat)
    flat = clamp_at(flat, end_idx)  # the hit cells (l_occ added): to [l_min, l_max]
    return flat.reshape(grids.shape)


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
