"""Monte Carlo localization (particle filter) in a known occupancy grid map.

One step per scan (Probabilistic Robotics, Table 8.2; augmented MCL, Table 8.3):

1. motion: ``x_i' = x_i ⊕ (u + w_i)``, ``w_i ~ N(0, Q)`` (:func:`jaxslam.models.odometry_motion`,
   the motion model grid FastSLAM samples);
2. weight: ``log W_i <- log W_i + λ log p(z | x_i', m)`` with the likelihood field
   (:func:`jaxslam.grid.likelihood_field_log_prob`, the observation model of FastSLAM) or the
   beam model (:func:`jaxslam.grid.beam_model_log_prob`), then normalised; with
   ``free_space_prior`` a particle outside the map's known free cells gets weight 0;
3. systematic resampling (:func:`jaxslam.fastslam.systematic_resample`) when
   ``N_eff < threshold N``;
4. augmented MCL (optional): ``w_slow``, ``w_fast`` track the average likelihood
   ``w_avg = sum_i W_i p(z | x_i')`` with rates ``alpha_slow << alpha_fast``; on resampling each
   particle is replaced by a uniform one over the free cells with probability
   ``max(0, 1 - w_fast / w_slow)`` (recovery from a wrong convergence / a kidnapping).

Everything is a pure function of arrays and a key: :func:`mcl_step` is jit/vmap-able,
:func:`mcl_run` is a jitted ``lax.scan``; batch independent runs with ``jax.vmap`` over
``(state, key)``.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from .. import grid, models
from .._linalg import psd_factor
from .._types import PRNGKey
from ..fastslam import effective_sample_size, normalize_log_weights, systematic_resample
from ..sim._checks import check_value, concrete


def _arr(x) -> Array:
    a = jnp.asarray(x)
    if not jnp.issubdtype(a.dtype, jnp.floating):
        a = a.astype(jnp.zeros(()).dtype)
    return a


class MclMap(eqx.Module):
    """A known map prepared for MCL (arrays only; make one with :func:`make_mcl_map`).

    Attributes:
        spec: the grid (static shape and resolution).
        occupied: ``(rows, cols)`` obstacle cells (the beam model ray casts them).
        free: ``(rows, cols)`` known free cells (uniform initialisation, injection and the
            free-space prior).
        dist_map: ``(rows, cols)`` distance to the nearest obstacle, capped at ``max_distance``
            (the likelihood field).
        max_distance: the cap, metres (also the distance of endpoints off the map).
    """

    spec: grid.GridSpec
    occupied: Bool[Array, "rows cols"]
    free: Bool[Array, "rows cols"]
    dist_map: Float[Array, "rows cols"]
    max_distance: Float[Array, ""]


def make_mcl_map(
    occupied: Bool[ArrayLike, "rows cols"],
    spec: grid.GridSpec,
    *,
    free: Bool[ArrayLike, "rows cols"] | None = None,
    max_distance: float = 1.0,
    dtype=None,
) -> MclMap:
    """A known map for MCL from an obstacle mask (e.g. :func:`jaxslam.sim.rasterize_walls`).

    Args:
        occupied: ``(rows, cols)`` True at obstacles, ``grid[row, col]`` as in
            :class:`jaxslam.grid.GridSpec`.
        spec: its grid.
        free: known free cells (default: every cell that is not occupied). Must hold at least
            one cell.
        max_distance: static cap of the distance map, metres.
        dtype: floating dtype of the distance map (default: JAX's default float).

    Static arguments: ``spec``'s shape and resolution, ``max_distance``, ``dtype``.
    """
    occ = jnp.asarray(occupied)
    if occ.shape != spec.shape or occ.dtype != jnp.bool_:
        raise ValueError(
            f"occupied must be a boolean array of the spec's shape {spec.shape}, got "
            f"{occ.dtype}{list(occ.shape)}"
        )
    fr = ~occ if free is None else jnp.asarray(free)
    if fr.shape != spec.shape or fr.dtype != jnp.bool_:
        raise ValueError(
            f"free must be a boolean array of the spec's shape {spec.shape}, got "
            f"{fr.dtype}{list(fr.shape)}"
        )
    check_value("free", fr, lambda f: f.any(), "True in at least one cell")
    dtype = dtype or jnp.zeros(()).dtype
    D = grid.distance_transform(
        occ, resolution=spec.resolution, max_distance=max_distance, dtype=dtype
    )
    return MclMap(
        spec=spec,
        occupied=occ,
        free=fr,
        dist_map=D,
        max_distance=jnp.asarray(float(max_distance), dtype),
    )


def mcl_map_from_logodds(
    logodds: Float[ArrayLike, "rows cols"],
    spec: grid.GridSpec,
    *,
    occupied_threshold: float = 0.0,
    free_threshold: float = 0.0,
    max_distance: float = 1.0,
) -> MclMap:
    """A known map for MCL from a log-odds grid (e.g. :func:`jaxslam.grid.build_map`):
    ``occupied = l > occupied_threshold``, ``free = l < free_threshold`` (unknown cells, ``l = 0``,
    are neither by default). Static arguments as :func:`make_mcl_map`.
    """
    lo = jnp.asarray(logodds)
    if lo.shape != spec.shape or not jnp.issubdtype(lo.dtype, jnp.floating):
        raise ValueError(
            f"logodds must be a floating array of the spec's shape {spec.shape}, got "
            f"{lo.dtype}{list(lo.shape)}"
        )
    if not occupied_threshold >= free_threshold:
        raise ValueError(
            f"occupied_threshold ({occupied_threshold}) must be >= free_threshold "
            f"({free_threshold}): a cell cannot be both"
        )
    return make_mcl_map(
        lo > occupied_threshold,
        spec,
        free=lo < free_threshold,
        max_distance=max_distance,
        dtype=lo.dtype,
    )


ObservationModel = grid.LikelihoodFieldParams | grid.BeamModelParams


class MclParams(eqx.Module):
    """Configuration of :func:`mcl_step` and :func:`mcl_run` (metres, radians).

    Attributes:
        angles: ``(num_beams,)`` beam angles in the sensor frame.
        odometry_cov: ``(3, 3)`` covariance ``Q`` of the noise on an odometry increment
            ``(dx, dy, dtheta)``, symmetric positive semi-definite.
        model: the observation model, :class:`jaxslam.grid.LikelihoodFieldParams` (its
            ``max_distance`` is replaced by the map's) or :class:`jaxslam.grid.BeamModelParams`
            (the Python type picks the code path: static).
        likelihood_scale: ``λ``, factor on the log-likelihood (``1`` = the plain filter; ``< 1``
            tempers the over-confident independent-beam likelihood).
        alpha_slow, alpha_fast: augmented-MCL averaging rates, ``0 < alpha_slow < alpha_fast
            <= 1`` (Thrun's 0.001 / 0.1 by default).
        resample_threshold: static; resample when ``N_eff < resample_threshold * N``.
        free_space_prior: static; particles whose cell is not a known free cell get weight 0.
        augmented: static; inject uniform particles with probability
            ``max(0, 1 - w_fast / w_slow)`` at resampling (augmented MCL).

    Static fields: ``resample_threshold``, ``free_space_prior``, ``augmented``, the type and
    static fields of ``model``.
    """

    angles: Float[Array, " num_beams"] = eqx.field(converter=_arr)
    odometry_cov: Float[Array, "3 3"] = eqx.field(converter=_arr)
    model: ObservationModel = eqx.field(default_factory=grid.LikelihoodFieldParams)
    likelihood_scale: Float[Array, ""] = eqx.field(converter=_arr, default=1.0)
    alpha_slow: Float[Array, ""] = eqx.field(converter=_arr, default=0.001)
    alpha_fast: Float[Array, ""] = eqx.field(converter=_arr, default=0.1)
    resample_threshold: float = eqx.field(static=True, converter=float, default=0.5)
    free_space_prior: bool = eqx.field(static=True, default=True)
    augmented: bool = eqx.field(static=True, default=False)

    def __check_init__(self):
        if self.angles.ndim != 1 or self.angles.shape[0] < 1:
            raise ValueError(f"angles must be 1D (num_beams,), got shape {self.angles.shape}")
        if self.odometry_cov.shape != (3, 3):
            raise ValueError(f"odometry_cov must have shape (3, 3), got {self.odometry_cov.shape}")
        if not isinstance(self.model, grid.LikelihoodFieldParams | grid.BeamModelParams):
            raise ValueError(
                "model must be a grid.LikelihoodFieldParams or a grid.BeamModelParams, got "
                f"{type(self.model).__name__}"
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
        check_value("likelihood_scale", self.likelihood_scale, lambda s: s >= 0, ">= 0")
        check_value(
            "alpha_slow, alpha_fast",
            jnp.stack([self.alpha_slow, self.alpha_fast]),
            lambda a: (0 < a[0]) & (a[0] < a[1]) & (a[1] <= 1),
            "0 < alpha_slow < alpha_fast <= 1",
        )
        if not 0.0 <= self.resample_threshold <= 1.0:
            raise ValueError(f"resample_threshold must be in [0, 1], got {self.resample_threshold}")
        for name in ("free_space_prior", "augmented"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be a bool, got {getattr(self, name)!r}")


class MclState(eqx.Module):
    """The particle set of MCL (arrays only).

    Attributes:
        poses: ``(N, 3)`` particle poses ``(x, y, theta)``, world frame.
        log_weights: ``(N,)`` normalised log-weights (``logsumexp = 0``).
        log_w_slow, log_w_fast: augmented-MCL long- and short-term averages of the likelihood,
            in the log domain (``-inf`` = Thrun's initial 0).
        num_resamples: how many times the set was resampled (int32).
    """

    poses: Float[Array, "num_particles 3"]
    log_weights: Float[Array, " num_particles"]
    log_w_slow: Float[Array, ""]
    log_w_fast: Float[Array, ""]
    num_resamples: Int[Array, ""]

    @property
    def num_particles(self) -> int:
        return self.poses.shape[0]


def _state(poses: Array) -> MclState:
    n = poses.shape[0]
    dtype = poses.dtype
    return MclState(
        poses=poses,
        log_weights=jnp.full((n,), -math.log(n), dtype),
        log_w_slow=jnp.asarray(-jnp.inf, dtype),
        log_w_fast=jnp.asarray(-jnp.inf, dtype),
        num_resamples=jnp.zeros((), jnp.int32),
    )


def _check_num(num_particles) -> int:
    if isinstance(num_particles, bool) or not isinstance(num_particles, int) or num_particles < 1:
        raise ValueError(f"num_particles must be an int >= 1 (a shape), got {num_particles!r}")
    return num_particles


def _uniform_poses(known_map: MclMap, n: int, key: PRNGKey, dtype) -> Array:
    spec = known_map.spec
    h, w = spec.shape
    k_cell, k_xy, k_th = jr.split(key, 3)
    # inverse-CDF draw of a free cell: O(N log(H W)) (jr.categorical would draw N x H x W Gumbels)
    cdf = jnp.cumsum(known_map.free.reshape(-1).astype(jnp.int32))
    target = jr.randint(k_cell, (n,), 0, jnp.maximum(cdf[-1], 1)).astype(jnp.int32)
    cell = jnp.searchsorted(cdf, target, side="right").astype(jnp.int32)
    row = (cell // w).astype(dtype)
    col = (cell % w).astype(dtype)
    uv = jr.uniform(k_xy, (n, 2), dtype)
    o = spec.origin.astype(dtype)
    x = o[0] + (col + uv[:, 0]) * spec.resolution
    y = o[1] + (row + uv[:, 1]) * spec.resolution
    th = jr.uniform(k_th, (n,), dtype, -math.pi, math.pi)
    return jnp.stack([x, y, th], axis=-1)


def uniform_particles(
    known_map: MclMap, num_particles: int, *, key: PRNGKey, dtype=None
) -> MclState:
    """Global localization start: ``N`` poses uniform over the known free cells, heading uniform
    in ``[-pi, pi)``, equal weights (a free cell is drawn uniformly, then a point uniformly in it).

    Static arguments: ``num_particles``, ``dtype`` (default: the map's distance-map dtype).
    """
    n = _check_num(num_particles)
    dtype = dtype or known_map.dist_map.dtype
    return _state(_uniform_poses(known_map, n, key, dtype))


def gaussian_particles(
    pose: Float[ArrayLike, "3"],
    cov: Float[ArrayLike, "3 3"],
    num_particles: int,
    *,
    key: PRNGKey,
) -> MclState:
    """Tracking start: ``x_i = pose + L n_i`` with ``L Lᵀ = cov`` (PSD; zero = all at ``pose``),
    ``theta`` wrapped, equal weights. The set takes ``pose``'s floating dtype.

    Static arguments: ``num_particles``.
    """
    n = _check_num(num_particles)
    pose = _arr(pose)
    if pose.shape != (3,):
        raise ValueError(f"pose must have shape (3,) as (x, y, theta), got {pose.shape}")
    cov = jnp.asarray(cov).astype(pose.dtype)
    if cov.shape != (3, 3):
        raise ValueError(f"cov must have shape (3, 3), got {cov.shape}")
    check_value("pose", pose, np.isfinite, "finite")
    check_value(
        "cov",
        cov,
        lambda q: (
            np.all(np.isfinite(q))
            and np.allclose(q, q.T)
            and np.linalg.eigvalsh(q).min() >= -1e-12 * max(1.0, np.abs(q).max())
        ),
        "a finite symmetric positive semi-definite (3, 3) matrix",
    )
    L = psd_factor(cov)
    p = pose[None, :] + jr.normal(key, (n, 3), pose.dtype) @ L.T
    p = p.at[:, 2].set(jnp.arctan2(jnp.sin(p[:, 2]), jnp.cos(p[:, 2])))
    return _state(p)


def mcl_estimate(state: MclState) -> tuple[Float[Array, "3"], Float[Array, "3 3"]]:
    """Weighted mean and covariance of the particles.

    ``x̄ = sum_i W_i x_i``, ``ȳ`` likewise, ``θ̄ = atan2(sum_i W_i sin θ_i, sum_i W_i cos θ_i)``
    (circular mean); ``Σ = sum_i W_i d_i d_iᵀ`` with ``d_i = (x_i - x̄, y_i - ȳ,
    wrap(θ_i - θ̄))``. Meaningful once the set is unimodal (after global convergence).
    """
    w = jnp.exp(normalize_log_weights(state.log_weights))
    p = state.poses
    xy = jnp.sum(w[:, None] * p[:, :2], axis=0)
    th = jnp.arctan2(jnp.sum(w * jnp.sin(p[:, 2])), jnp.sum(w * jnp.cos(p[:, 2])))
    mean = jnp.stack([xy[0], xy[1], th])
    dth = p[:, 2] - th
    d = jnp.stack(
        [p[:, 0] - xy[0], p[:, 1] - xy[1], jnp.arctan2(jnp.sin(dth), jnp.cos(dth))], axis=-1
    )
    cov = (w[:, None] * d).T @ d
    return mean, cov


def observation_log_likelihood(
    known_map: MclMap,
    pose: Float[ArrayLike, "3"],
    scan: Float[ArrayLike, " num_beams"],
    params: MclParams,
) -> Float[Array, ""]:
    """``log p(z | x, m)`` of one pose under ``params.model`` (likelihood field or beam model),
    plus ``-inf`` off the known free cells when ``params.free_space_prior``.

    Batch over particles: ``jax.vmap(lambda x: observation_log_likelihood(m, x, z, params))(X)``.
    Static arguments: those of :class:`MclParams` and the map's grid.
    """
    spec = known_map.spec
    pose = _arr(pose)
    dtype = pose.dtype
    z = jnp.asarray(scan).astype(dtype)
    a = params.angles.astype(dtype)
    model = params.model
    if isinstance(model, grid.BeamModelParams):
        ll = grid.beam_model_log_prob(known_map.occupied, spec, pose, z, a, model)
    else:
        lf = eqx.tree_at(lambda p: p.max_distance, model, known_map.max_distance)
        ll = grid.likelihood_field_log_prob(known_map.dist_map, spec, pose, z, a, lf)
    ll = ll.astype(dtype)
    if params.free_space_prior:
        cell = grid.world_to_cell(spec, pose[:2])
        h, w = spec.shape
        inside = grid.in_bounds(spec, cell)
        ok = inside & known_map.free[jnp.clip(cell[0], 0, h - 1), jnp.clip(cell[1], 0, w - 1)]
        ll = jnp.where(ok, ll, jnp.full_like(ll, -jnp.inf))
    return ll


class MclStepInfo(eqx.Module):
    """Diagnostics of one :func:`mcl_step` (arrays only).

    Attributes:
        n_eff: effective sample size after weighting, before resampling.
        resampled: whether the set was resampled.
        log_evidence: ``log sum_i W_i p(z | x_i')^λ`` (the average likelihood of augmented MCL;
            ``-inf`` when every particle got weight 0, in which case the weights are kept).
        inject_prob: the probability with which each particle was replaced by a uniform one
            (0 unless ``params.augmented`` and the set was resampled).
        mean, cov: :func:`mcl_estimate` of the weighted set before resampling.
    """

    n_eff: Float[Array, ""]
    resampled: Bool[Array, ""]
    log_evidence: Float[Array, ""]
    inject_prob: Float[Array, ""]
    mean: Float[Array, "3"]
    cov: Float[Array, "3 3"]


def _check_step_inputs(state: MclState, odometry, scan, params: MclParams):
    dtype = state.poses.dtype
    if state.poses.ndim != 2 or state.poses.shape[1] != 3:
        raise ValueError(f"state.poses must have shape (N, 3), got {state.poses.shape}")
    u = jnp.asarray(odometry)
    if u.shape != (3,):
        raise ValueError(f"odometry must have shape (3,) as (dx, dy, dtheta), got {u.shape}")
    z = jnp.asarray(scan)
    if z.shape != params.angles.shape:
        raise ValueError(
            f"scan must have one range per beam angle, shape {params.angles.shape}, got {z.shape}"
        )
    return u.astype(dtype), z.astype(dtype)


def mcl_step(
    state: MclState,
    odometry: Float[ArrayLike, "3"],
    scan: Float[ArrayLike, " num_beams"],
    *,
    key: PRNGKey,
    known_map: MclMap,
    params: MclParams,
) -> tuple[MclState, MclStepInfo]:
    """One MCL update with the odometry increment ``u`` that ends at the scan ``z``.

    ``x_i' = x_i ⊕ (u + w_i)``, ``w_i ~ N(0, Q)``; ``log W_i <- log W_i + λ log p(z | x_i', m)``,
    normalised (if every particle gets weight 0 the previous weights are kept); systematic
    resampling when ``N_eff < threshold N`` (weights reset to ``1/N``); augmented MCL as in the
    module docstring when ``params.augmented``.

    Args:
        state: the particle set (:func:`uniform_particles`, :func:`gaussian_particles` or a
            previous step).
        odometry: ``u = (dx, dy, dtheta)``, robot frame, the motion since the previous scan.
        scan: ranges in metres, one per ``params.angles`` (non-finite or negative ones are
            ignored; readings at or beyond the model's ``max_range`` are no-returns).
        key: PRNG key (motion noise, resampling, injection).
        known_map: the map (:func:`make_mcl_map`).
        params: the configuration.

    Returns:
        ``(state, info)``.

    The particle axis is vmapped inside; batch independent filters with
    ``jax.vmap(lambda s, k: mcl_step(s, u, z, key=k, known_map=m, params=p))(states, keys)``.
    Not differentiable through resampling. Static arguments: those of :class:`MclParams` and the
    map's grid; ``N`` and the number of beams are shapes.
    """
    u, z = _check_step_inputs(state, odometry, scan, params)
    poses = state.poses
    dtype = poses.dtype
    n = poses.shape[0]
    k_motion, k_resample, k_inject, k_uniform = jr.split(key, 4)
    L = psd_factor(params.odometry_cov.astype(dtype))
    w = jr.normal(k_motion, (n, 3), dtype) @ L.T
    moved = jax.vmap(models.odometry_motion, in_axes=(0, None, 0))(poses, u, w)
    ll = jax.vmap(lambda x: observation_log_likelihood(known_map, x, z, params))(moved)
    prior = normalize_log_weights(state.log_weights)
    lw = prior + params.likelihood_scale.astype(dtype) * ll
    evidence = jax.nn.logsumexp(lw)
    ok = jnp.isfinite(evidence)
    lw = jnp.where(ok, lw - jnp.where(ok, evidence, 0.0), prior)
    n_eff = effective_sample_size(lw)
    mean, cov = mcl_estimate(
        MclState(moved, lw, state.log_w_slow, state.log_w_fast, state.num_resamples)
    )

    if params.augmented:
        a_s = params.alpha_slow.astype(dtype)
        a_f = params.alpha_fast.astype(dtype)
        upd = lambda old, a: jnp.logaddexp(jnp.log1p(-a) + old, jnp.log(a) + evidence)
        # an impossible scan (evidence -inf) counts as w_avg = 0: w_fast drops faster than w_slow
        log_w_slow = upd(state.log_w_slow, a_s)
        log_w_fast = upd(state.log_w_fast, a_f)
        ratio_ok = jnp.isfinite(log_w_slow) & jnp.isfinite(log_w_fast)
        diff = jnp.where(ratio_ok, log_w_fast - log_w_slow, 0.0)
        p_inject = jnp.where(ratio_ok, jnp.maximum(0.0, -jnp.expm1(diff)), 0.0)
    else:
        log_w_slow, log_w_fast = state.log_w_slow, state.log_w_fast
        p_inject = jnp.zeros((), dtype)

    do = (n_eff < params.resample_threshold * n) | (p_inject > 0)

    def yes(args):
        poses, lw = args
        idx = systematic_resample(lw, key=k_resample)
        new = poses[idx]
        if params.augmented:
            swap = jr.uniform(k_inject, (n,), dtype) < p_inject
            rand = _uniform_poses(known_map, n, k_uniform, dtype)
            new = jnp.where(swap[:, None], rand, new)
        return new, jnp.full_like(lw, -math.log(n))

    def no(args):
        return args

    new_poses, new_lw = jax.lax.cond(do, yes, no, (moved, lw))
    out = MclState(
        poses=new_poses,
        log_weights=new_lw,
        log_w_slow=log_w_slow,
        log_w_fast=log_w_fast,
        num_resamples=state.num_resamples + do.astype(jnp.int32),
    )
    info = MclStepInfo(
        n_eff=n_eff,
        resampled=do,
        log_evidence=evidence,
        inject_prob=jnp.where(do, p_inject, jnp.zeros_like(p_inject)),
        mean=mean,
        cov=cov,
    )
    return out, info


class MclRun(eqx.Module):
    """The output of :func:`mcl_run` (arrays only).

    Attributes:
        state: the final particle set.
        means: ``(T, 3)`` weighted mean pose after each step (:func:`mcl_estimate`, taken after
            weighting and before resampling).
        covs: ``(T, 3, 3)`` weighted covariance after each step.
        n_eff: ``(T,)`` effective sample size before resampling.
        resampled: ``(T,)`` whether each step resampled.
        log_evidence: ``(T,)`` see :class:`MclStepInfo`.
    """

    state: MclState
    means: Float[Array, "num_steps 3"]
    covs: Float[Array, "num_steps 3 3"]
    n_eff: Float[Array, " num_steps"]
    resampled: Bool[Array, " num_steps"]
    log_evidence: Float[Array, " num_steps"]


def _run_impl(state, odometry, scans, key, known_map, params):
    keys = jr.split(key, scans.shape[0])

    def body(s, xs):
        u, z, k = xs
        s2, info = mcl_step(s, u, z, key=k, known_map=known_map, params=params)
        return s2, (info.mean, info.cov, info.n_eff, info.resampled, info.log_evidence)

    final, (means, covs, n_eff, res, ev) = jax.lax.scan(body, state, (odometry, scans, keys))
    return MclRun(state=final, means=means, covs=covs, n_eff=n_eff, resampled=res, log_evidence=ev)


_run_jit = eqx.filter_jit(_run_impl)


def mcl_run(
    state: MclState,
    odometry: Float[ArrayLike, "num_steps 3"],
    scans: Float[ArrayLike, "num_steps num_beams"],
    *,
    key: PRNGKey,
    known_map: MclMap,
    params: MclParams,
) -> MclRun:
    """MCL over a log: :func:`mcl_step` in a jitted ``lax.scan`` (one key split per step).

    ``odometry[t]`` is the increment that ends at scan ``t`` (for
    :func:`jaxslam.sim.simulate_laser_run`, ``run.odometry[t]`` moves ``poses[t]`` to
    ``poses[t + 1]`` where ``scans[t]`` is taken), so ``means[t]`` estimates ``poses[t + 1]``.

    Args:
        state: the initial set.
        odometry: ``(T, 3)`` increments ``(dx, dy, dtheta)``.
        scans: ``(T, num_beams)`` ranges in metres. Concrete scans are checked: a NaN or negative
            range is a ``ValueError`` naming ``scans[t, b]`` (inside :func:`mcl_step` such beams
            are only ignored).
        key: PRNG key.
        known_map: the map.
        params: the configuration.

    Example (independent runs in parallel): ``jax.vmap(lambda s, k: mcl_run(s, odo, scans,
    key=k, known_map=m, params=p))(states, keys)``.

    Static arguments: those of :class:`MclParams` and the map's grid; sizes are shapes. Compiled
    once per set of shapes and static fields (``eqx.filter_jit``).
    """
    odometry = jnp.asarray(odometry)
    scans = jnp.asarray(scans)
    if scans.ndim != 2 or scans.shape[1:] != params.angles.shape:
        raise ValueError(
            f"scans must have shape (num_steps, {params.angles.shape[0]}) (one range per beam "
            f"angle), got {scans.shape}"
        )
    if odometry.shape != (scans.shape[0], 3):
        raise ValueError(
            f"odometry must have shape ({scans.shape[0]}, 3) (one increment per scan), "
            f"got {odometry.shape}"
        )
    v = concrete(scans)
    if v is not None:
        bad = ~np.isfinite(v) | (v < 0)
        if bad.any():
            t, b = (int(i) for i in np.argwhere(bad)[0])
            raise ValueError(
                f"scans must hold finite ranges >= 0 (metres), got scans[{t}, {b}] = {v[t, b]!r}"
            )
    o = concrete(odometry)
    if o is not None and not np.all(np.isfinite(o)):
        t = int(np.argwhere(~np.isfinite(o))[0, 0])
        raise ValueError(f"odometry must be finite, got odometry[{t}] = {o[t].tolist()}")
    dtype = state.poses.dtype
    return _run_jit(state, odometry.astype(dtype), scans.astype(dtype), key, known_map, params)
