"""Grid FastSLAM (Rao-Blackwellised particle filter): proposal, weighting, mapping, resampling.

One step per laser scan (GMapping's loop, Grisetti et al. 2007):

1. sample ``x_i' = x_i ⊕ (u + w_i)``, ``w_i ~ N(0, Q)`` (:func:`jaxslam.models.odometry_motion`);
2. improved proposal (``num_iterations > 0``): refine ``x_i'`` by hill climbing on the likelihood
   field of the scan against particle ``i``'s own map (:func:`match_scan`); with
   ``num_iterations = 0`` the plain odometry proposal is kept;
3. weight ``log w_i += likelihood_scale * log p(z | x_i', m_i)`` (likelihood field), normalise with
   ``logsumexp``;
4. map: :func:`jaxslam.grid.integrate_scans` of the scan into every ``m_i`` at its ``x_i'``;
5. systematic resampling when ``N_eff < N/2`` (:func:`resample`).

GMapping's options (Grisetti et al. 2007 and its code): ``scorer="kernel"`` scores a scan by the
nearest occupied cell in a small kernel around each endpoint on the particle's raw grid
(:func:`kernel_score`, no distance map); ``motion_noise`` makes the sampling noise proportional to
the motion; ``update_distance``/``update_angle`` run steps 2-5 only after enough motion (the other
scans only move the particles, and with ``match_between_updates`` also match them against their
unchanged maps), which is what keeps the number of map updates and resamplings - and so the
particle depletion before a loop closes - low on a log with ~0.2 m between scans.

Distance maps. Steps 2-3 need the distance map of each particle's map. A full
:func:`jaxslam.grid.distance_transform` of every particle's map per scan costs
``O(N H W m)``; instead each step transforms only a **local window** around the sampled pose,
``(2 h + 1)²`` cells with ``h = ceil((match_range + max_distance) / r) + 1``, cut out of the
particle's grid with ``lax.dynamic_slice`` (shifted to stay inside the grid). The window's
transform equals the full one at every cell at least ``max_distance`` inside the window's border
(or anywhere next to a border the window shares with the grid), because every obstacle within
the cap of such a cell lies in the window. The endpoint of a beam of range ``<= match_range``
from the window's centre lies ``max_distance + 1`` cell inside (less the hill climber's motion),
so matching reads exact distances. Beams longer than ``match_range`` are left out of
matching and weighting (they still map up to ``mapping.usable_range``).
"""

from __future__ import annotations

import functools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from .. import geometry, grid, models
from .._linalg import psd_factor
from .._types import PRNGKey
from ..grid._mapping import _integrate_scans
from ..sim._checks import check_static_int, check_value, concrete
from ._kernel import _kernel_score
from ._particles import ParticleSet, best_particle, effective_sample_size, normalize_log_weights
from ._resample import _resample_if


def _arr(x) -> Array:
    a = jnp.asarray(x)
    if not jnp.issubdtype(a.dtype, jnp.floating):
        a = a.astype(jnp.zeros(()).dtype)
    return a


