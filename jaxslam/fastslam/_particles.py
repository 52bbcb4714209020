"""The particle set of grid FastSLAM: poses, log-weights, one log-odds grid and path per particle.

Memory layout. Every particle owns a dense log-odds grid, stacked as ``grids[(N, H, W)]``: the
particle axis is an array axis, so matching and weighting are one ``jax.vmap``, mapping is one
:func:`jaxslam.grid.integrate_scans` and resampling copies the replaced maps in place. The cost is
``N * H * W * itemsize`` bytes: 30 particles of a 40 m x 40 m map at 5 cm (800 x 800 cells) in
float32 are ``30 * 640 000 * 4 = 76.8 MB`` (twice that in float64; one more copy when
:func:`jaxslam.fastslam.run` starts, unless its input is donated with ``donate=True``).
Tree-shared maps (DP-SLAM, GMapping's reference-counted nodes) save memory but need pointer
chasing that XLA cannot vectorise; at the sizes of the Intel log (30-100 particles) the dense
stack fits a laptop and a GPU comfortably, and beyond that one lowers the resolution or the
particle count. Resampling copies a replaced map only inside ``extent``, the box of cells
that mapping has written so far (Intel's whole log: about a third of the grid its odometry
needs).

Trajectories are stored in full, ``trajectories[(N, T, 3)]`` with ``T`` the number of scans, and
are gathered together with the grids on resampling (``T * 3 * itemsize`` bytes a particle: 65 kB
for the 2726 scans of Intel in float64, negligible next to the grid), which is simpler than an
ancestry table and gives each particle its whole path at every step.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float, Int

from ..grid import GridSpec


class ParticleSet(eqx.Module):
    """The state of grid FastSLAM (arrays only; see the module docstring for the memory layout).

    Attributes:
        poses: ``(N, 3)`` current pose ``(x, y, theta)`` of each particle, world frame.
        log_weights: ``(N,)`` normalised log-weights, ``logsumexp(log_weights) = 0``.
        grids: ``(N, H, W)`` log-odds occupancy grid of each particle (``grid[row, col]`` as in
            :class:`jaxslam.grid.GridSpec`; 0 = unknown).
        trajectories: ``(N, T, 3)`` the pose of each particle at each of the ``T`` scans (rows
            ``>= step_index`` are not written yet and hold the initial pose).
        step_index: number of scans processed so far (int32 scalar).
        num_resamples: how many times the set was resampled (int32 scalar).
        motion_since_update: ``(2,)`` odometry travelled and turned (summed ``|(dx, dy)|`` in m
            and ``|dθ|`` in rad) since the last scan that was matched and mapped (see
            ``FastSlamParams.update_distance``); zeros at the start.
        extent: ``(4,)`` int32 ``(r0, r1, c0, c1)``: every grid is 0 outside rows ``r0:r1`` and
            columns ``c0:c1`` (the cells that mapping has written to, grown by every mapped
            scan; empty, ``r0 >= r1``, for blank maps). Resampling copies only this part of a
            map (outside ``vmap``). A set built by hand with non-blank grids must say so:
            ``(0, H, 0, W)`` (also after ``eqx.tree_at`` on ``grids``).
    """

    poses: Float[Array, "num_particles 3"]
    log_weights: Float[Array, " num_particles"]
    grids: Float[Array, "num_particles rows cols"]
    trajectories: Float[Array, "num_particles num_scans 3"]
    step_index: Int[Array, ""]
    num_resamples: Int[Array, ""]
    motion_since_update: Float[Array, "2"]
    extent: Int[Array, "4"]

    def __check_init__(self):
        if jnp.shape(self.extent) != (4,):
            raise ValueError(
                "extent must have shape (4,) as (r0, r1, c0, c1), the rows and columns outside "
                f"which every grid is 0 ((0, H, 0, W) for any maps), got {jnp.shape(self.extent)}"
            )

    @property
    def num_particles(self) -> int:
        return self.poses.shape[0]


def init_particles(
    num_particles: int,
    pose0: Float[ArrayLike, "3"],
    spec: GridSpec,
    num_scans: int,
) -> ParticleSet:
    """``num_particles`` identical particles at ``pose0`` with empty maps and uniform weights.

    Args:
        num_particles: ``N >= 1`` (static: a shape).
        pose0: the start pose ``(x, y, theta)``, world frame; its floating dtype is the dtype of the
            whole set (an integer pose is cast to JAX's default float).
        spec: the grid every particle maps into (its shape is the ``(H, W)`` of ``grids``).
        num_scans: ``T >= 1``, the number of scans the trajectories will hold (static: a shape).

    Static arguments: ``num_particles``, ``spec.shape``, ``num_scans``.
    """
    if not isinstance(num_particles, int) or isinstance(num_particles, bool) or num_particles < 1:
        raise ValueError(f"num_particles must be an int >= 1, got {num_particles!r}")
    if not isinstance(num_scans, int) or isinstance(num_scans, bool) or num_scans < 1:
        raise ValueError(f"num_scans must be an int >= 1, got {num_scans!r}")
    pose0 = jnp.asarray(pose0)
    if pose0.shape != (3,):
        raise ValueError(f"pose0 must have shape (3,) as (x, y, theta), got {pose0.shape}")
    if not jnp.issubdtype(pose0.dtype, jnp.floating):
        pose0 = pose0.astype(jnp.zeros(()).dtype)
    dtype = pose0.dtype
    n = num_particles
    return ParticleSet(
        poses=jnp.broadcast_to(pose0, (n, 3)),
        log_weights=jnp.full((n,), -jnp.log(jnp.asarray(float(n), dtype))),
        grids=jnp.zeros((n, *spec.shape), dtype),
        trajectories=jnp.broadcast_to(pose0, (n, num_scans, 3)),
        step_index=jnp.zeros((), jnp.int32),
        num_resamples=jnp.zeros((), jnp.int32),
        motion_since_update=jnp.zeros((2,), dtype),
        extent=blank_extent(spec.shape),
    )


def blank_extent(shape: tuple[int, int]) -> Int[Array, "4"]:
    """The empty :attr:`ParticleSet.extent` of blank ``(H, W)`` maps: ``(H, 0, W, 0)``."""
    h, w = shape
    return jnp.asarray([h, 0, w, 0], jnp.int32)


def normalize_log_weights(log_weights: Float[ArrayLike, " n"]) -> Float[Array, " n"]:
    """``log w_i - logsumexp(log w)``, so that ``sum_i w_i = 1`` (no overflow for huge scores)."""
    lw = jnp.asarray(log_weights)
    return lw - jax.nn.logsumexp(lw)


def effective_sample_size(log_weights: Float[ArrayLike, " n"]) -> Float[Array, ""]:
    """``N_eff = 1 / sum_i w_i²`` of the normalised weights ``w = softmax(log_weights)``.

    ``N_eff = N`` for uniform weights and ``1`` when one particle holds all the weight. Computed in
    the log domain: ``N_eff = exp(-logsumexp(2 (log w - logsumexp(log w))))``.
    """
    lw = normalize_log_weights(log_weights)
    return jnp.exp(-jax.nn.logsumexp(2 * lw))


def best_particle(
    particles: ParticleSet,
) -> tuple[Float[Array, "rows cols"], Float[Array, "num_scans 3"], Int[Array, ""]]:
    """The map, trajectory and index of the particle with the largest weight (the output of
    FastSLAM). Ties go to the lowest index.
    """
    i = jnp.argmax(particles.log_weights)
    return particles.grids[i], particles.trajectories[i], i.astype(jnp.int32)
