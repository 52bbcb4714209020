"""One seeded EKF-SLAM run reduced to Monte Carlo statistics (pose NEES, NIS, errors, association).

The association score is computed inside the run (a ``lax.scan`` over the measurements), so a
batch of thousands of runs under :func:`jaxslam.montecarlo.batch_fn` leaves only ``O(num_steps)``
numbers per run — never per-step covariances.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Int

from .. import filters, geometry, models, sim
from ._evaluate import RunStats, _safe_nees

_ASSOCIATIONS = ("known", "nn", "jcbb")


def association_counts(
    slot: Int[Array, "num_steps max_obs"],
    event: Int[Array, "num_steps max_obs"],
    true_ids: Int[Array, "num_steps max_obs"],
    valid: Bool[Array, "num_steps max_obs"],
    max_landmarks: int,
    num_landmarks: int,
    outlier: Bool[Array, "num_steps max_obs"] | None = None,
) -> tuple[Int[Array, ""], Int[Array, ""], Int[Array, " max_landmarks"]]:
    """``(wrong, duplicates, slot_truth)`` of one EKF-SLAM run, in JAX (jit/vmap-able).

    The same rules as the host scorer :func:`jaxslam.filters.association_errors`: in time then
    slot order each slot takes the true id of the measurement that initialised it; an
    ``UPDATED`` measurement is *wrong* when its slot belongs to another landmark, an
    ``INITIALISED`` one is a *duplicate* when its landmark already owned a slot. ``slot_truth``
    is the true landmark id of each slot (``-1`` for slots never initialised).

    Clutter (``outlier``, the simulator's flag of valid slots whose ``z`` was replaced): an
    ``UPDATED`` clutter measurement is *wrong* (the filter fused clutter into a landmark); an
    ``INITIALISED`` one creates a spurious slot (``slot_truth = -2``, so any later update of it
    is wrong) but is not a duplicate. With ``outlier=None`` (no clutter) the rules are exactly
    the host scorer's.

    Static arguments: ``max_landmarks``, ``num_landmarks`` (number of true landmarks).
    """
    L, M = int(max_landmarks), int(num_landmarks)

    def body(carry, x):
        owner, owned, wrong, dup = carry
        s, e, tid, ok, clutter = x
        s_c = jnp.clip(s, 0, L - 1)
        t_c = jnp.clip(tid, 0, M - 1)
        upd = ok & (e == filters.UPDATED)
        ini = ok & (e == filters.INITIALISED)
        wrong = wrong + (upd & (clutter | (owner[s_c] != tid))).astype(jnp.int32)
        dup = dup + (ini & ~clutter & owned[t_c]).astype(jnp.int32)
        new_owner = jnp.where(clutter, -2, tid)
        owner = owner.at[s_c].set(jnp.where(ini, new_owner, owner[s_c]))
        owned = owned.at[t_c].set(owned[t_c] | (ini & ~clutter))
        return (owner, owned, wrong, dup), None

    init = (
        jnp.full((L,), -1, jnp.int32),
        jnp.zeros((M,), bool),
        jnp.zeros((), jnp.int32),
        jnp.zeros((), jnp.int32),
    )
    if outlier is None:
        outlier = jnp.zeros(jnp.shape(valid), bool)
    xs = tuple(
        jnp.reshape(a, (-1,))
        for a in (
            slot.astype(jnp.int32),
            event.astype(jnp.int32),
            true_ids.astype(jnp.int32),
            valid,
            outlier,
        )
    )
    (owner, _, wrong, dup), _ = jax.lax.scan(body, init, xs)
    return wrong, dup, owner


def ekfslam_run(
    config: sim.LandmarkConfig,
    key,
    *,
    association: str = "known",
    max_landmarks: int | None = None,
    q_scale: float | Array = 1.0,
    r_scale: float | Array = 1.0,
    divergence_nees: float = 1e4,
) -> RunStats:
    """One seeded run of EKF-SLAM (:func:`jaxslam.filters.run_ekf_slam`) on the scenario, with
    odometry increments and their covariance as the motion model.

    ``association``: ``"known"`` uses the reported ids; ``"nn"`` / ``"jcbb"`` hide them from the
    filter (they are used only to score the association afterwards). ``max_landmarks``: state
    slots (default: the number of true landmarks for ``"known"``, twice that otherwise, so
    duplicates have room and are counted rather than dropped).

    Returned :class:`RunStats`: ``nees[t]`` the NEES of the pose marginal after step ``t``;
    ``nis``/``nis_dof`` of the applied updates; position/heading RMSE of the filtered path;
    ``landmark_rmse`` over the initialised slots, each against the true landmark that created
    it; ``association_errors`` = wrong updates + duplicate landmarks (clutter rules: see
    :func:`association_counts`). ``failed`` marks divergence (anything non-finite, or a NEES
    above ``divergence_nees``): such runs are left out of the χ² averages of
    :func:`jaxslam.montecarlo.summarize`; runs with association errors stay in them (their
    NEES is what a user of the filter would see) and are counted as failures separately
    (``Summary.num_failures`` counts both kinds).

    ``q_scale``/``r_scale`` scale the noise the *filter* assumes (the simulation keeps the true
    values). Static arguments: ``config``'s static fields, ``association``, ``max_landmarks``.
    """
    return _ekfslam_run_full(
        config,
        key,
        association=association,
        max_landmarks=max_landmarks,
        q_scale=q_scale,
        r_scale=r_scale,
        divergence_nees=divergence_nees,
    )[0]


def _ekfslam_run_full(
    config, key, *, association, max_landmarks, q_scale, r_scale, divergence_nees
) -> tuple[RunStats, filters.EkfSlamResult, sim.LandmarkRun]:
    """:func:`ekfslam_run` plus the filter result and the simulated run (for tests)."""
    if association not in _ASSOCIATIONS:
        raise ValueError(f"association must be one of {_ASSOCIATIONS}, got {association!r}")
    M = int(config.landmarks.shape[0])
    if max_landmarks is None:
        max_landmarks = M if association == "known" else 2 * M
    L = int(max_landmarks)
    if L < 1:
        raise ValueError(f"max_landmarks must be >= 1, got {max_landmarks}")
    run = sim.simulate(config, key=key)
    dtype = run.poses.dtype
    b0 = filters.Gaussian(
        mean=run.poses[0], cov=jnp.diag(jnp.array([1e-6, 1e-6, 1e-8], dtype=dtype))
    )
    ids = run.true_ids if association == "known" else run.ids
    res = filters.run_ekf_slam(
        models.odometry_motion,
        b0,
        run.odometry,
        q_scale * run.odometry_cov,
        run.z,
        ids,
        run.valid,
        r_scale * run.R,
        max_landmarks=L,
        association=association,
    )
    mean, cov = res.pose.mean[1:], res.pose.cov[1:]
    nees = jax.vmap(_safe_nees)(run.poses[1:], mean, cov)
    err = mean - run.poses[1:]
    pos = jnp.sqrt(jnp.mean(jnp.sum(err[:, :2] ** 2, axis=-1)))
    head = jnp.sqrt(jnp.mean(geometry.wrap_angle(err[:, 2]) ** 2))

    wrong, dup, owner = association_counts(
        res.slot, res.event, run.true_ids, run.valid, L, M, outlier=run.outlier
    )
    lm_est = jnp.reshape(res.final.mean[3:], (L, 2))
    seen = res.final.seen & (owner >= 0)
    lm_true = run.landmarks[jnp.clip(owner, 0, M - 1)]
    d2 = jnp.where(seen, jnp.sum((lm_est - lm_true) ** 2, axis=-1), 0.0)
    n_seen = jnp.maximum(jnp.sum(seen), 1).astype(dtype)
    lm_rmse = jnp.sqrt(jnp.sum(d2) / n_seen)

    ll = res.total_log_likelihood
    finite = jnp.all(jnp.isfinite(nees)) & jnp.all(jnp.isfinite(mean)) & jnp.isfinite(ll)
    finite = finite & jnp.all(jnp.isfinite(res.final.mean))
    errors = wrong + dup
    failed = ~finite | jnp.any(nees > divergence_nees)
    stats = RunStats(
        nees=nees,
        nis=res.nis,
        nis_dof=2 * res.num_updates,
        position_rmse=pos,
        heading_rmse=head,
        log_likelihood=ll,
        failed=failed,
        landmark_rmse=lm_rmse,
        association_errors=errors,
    )
    return stats, res, run