class FastSlamParams(eqx.Module):
    """Configuration of :func:`step` and :func:`run` (metres, radians).

    Attributes:
        spec: the grid every particle maps into (static shape and resolution).
        angles: ``(num_beams,)`` beam angles in the sensor frame.
        odometry_cov: ``(3, 3)`` covariance ``Q`` of the noise on an odometry increment
            ``(dx, dy, dtheta)``, positive semi-definite (zero = exact odometry).
        mapping: the inverse sensor model (:class:`jaxslam.grid.MappingParams`).
        likelihood: the likelihood-field model; its ``max_distance`` is replaced by
            :attr:`max_distance`.
        match_step: ``(3,)`` first hill-climbing step in ``(x, y, theta)``; halved after every
            iteration that finds no better neighbour.
        likelihood_scale: factor on the log-likelihood in the weight update (``1`` = the plain
            filter; ``< 1`` tempers the over-confident independent-beam likelihood, as
            GMapping's ``lskip``/``ogain`` do).
        occupied_threshold: a cell is an obstacle of the distance map when its log-odds is
            ``> occupied_threshold``.
        num_iterations: static number of hill-climbing iterations (``0`` = odometry proposal);
            with ``match_refinements`` the most iterations.
        match_refinements: static; ``None`` (default): always ``num_iterations`` iterations.
            An int ``R``: GMapping's stop (its ``iterations`` parameter, default 5): the climb
            ends at the first iteration without a better neighbour once the step has been
            halved ``R`` times, i.e. after ``R + 1`` iterations without a move (or after
            ``num_iterations``). Under ``vmap`` the loop runs until every particle has stopped.
        match_range: static; beams with ``range <= match_range`` are used for matching and
            weighting, and it sets the local distance window.
        max_distance: static cap of the distance map (and the distance of endpoints off it), m.
        resample_threshold: static; resample when ``N_eff < resample_threshold * N``.
        scorer: static, how a scan is scored against a particle's map: ``"field"`` (the
            likelihood field of a local distance map, :func:`local_distance_map`) or
            ``"kernel"`` (GMapping's nearest occupied cell in a small kernel on the raw grid,
            :func:`kernel_score`: no distance transform; the hill climber maximises ``s``, the
            weight uses ``l``).
        kernel_size: static ``k`` of the ``"kernel"`` scorer (a ``(2k + 1)²`` search).
        match_sigma, likelihood_sigma, null_likelihood: ``σ``, ``σ_l`` (m²) and ``ν`` of the
            ``"kernel"`` scorer (GMapping's ``sigma`` 0.05, ``lsigma`` 0.075, -0.5).
        motion_noise: ``(4,)`` GMapping's motion-proportional noise ``(srr, srt, str, stt)``:
            the increment ``u = (dx, dy, dθ)`` gets independent Gaussian noise with standard
            deviations ``σ_x = srr |dx| + str |dθ| + 0.3 srr |dy|``, ``σ_y = srr |dy| + str |dθ|
            + 0.3 srr |dx|``, ``σ_θ = stt |dθ| + srt |(dx, dy)|`` (``MotionModel::drawFromMotion``),
            added to the constant ``odometry_cov`` noise. Default zeros.
        update_distance, update_angle: static (m, rad). The scan is matched, weighted and mapped
            only when the odometry travelled ``>= update_distance`` or turned ``>=
            update_angle`` (summed ``|(dx, dy)|`` and ``|dθ|``) since the last such update, or at
            the first scan (GMapping's ``linearUpdate``/``angularUpdate``); other scans only
            move the particles with the motion model and record their poses. ``0`` and ``0``
            (default): every scan.
        match_between_updates: static; with update gating, also scan-match the particles at
            the scans in between (against their unchanged maps; no weighting, mapping or
            resampling there), so that every recorded pose is a matched one.
        score_correction: static; at resampling, give each new particle the log-weight
            ``-log N + ℓ_a - stop_gradient(ℓ_a)`` (``ℓ_a`` its ancestor's normalised
            log-weight; Ścibior & Wood 2021) instead of ``-log N``. The values are the same
            (the added term is exactly 0); only gradients differ: with it, ``jax.grad`` of
            ``log Ẑ`` includes the score of the ancestor choices (see
            :func:`jaxslam.fitting.fastslam_log_likelihood`). Default True.

    Static fields: ``spec``'s shape and resolution, ``num_iterations``,
    ``match_refinements``, ``match_range``,
    ``max_distance``, ``resample_threshold``, ``scorer``, ``kernel_size``,
    ``update_distance``, ``update_angle``, ``match_between_updates``, ``score_correction``
    (and ``mapping``'s static fields).
    """

    spec: grid.GridSpec
    angles: Float[Array, " num_beams"] = eqx.field(converter=_arr)
    odometry_cov: Float[Array, "3 3"] = eqx.field(converter=_arr)
    mapping: grid.MappingParams = eqx.field(default_factory=grid.MappingParams)
    likelihood: grid.LikelihoodFieldParams = eqx.field(default_factory=grid.LikelihoodFieldParams)
    match_step: Float[Array, "3"] = eqx.field(converter=_arr, default=(0.1, 0.1, 0.05))
    likelihood_scale: Float[Array, ""] = eqx.field(converter=_arr, default=1.0)
    occupied_threshold: Float[Array, ""] = eqx.field(converter=_arr, default=0.0)
    num_iterations: int = eqx.field(static=True, default=10)
    match_refinements: int | None = eqx.field(static=True, default=None)
    match_range: float = eqx.field(static=True, converter=float, default=8.0)
    max_distance: float = eqx.field(static=True, converter=float, default=1.0)
    resample_threshold: float = eqx.field(static=True, converter=float, default=0.5)
    scorer: str = eqx.field(static=True, default="field")
    kernel_size: int = eqx.field(static=True, default=1)
    match_sigma: Float[Array, ""] = eqx.field(converter=_arr, default=0.05)
    likelihood_sigma: Float[Array, ""] = eqx.field(converter=_arr, default=0.075)
    null_likelihood: Float[Array, ""] = eqx.field(converter=_arr, default=-0.5)
    motion_noise: Float[Array, "4"] = eqx.field(converter=_arr, default=(0.0, 0.0, 0.0, 0.0))
    update_distance: float = eqx.field(static=True, converter=float, default=0.0)
    update_angle: float = eqx.field(static=True, converter=float, default=0.0)
    match_between_updates: bool = eqx.field(static=True, default=False)
    score_correction: bool = eqx.field(static=True, default=True)

    def __check_init__(self):
        if self.angles.ndim != 1 or self.angles.shape[0] < 1:
            raise ValueError(f"angles must be 1D (num_beams,), got shape {self.angles.shape}")
        if self.odometry_cov.shape != (3, 3):
            raise ValueError(f"odometry_cov must have shape (3, 3), got {self.odometry_cov.shape}")
        if self.match_step.shape != (3,):
            raise ValueError(
                f"match_step must have shape (3,) as (x, y, theta), got {self.match_step.shape}"
            )
        check_value("angles", self.angles, np.isfinite, "finite")
        check_value(
            "odometry_cov",
            self.odometry_cov,
            lambda q: (
                np.all(np.isfinite(q))
                and np.allclose(q, q.T, atol=1e-12)
                and np.linalg.eigvalsh(0.5 * (q + q.T)).min() >= -1e-12 * max(1.0, np.abs(q).max())
            ),
            "a finite symmetric positive semi-definite (3, 3) matrix",
        )
        check_value("match_step", self.match_step, lambda s: np.all(s > 0), "> 0")
        check_value("likelihood_scale", self.likelihood_scale, lambda s: s >= 0, ">= 0")
        check_static_int("num_iterations", self.num_iterations, 0, "the loop's length")
        _check_refinements("match_refinements", self.match_refinements)
        for name in ("match_range", "max_distance"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive finite number, got {v}")
        if not 0.0 <= self.resample_threshold <= 1.0:
            raise ValueError(f"resample_threshold must be in [0, 1], got {self.resample_threshold}")
        if self.scorer not in ("field", "kernel"):
            raise ValueError(f"scorer must be 'field' or 'kernel', got {self.scorer!r}")
        check_static_int("kernel_size", self.kernel_size, 0)
        if self.motion_noise.shape != (4,):
            raise ValueError(
                "motion_noise must have shape (4,) as (srr, srt, str, stt), "
                f"got {self.motion_noise.shape}"
            )
        check_value("motion_noise", self.motion_noise, lambda v: np.all(v >= 0), ">= 0")
        check_value("match_sigma", self.match_sigma, lambda v: v > 0, "> 0")
        check_value("likelihood_sigma", self.likelihood_sigma, lambda v: v > 0, "> 0")
        for name in ("update_distance", "update_angle"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {v}")


class StepInfo(eqx.Module):
    """Diagnostics of one :func:`step` (arrays only).

    Attributes:
        n_eff: effective sample size after weighting, before resampling.
        resampled: whether the set was resampled.
        log_likelihood: ``(N,)`` ``log p(z | x_i', m_i)`` of each particle's final pose.
        hits_outside: ``(N,)`` returns of the scan whose endpoint from ``x_i'`` is off the grid
            (lost by the mapping: the grid is too small; 0 on scans that were not mapped).
        updated: whether the scan was matched, weighted and mapped (see
            ``FastSlamParams.update_distance``); on other scans ``log_likelihood`` and
            ``log_evidence`` are 0.
        log_evidence: ``log Σ_i W_i exp(λ log p(z | x_i', m_i))`` with ``W`` the normalised
            input weights and ``λ = likelihood_scale``: this scan's increment of the filter's
            log-evidence estimate ``log Ẑ`` (summed over scans it is the log marginal likelihood
            of the scans that :func:`jaxslam.fitting.fastslam_log_likelihood` differentiates).
    """

    n_eff: Float[Array, ""]
    resampled: Bool[Array, ""]
    log_likelihood: Float[Array, " num_particles"]
    log_evidence: Float[Array, ""]
    hits_outside: Int[Array, " num_particles"]
    updated: Bool[Array, ""]


class FastSlamResult(eqx.Module):
    """The output of :func:`run` (arrays only, so a plain ``jax.jit`` can return it).

    Attributes:
        particles: the final particle set.
        map: ``(H, W)`` log-odds grid of the best (highest-weight) final particle.
        trajectory: ``(T, 3)`` that particle's path, one pose per scan.
        best_index: its index.
        n_eff: ``(T,)`` effective sample size at each scan before resampling.
        resampled: ``(T,)`` whether each scan resampled.
        hits_outside: ``(T,)`` the largest number, over the particles, of beam endpoints that
            would be mapped as occupied (a return within ``mapping.usable_range``) but fall
            outside the grid at each scan (they are dropped by the mapping).
        fits: ``all(hits_outside == 0)``: no obstacle was lost off the map's border.
        updated: ``(T,)`` whether each scan was matched, weighted and mapped.
        log_evidence: ``(T,)`` each scan's :attr:`StepInfo.log_evidence`; the sum is the
            filter's estimate ``log Ẑ`` of ``log p(z_{1:T} | u_{1:T})``.
    """

    particles: ParticleSet
    map: Float[Array, "rows cols"]
    trajectory: Float[Array, "num_scans 3"]
    best_index: Int[Array, ""]
    n_eff: Float[Array, " num_scans"]
    resampled: Bool[Array, " num_scans"]
    hits_outside: Int[Array, " num_scans"]
    fits: Bool[Array, ""]
    updated: Bool[Array, " num_scans"]
    log_evidence: Float[Array, " num_scans"]


def _hits_outside(
    spec: grid.GridSpec, pose: Array, z: Array, angles: Array, mapping: grid.MappingParams
) -> Array:
    """Number of returns of the scan (mapped as occupied) whose endpoint is off the grid."""
    hit = jnp.isfinite(z) & (z >= 0) & (z < mapping.max_range.astype(z.dtype))
    hit = hit & (z <= mapping.usable_range)
    r = jnp.where(hit, z, jnp.zeros_like(z))
    phi = pose[2] + angles
    e = pose[None, :2] + r[:, None] * jnp.stack([jnp.cos(phi), jnp.sin(phi)], axis=-1)
    out = hit & ~grid.in_bounds(spec, grid.world_to_cell(spec, e))
    return jnp.sum(out.astype(jnp.int32))


def _mapped_extent(
    spec: grid.GridSpec, poses: Array, z: Array, angles: Array, mapping: grid.MappingParams
) -> Array:
    """``(r0, r1, c0, c1)`` bounding the cells that :func:`jaxslam.grid.integrate_scans` of the
    scan ``z`` writes into the maps at ``poses`` (clipped to the grid; empty when it writes none).

    Mapping writes only cells of points on the segments from a pose to ``pose + l_b u_b``,
    ``l_b = min(z_b, usable_range)`` (free samples and the hit cell). The cell of a point is
    ``floor`` of its coordinates, monotone along a segment, so the cells of both ends bound
    them; one cell of margin on each side absorbs rounding of the endpoint's arithmetic."""
    h, w = spec.shape
    dtype = poses.dtype
    valid = jnp.isfinite(z) & (z >= 0)  # (a range of 0 is a hit in the pose's own cell)
    length = jnp.where(valid, jnp.minimum(z, mapping.usable_range), 0.0)
    phi = poses[:, 2:3] + angles[None, :]
    ex = poses[:, 0:1] + length[None, :] * jnp.cos(phi)
    ey = poses[:, 1:2] + length[None, :] * jnp.sin(phi)
    o = spec.origin.astype(dtype)
    cols = jnp.floor((jnp.concatenate([ex, poses[:, 0:1]], axis=1) - o[0]) / spec.resolution)
    rows = jnp.floor((jnp.concatenate([ey, poses[:, 1:2]], axis=1) - o[1]) / spec.resolution)
    keep = jnp.concatenate([jnp.broadcast_to(valid, ex.shape), jnp.ones_like(ex[:, :1], bool)], 1)
    keep = keep & jnp.isfinite(rows) & jnp.isfinite(cols)
    big = jnp.asarray(4.0 * (h + w) + 8.0, dtype)  # far off the grid, still an exact int32
    lo_r = jnp.min(jnp.where(keep, jnp.clip(rows, -big, big), big)) - 1
    hi_r = jnp.max(jnp.where(keep, jnp.clip(rows, -big, big), -big)) + 2
    lo_c = jnp.min(jnp.where(keep, jnp.clip(cols, -big, big), big)) - 1
    hi_c = jnp.max(jnp.where(keep, jnp.clip(cols, -big, big), -big)) + 2
    ext = jnp.stack([jnp.clip(lo_r, 0, h), jnp.clip(hi_r, 0, h), jnp.clip(lo_c, 0, w),
                     jnp.clip(hi_c, 0, w)]).astype(jnp.int32)  # fmt: skip
    return jnp.where(jnp.any(valid), ext, jnp.asarray([h, 0, w, 0], jnp.int32))


def _union_extent(a: Array, b: Array) -> Array:
    return jnp.stack([jnp.minimum(a[0], b[0]), jnp.maximum(a[1], b[1]),
                      jnp.minimum(a[2], b[2]), jnp.maximum(a[3], b[3])])  # fmt: skip


def match_scan(
    dist_map: Float[ArrayLike, "rows cols"],
    spec: grid.GridSpec,
    pose: Float[ArrayLike, "3"],
    ranges: Float[ArrayLike, " num_beams"],
    angles: Float[ArrayLike, " num_beams"],
    params: grid.LikelihoodFieldParams,
    *,
    step: Float[ArrayLike, "3"],
    num_iterations: int,
    refinements: int | None = None,
) -> tuple[Float[Array, "3"], Float[Array, ""]]:
    """Scan matching by hill climbing on the likelihood field.

    ``s(x) = likelihood_field_log_prob(D, spec, x, z, a, params)``. Each iteration evaluates the
    current pose and its six neighbours ``x ± δ_k e_k`` (``k`` = x, y, theta) and moves to the best
    one if it raises ``s``; otherwise ``δ <- δ / 2`` (GMapping's ``ScanMatcher::optimize``). The
    result never scores below the start: ``s(x*) >= s(x0)``. Derivative-free, so it does not need
    the piecewise-bilinear field to be smooth. The moves are discrete (an argmax); derivatives
    are those of ``x* = x0 + c ⊙ step`` and ``s(x*)`` with the moves held fixed.

    Args:
        dist_map: distance map of the grid ``spec`` (:func:`jaxslam.grid.distance_transform`).
        spec: its grid.
        pose: start pose ``(x, y, theta)``, world frame.
        ranges: ranges in metres (non-finite ones are ignored).
        angles: beam angles, sensor frame.
        params: the likelihood field model.
        step: ``(3,)`` first step ``(δx, δy, δθ)``, metres and radians.
        num_iterations: static number of iterations (``0`` returns the start pose); with
            ``refinements``, the most iterations.
        refinements: static; ``None``: exactly ``num_iterations`` iterations. An int ``R``:
            GMapping's stop, after the first iteration without a move once ``δ`` has been
            halved ``R`` times (``R + 1`` iterations without a move). The moves are those of
            the ``None`` loop until it stops (see :attr:`FastSlamParams.match_refinements`).

    Returns:
        ``(pose, score)``: the matched pose (theta wrapped) and ``s`` there.

    Example (one map per particle): ``jax.vmap(lambda D, x: match_scan(D, spec, x, z, a, lf,
    step=s, num_iterations=10))(dist_maps, poses)``.

    Static arguments: ``num_iterations``, ``refinements``, ``spec.resolution``, ``spec.shape``.
    """
    pose = jnp.asarray(pose)
    if pose.shape != (3,):
        raise ValueError(f"pose must have shape (3,) as (x, y, theta), got {pose.shape}")
    if not jnp.issubdtype(pose.dtype, jnp.floating):
        pose = pose.astype(jnp.zeros(()).dtype)
    dtype = pose.dtype
    step = jnp.asarray(step).astype(dtype)
    if step.shape != (3,):
        raise ValueError(f"step must have shape (3,), got {step.shape}")
    num_iterations = check_static_int("num_iterations", num_iterations, 0, "the loop's length")
    _check_refinements("refinements", refinements)
    D = jnp.asarray(dist_map).astype(dtype)
    score_fn = lambda x: grid.likelihood_field_log_prob(D, spec, x, ranges, angles, params)
    return _hill_climb(score_fn, pose, step, num_iterations, refinements)


def _check_refinements(name: str, value) -> None:
    ok = value is None or (isinstance(value, int) and not isinstance(value, bool) and value >= 0)
    if not ok:
        raise ValueError(f"{name} must be None or an int >= 0, got {value!r}")


def _hill_climb(
    score_fn, pose: Array, step: Array, num_iterations: int, refinements: int | None = None
) -> tuple[Array, Array]:
    """Hill climbing of ``score_fn`` over the 6 axis neighbours (see :func:`match_scan`):
    ``num_iterations`` iterations, or with ``refinements`` GMapping's stop
    (``ScanMatcher::optimize``): iterate until an iteration finds no better neighbour after the
    step has been halved ``refinements`` times (so ``refinements + 1`` iterations without a
    move in all), or after ``num_iterations`` (``None``: the stop never fires first).

    A ``lax.while_loop`` (under ``vmap`` it runs until every member stops). It carries no
    tangents: the moves are decided on ``stop_gradient`` scores, and the result is rebuilt with
    the derivatives of the moves made (given the comparisons, the output is ``pose + c ⊙ step``
    for the accumulated multiples ``c`` of the first step, and the score is ``score_fn``
    there), so ``jax.grad``, ``jax.jvp`` and ``vmap`` all go through it, and reverse mode
    stores nothing per iteration."""
    if refinements is None:
        refinements = num_iterations  # misses <= iterations < num_iterations: never stops early
    dtype = pose.dtype
    step = step.astype(dtype)
    sg = jax.lax.stop_gradient
    eye = jnp.eye(3, dtype=dtype)
    moves = jnp.concatenate([eye, -eye], axis=0)  # (6, 3) unit moves
    x0, d0 = sg(pose), sg(step)
    zero = jnp.zeros((), jnp.int32)

    def cond(carry):
        _, _, _, _, it, misses = carry
        return (it < num_iterations) & (misses <= refinements)

    def body(carry):
        x, s, coef, scale, it, misses = carry
        cands = x[None, :] + moves * (scale * d0)[None, :]
        scores = sg(jax.vmap(score_fn)(cands))
        k = jnp.argmax(scores)
        better = scores[k] > s
        x = jnp.where(better, cands[k], x)
        s = jnp.where(better, scores[k], s)
        coef = jnp.where(better, coef + scale * moves[k], coef)
        scale = jnp.where(better, scale, 0.5 * scale)
        return x, s, coef, scale, it + 1, misses + (~better).astype(jnp.int32)

    init = (x0, sg(score_fn(x0)), jnp.zeros((3,), dtype), jnp.ones((), dtype), zero, zero)
    x, s, coef, _, _, _ = jax.lax.while_loop(cond, body, init)
    coef = sg(coef)
    # Values of the loop, derivatives of pose + coef ⊙ step and of score_fn at the result (a
    # non-finite value is passed on as it is, not turned into NaN by inf - inf).
    lin = pose + coef * step
    x = x + jnp.where(jnp.isfinite(lin), lin - sg(lin), jnp.zeros_like(lin))
    s_at = score_fn(x)
    s = s + jnp.where(jnp.isfinite(s_at), s_at - sg(s_at), jnp.zeros_like(s_at))
    return x.at[2].set(geometry.wrap_angle(x[2])), s


def _window(spec: grid.GridSpec, params: FastSlamParams) -> tuple[int, int, int]:
    r = spec.resolution
    h = int(math.ceil((params.match_range + params.max_distance) / r)) + 1
    return h, min(2 * h + 1, spec.shape[0]), min(2 * h + 1, spec.shape[1])


def local_distance_map(
    grid_logodds: Float[ArrayLike, "rows cols"],
    pose: Float[ArrayLike, "3"],
    params: FastSlamParams,
) -> tuple[Float[Array, "wrows wcols"], grid.GridSpec]:
    """The distance map of a window of the grid around ``pose`` and the window's :class:`GridSpec`.

    The window has ``min(2 h + 1, H) x min(2 h + 1, W)`` cells, ``h = ceil((match_range +
    max_distance) / r) + 1``, centred on the pose's cell and shifted to stay inside the grid;
    obstacles are cells with log-odds ``> occupied_threshold``.

    Static arguments: those of :class:`FastSlamParams`.
    """
    spec = params.spec
    g = jnp.asarray(grid_logodds)
    pose = jnp.asarray(pose)
    h, wh, ww = _window(spec, params)
    H, W = spec.shape
    cell = grid.world_to_cell(spec, pose[:2])
    r0 = jnp.clip(cell[0] - h, 0, H - wh)
    c0 = jnp.clip(cell[1] - h, 0, W - ww)
    sub = jax.lax.dynamic_slice(g, (r0, c0), (wh, ww))
    occ = sub > params.occupied_threshold.astype(sub.dtype)
    D = grid.distance_transform(
        occ, resolution=spec.resolution, max_distance=params.max_distance, dtype=g.dtype
    )
    corner = jnp.stack([c0, r0]).astype(g.dtype) * spec.resolution
    local = grid.GridSpec(
        origin=spec.origin.astype(g.dtype) + corner, resolution=spec.resolution, shape=(wh, ww)
    )
    return D, local


def step(
    particles: ParticleSet,
    odometry_increment: Float[ArrayLike, "3"],
    scan: Float[ArrayLike, " num_beams"],
    *,
    key: PRNGKey,
    params: FastSlamParams,
) -> tuple[ParticleSet, StepInfo]:
    """One grid-FastSLAM update with the odometry increment ``u`` that ends at the scan ``z``.

    ``x_i' = match(x_i ⊕ (u + w_i))``, ``w_i ~ N(0, Q + diag(σ(u))²)`` (``σ(u)`` from
    ``params.motion_noise``); ``log w_i <- log w_i + λ log p(z | x_i', m_i)`` then normalised;
    ``m_i <- integrate(m_i, x_i', z)``; trajectory row ``step_index`` ``<- x_i'``; resample when
    ``N_eff < threshold N``. With update gating (``params.update_distance``/``update_angle``)
    a scan before enough motion only sets ``x_i' = x_i ⊕ (u + w_i)`` (matched against the
    unchanged map with ``match_between_updates``) and records it; the gate is no ``lax.cond``
    (which would copy the maps) but the mapping and resampling loops running zero times.
    See the module docstring for the local distance maps. A concrete ``step_index`` past the
    last trajectory row is a ``ValueError``; under ``jit`` such a row write is dropped (``run``
    checks the row count before it starts).

    Args:
        particles: the set (from :func:`init_particles` or a previous step).
        odometry_increment: ``u = (dx, dy, dtheta)`` in the robot frame, the motion since the
            previous scan (e.g. ``geometry.between`` of raw odometry poses).
        scan: ranges in metres, one per beam of ``params.angles`` (non-finite or negative ranges
            are ignored; readings ``>= mapping.max_range`` are no-returns).
        key: PRNG key (motion noise and resampling).
        params: the configuration.

    Returns:
        ``(particles, info)``.

    The particle axis is vmapped inside; batch independent filters with ``jax.vmap`` over
    ``(particles, key)``. Static arguments: those of :class:`FastSlamParams`; ``N``, the number of
    beams and the number of trajectory rows are shapes.
    """
    spec = params.spec
    poses = particles.poses
    dtype = poses.dtype
    n = poses.shape[0]
    u = jnp.asarray(odometry_increment)
    if u.shape != (3,):
        raise ValueError(
            f"odometry_increment must have shape (3,) as (dx, dy, dtheta), got {u.shape}"
        )
    u = u.astype(dtype)
    z = jnp.asarray(scan)
    if z.shape != params.angles.shape:
        raise ValueError(
            f"scan must have one range per beam angle, shape {params.angles.shape}, got {z.shape}"
        )
    z = z.astype(dtype)
    angles = params.angles.astype(dtype)
    if particles.grids.shape[1:] != spec.shape:
        raise ValueError(
            f"particles.grids must have shape (N, {spec.shape[0]}, {spec.shape[1]}) (the spec's), "
            f"got {particles.grids.shape}"
        )
    t0 = concrete(particles.step_index)
    if t0 is not None and int(t0) >= particles.trajectories.shape[1]:
        raise ValueError(
            f"particles.trajectories has {particles.trajectories.shape[1]} rows, all written "
            f"(step_index {int(t0)}): make the set with a larger init_particles(..., num_scans=)"
        )
    k_motion, k_resample = jr.split(key)
    L = psd_factor(params.odometry_cov.astype(dtype))
    w = jr.normal(k_motion, (n, 3), dtype) @ L.T
    srr, srt, s_tr, stt = (params.motion_noise[i].astype(dtype) for i in range(4))
    adx, ady, adt = jnp.abs(u[0]), jnp.abs(u[1]), jnp.abs(u[2])
    dist = jnp.sqrt(u[0] ** 2 + u[1] ** 2)
    sigma = jnp.stack(
        [
            srr * adx + s_tr * adt + 0.3 * srr * ady,
            srr * ady + s_tr * adt + 0.3 * srr * adx,
            stt * adt + srt * dist,
        ]
    )
    w = w + jr.normal(jr.fold_in(k_motion, 1), (n, 3), dtype) * sigma[None, :]
    sampled = jax.vmap(models.odometry_motion, in_axes=(0, None, 0))(poses, u, w)
    t = particles.step_index
    moved = particles.motion_since_update.astype(dtype) + jnp.stack([dist, adt])
    use = z <= params.match_range
    if params.scorer == "kernel":  # no-return readings have no endpoint to match
        use = use & (z < params.mapping.max_range.astype(dtype))
    z_match = jnp.where(use, z, jnp.full_like(z, jnp.nan))
    gated = params.update_distance != 0.0 or params.update_angle != 0.0
    if gated:
        do = (t == 0) | (moved[0] >= params.update_distance) | (moved[1] >= params.update_angle)
    else:
        do = jnp.ones((), bool)
    # No lax.cond on the particle set: a conditional copies its (N, H, W) maps. Scans that are
    # not updates run the same program with the mapping and resampling loops at zero trips.
    propose = _proposal(z_match, angles, params)
    if gated and not (params.match_between_updates or params.num_iterations == 0):
        matched, loglik = jax.lax.cond(
            do,
            propose,
            lambda g, x: (x, jnp.zeros((n,), dtype)),
            particles.grids,
            sampled,
        )
    else:
        matched, loglik = propose(particles.grids, sampled)
    unnorm = particles.log_weights + params.likelihood_scale.astype(dtype) * loglik
    lw = jnp.where(do, normalize_log_weights(unnorm), particles.log_weights)
    # log Ẑ_t − log Ẑ_{t−1} = log Σ_i W_i exp(λ l_i). The input weights' normaliser (0 in
    # value for a normalised set) is subtracted as a constant: after a resampling with the score
    # correction its gradient is the mean of the ancestors' scores, and subtracting that would
    # turn the Fisher-identity gradient (module docstring of jaxslam.fitting._fastslam) into
    # something else.
    log_evidence = jnp.where(
        do,
        jax.nn.logsumexp(unnorm) - jax.lax.stop_gradient(jax.nn.logsumexp(particles.log_weights)),
        jnp.zeros((), dtype),
    )
    # The maps are updated in place only if every read of the old maps is sequenced before the
    # update: the final likelihood is read independently of ``matched``, so the update is made
    # to depend on it through a test that is false for every float (NaN and inf included);
    # without it XLA copies all the maps at every scan.
    after_reads = ~jnp.any(loglik > jnp.inf)
    grids = _integrate_scans(
        particles.grids, spec, matched, z, angles, params.mapping, do & after_reads
    )
    mapped = ParticleSet(
        poses=matched,
        log_weights=lw,
        grids=grids,
        trajectories=particles.trajectories.at[:, t].set(matched, mode="drop"),
        step_index=t + 1,
        num_resamples=particles.num_resamples,
        motion_since_update=jnp.where(do, jnp.zeros((2,), dtype), moved),
        extent=jnp.where(
            do,
            _union_extent(
                particles.extent, _mapped_extent(spec, matched, z, angles, params.mapping)
            ),
            particles.extent,
        ),
    )
    n_eff = effective_sample_size(lw)
    outside = jax.vmap(lambda x: _hits_outside(spec, x, z, angles, params.mapping))(matched)
    outside = jnp.where(do, outside.astype(jnp.int32), 0)
    out, did = _resample_if(
        mapped,
        do,
        key=k_resample,
        threshold=params.resample_threshold,
        score_correction=params.score_correction,
    )
    info = StepInfo(
        n_eff=n_eff,
        resampled=did,
        log_likelihood=jnp.where(do, loglik, jnp.zeros_like(loglik)),
        log_evidence=log_evidence,
        hits_outside=outside,
        updated=do,
    )
    return out, info


def _proposal(z_match: Array, angles: Array, params: FastSlamParams):
    """``(grids, poses) -> (matched poses, log-likelihoods there)`` of the configured scorer,
    for all particles."""
    spec = params.spec
    dtype = angles.dtype
    if params.scorer == "kernel":
        kw = dict(
            kernel_size=params.kernel_size,
            sigma=params.match_sigma,
            likelihood_sigma=params.likelihood_sigma,
            null_likelihood=params.null_likelihood,
            occupied_threshold=params.occupied_threshold,
        )

        ca, sa = jnp.cos(angles), jnp.sin(angles)

        def propose(g, x):
            score = lambda y: _kernel_score(
                g.reshape(-1),
                0,
                spec,
                (y[0], y[1], jnp.cos(y[2]), jnp.sin(y[2])),
                z_match,
                ca,
                sa,
                **kw,
            )
            if params.num_iterations > 0:
                x, _ = _hill_climb(lambda y: score(y)[0], x, params.match_step,
                                   params.num_iterations, params.match_refinements)  # fmt: skip
            return x, score(x)[1]

        propose_all = jax.vmap(propose)

    else:
        lf = eqx.tree_at(
            lambda p: p.max_distance, params.likelihood, jnp.asarray(params.max_distance, dtype)
        )

        def propose(g, x):
            D, local = local_distance_map(g, x, params)
            return match_scan(
                D,
                local,
                x,
                z_match,
                angles,
                lf,
                step=params.match_step,
                num_iterations=params.num_iterations,
                refinements=params.match_refinements,
            )

        propose_all = jax.vmap(propose)

    return propose_all


def _run_impl(particles, odometry, scans, key, params):
    keys = jr.split(key, scans.shape[0])

    def body(p, xs):
        u, z, k = xs
        p, info = step(p, u, z, key=k, params=params)
        out = (info.n_eff, info.resampled, jnp.max(info.hits_outside), info.updated)
        return p, out + (info.log_evidence,)

    final, (n_eff, resampled, outside, upd, log_ev) = jax.lax.scan(
        body, particles, (odometry, scans, keys)
    )
    m, traj, i = best_particle(final)
    return FastSlamResult(
        particles=final,
        map=m,
        trajectory=traj,
        best_index=i,
        n_eff=n_eff,
        resampled=resampled,
        hits_outside=outside,
        fits=jnp.all(outside == 0),
        updated=upd,
        log_evidence=log_ev,
    )


_run = eqx.filter_jit(_run_impl)


@functools.partial(jax.jit, static_argnums=5, donate_argnums=0)
def _run_donating(particles, odometry, scans, key, dynamic, static):
    return _run_impl(particles, odometry, scans, key, eqx.combine(dynamic, static))


def run(
    particles: ParticleSet,
    odometry: Float[ArrayLike, "num_scans 3"],
    scans: Float[ArrayLike, "num_scans num_beams"],
    *,
    key: PRNGKey,
    params: FastSlamParams,
    check_extent: bool = True,
    donate: bool = False,
) -> FastSlamResult:
    """Grid FastSLAM over a log: :func:`step` in a jitted ``lax.scan`` over the scans.

    ``odometry[t]`` is the increment that ends at scan ``t`` (robot frame; for
    :func:`jaxslam.sim.simulate_laser_run` that is ``run.odometry[t]``, from ``poses[t]`` to
    ``poses[t + 1]`` where scan ``t`` is taken). The output holds the best final particle's map and
    its trajectory (one pose per scan).

    Args:
        particles: initial set (:func:`init_particles` with ``num_scans >= T``).
        odometry: ``(T, 3)`` increments ``(dx, dy, dtheta)``.
        scans: ``(T, num_beams)`` ranges in metres. Concrete scans are checked: a NaN or negative
            range is a ``ValueError`` naming ``scans[t, b]``.
        key: PRNG key (split once per scan).
        params: the configuration.
        check_extent: when the result is concrete (not under an outer ``jit``/``vmap``) and
            ``result.fits`` is False (a return fell off the grid), raise a ``ValueError`` naming
            the first such scan and a grid that would fit (from
            :func:`jaxslam.grid.spec_from_poses` of the estimated trajectory) instead of
            returning a map that silently lost those obstacles. Under a transformation, read
            ``result.fits`` / ``result.hits_outside``.
        donate: give ``particles``' buffers to the result (``jax.jit``'s ``donate_argnums``):
            the maps are updated in the input's memory instead of a copy of the whole
            ``(N, H, W)`` stack made when the call starts (and the pages of a fresh buffer
            faulted in): less time and memory per call on large maps. ``particles`` must not be
            used afterwards (JAX raises "Array has been deleted"), also when the call raises
            (e.g. the ``check_extent`` error). Ignored under an outer ``jit`` or ``vmap``.
            Default False.

    Example (seeds in parallel): ``jax.vmap(lambda k: run(p0, odo, scans, key=k,
    params=params))(keys)``.

    Static arguments: those of :class:`FastSlamParams`; all sizes are shapes. Compiled once per
    set of shapes and static fields (``eqx.filter_jit``).
    """
    odometry = jnp.asarray(odometry)
    scans = jnp.asarray(scans)
    if scans.ndim != 2 or scans.shape[1:] != params.angles.shape:
        raise ValueError(
            f"scans must have shape (num_scans, {params.angles.shape[0]}) (one range per beam "
            f"angle), got {scans.shape}"
        )
    if odometry.shape != (scans.shape[0], 3):
        raise ValueError(
            f"odometry must have shape ({scans.shape[0]}, 3) (one increment per scan), "
            f"got {odometry.shape}"
        )
    for name, a in (("odometry", odometry), ("scans", scans)):
        v = concrete(a)
        if v is None:
            continue
        bad = ~np.isfinite(v) | ((v < 0) if name == "scans" else False)
        if np.any(bad):
            t, b = (int(i) for i in np.argwhere(bad)[0])
            what = "finite ranges >= 0 (metres)" if name == "scans" else "finite increments"
            raise ValueError(f"{name} must hold {what}, got {name}[{t}, {b}] = {v[t, b]!r}")
    rows = particles.trajectories.shape[1]
    t0 = concrete(particles.step_index)
    start = 0 if t0 is None else int(t0)
    if start + scans.shape[0] > rows:
        raise ValueError(
            f"particles.trajectories has {rows} rows but step_index {start} + {scans.shape[0]} "
            f"scans need {start + scans.shape[0]}: make the set with init_particles(..., "
            f"num_scans={start + scans.shape[0]})"
        )
    if donate:
        dynamic, static = eqx.partition(params, eqx.is_array)
        result = _run_donating(particles, odometry, scans, key, dynamic, static)
    else:
        result = _run(particles, odometry, scans, key, params)
    ok = concrete(result.fits)
    if check_extent and ok is not None and not bool(ok):
        traj = np.asarray(result.trajectory[start : start + scans.shape[0]])
        t_bad = int(np.argmax(np.asarray(result.hits_outside) > 0))
        reach = params.mapping.usable_range
        fix = grid.spec_from_poses(
            traj, resolution=params.spec.resolution, max_range=reach, margin=1.0
        )
        raise ValueError(
            f"params.spec: the grid is too small: {int(result.hits_outside[t_bad])} returns of "
            f"scans[{t_bad}] fall outside its bounds "
            f"{np.round(np.asarray(params.spec.bounds()), 3).tolist()} m and would be lost; "
            f"e.g. spec_from_poses(trajectory, resolution={params.spec.resolution:g}, "
            f"max_range={reach:g}, margin=1.0) gives origin {np.asarray(fix.origin).tolist()} "
            f"and shape {fix.shape}; or pass check_extent=False and read result.fits"
        )
    return result
