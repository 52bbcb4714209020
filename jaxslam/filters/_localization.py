"""EKF localization against a known landmark map (range-bearing, known ids), and its smoother."""

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from .. import models
from ._gaussian import Gaussian
from ._kalman import FilterResult
from ._predict import MotionFn, predict
from ._smoother import rts_smooth
from ._update import _ekf_update, _wrap_heading


def _fail_if(x, bad, msg: str):
    """``ValueError(msg)`` now for concrete input, an ``equinox`` run-time error when traced."""
    if isinstance(bad, jax.core.Tracer):
        return eqx.error_if(x, bad, msg)
    if bool(bad):
        raise ValueError(msg)
    return x


def _per_step_Q(Q: Array, T: int, name: str) -> Array:
    if Q.ndim == 2:
        Q = jnp.broadcast_to(Q, (T, *Q.shape))
    if Q.ndim != 3 or Q.shape[0] != T or Q.shape[1] != Q.shape[2]:
        raise ValueError(f"{name}: Q must be (nw, nw) or ({T}, nw, nw), got {Q.shape}")
    return Q


def localize(
    motion_fn: MotionFn,
    initial: Gaussian,
    controls: Float[ArrayLike, "num_steps nu"],
    Q: Float[ArrayLike, "num_steps nw nw"] | Float[ArrayLike, "nw nw"],
    z: Float[ArrayLike, "num_steps max_obs 2"],
    ids: Int[ArrayLike, "num_steps max_obs"],
    valid: Bool[ArrayLike, "num_steps max_obs"],
    landmarks: Float[ArrayLike, "num_landmarks 2"],
    R: Float[ArrayLike, "2 2"],
) -> FilterResult:
    """EKF localization of a pose ``(x, y, θ)`` on a known map with known data association.

    Per step ``t`` (a ``lax.scan`` over time): :func:`predict` through ``motion_fn`` with control
    ``controls[t]`` and process noise ``Q[t]``, then sequential :func:`update` s in slot order
    (an inner ``lax.scan`` over the ``max_obs`` slots) with ``h(x) = models.range_bearing(x,
    landmarks[ids[t, k]])``, bearing innovation wrapped, ``θ`` of the mean wrapped after each
    update. Padded slots (``valid = False``) are exact no-ops. This matches
    :class:`jaxslam.sim.LandmarkRun`'s convention: observation set ``t`` is taken at pose ``t+1``.

    Args:
        motion_fn: ``f(x, u, w)``: ``models.odometry_motion`` with ``run.odometry`` and
            ``Q = run.odometry_cov``, or ``models.velocity_motion`` with ``run.controls`` and
            ``Q = jax.vmap(models.velocity_noise_cov, in_axes=(0, None, None))(run.controls,
            run.velocity_alphas, run.velocity_floor)``.
        initial: belief at ``poses[0]``.
        controls: ``(T, nu)`` controls of ``motion_fn``.
        Q: process-noise covariance per step ``(T, nw, nw)``, or one ``(nw, nw)`` for all steps.
        z: ``(T, max_obs, 2)`` measurements **[range (m), bearing (rad)]**.
        ids: ``(T, max_obs)`` landmark index of each slot (row of ``landmarks``); any value where
            ``valid`` is False. A valid slot with an id outside ``[0, num_landmarks)`` is an error.
        valid: ``(T, max_obs)`` mask of real measurements.
        landmarks: ``(num_landmarks, 2)`` known landmark positions (world frame, metres).
        R: ``(2, 2)`` [range, bearing] noise covariance (validated: symmetric PD).

    Returns:
        :class:`FilterResult`: ``filtered`` ``(T + 1)`` beliefs (index 0 = ``initial``),
        ``predicted`` ``(T)``, per-step sums over valid slots of the log-likelihood and NIS and the
        number of valid slots (the per-step NIS sum is ``~ χ²_{2 · num_updates}`` when consistent:
        sequential innovations are independent).

    Errors (``ValueError`` on concrete input, ``equinox`` run-time error under ``jit``): bad
    ``R``; out-of-range ``ids`` or non-finite / negative-range ``z`` in a valid slot; a
    non-finite ``Q``. Differentiable (``jax.grad`` of ``total_log_likelihood``) in ``initial``,
    ``controls``, ``Q``, ``z``, ``landmarks`` and ``R``.

    Static arguments: ``motion_fn``; shapes (``T``, ``max_obs``, ``num_landmarks``).
    Batch over Monte Carlo runs: ``jax.vmap(lambda r: localize(f, b0, r.odometry, r.odometry_cov,
    r.z, r.ids, r.valid, r.landmarks, r.R))(runs)``.
    """
    controls = jnp.asarray(controls)
    z, ids, valid = jnp.asarray(z), jnp.asarray(ids), jnp.asarray(valid)
    landmarks = jnp.asarray(landmarks)
    if controls.ndim != 2:
        raise ValueError(f"localize: controls must be (num_steps, nu), got {controls.shape}")
    T = controls.shape[0]
    if z.ndim != 3 or z.shape[0] != T or z.shape[2] != 2:
        raise ValueError(f"localize: z must be ({T}, max_obs, 2) [range, bearing], got {z.shape}")
    K = z.shape[1]
    if ids.shape != (T, K) or not jnp.issubdtype(ids.dtype, jnp.integer):
        raise ValueError(
            f"localize: ids must be an integer ({T}, {K}) array, got {ids.shape} {ids.dtype}"
        )
    if valid.shape != (T, K) or valid.dtype != jnp.bool_:
        raise ValueError(
            f"localize: valid must be a boolean ({T}, {K}) mask, got {valid.shape} {valid.dtype}"
        )
    if landmarks.ndim != 2 or landmarks.shape[1] != 2 or landmarks.shape[0] == 0:
        raise ValueError(f"localize: landmarks must be (num_landmarks, 2), got {landmarks.shape}")
    if initial.mean.shape != (3,) or initial.cov.shape != (3, 3):
        raise ValueError(
            f"localize: initial must be a pose belief, mean (3,) and cov (3, 3), got "
            f"{initial.mean.shape} and {initial.cov.shape}"
        )
    Q = _per_step_Q(jnp.asarray(Q), T, "localize")
    R = models.validate_cov(R, "R")
    L = landmarks.shape[0]
    bad_id = jnp.any(valid & ((ids < 0) | (ids >= L)))
    ids = _fail_if(
        ids, bad_id, f"localize: ids of a valid slot must lie in [0, {L}) (rows of landmarks)"
    )
    bad_z = jnp.any(valid & ~(jnp.all(jnp.isfinite(z), axis=-1) & (z[..., 0] >= 0)))
    z = _fail_if(z, bad_z, "localize: z of a valid slot must be finite with range >= 0")
    Q = _fail_if(Q, ~jnp.all(jnp.isfinite(Q)), "localize: Q contains NaN or inf")

    def slot(b, xs):
        zk, idk, ok = xs
        p = landmarks[jnp.where(ok, idk, 0)]
        post, info = _ekf_update(
            lambda x: models.range_bearing(x, p), b, zk, R, ok, models.range_bearing_residual
        )
        return _wrap_heading(post, ok), info

    def step(b, xs):
        u, q, zt, it, vt = xs
        pred = predict(motion_fn, b, u, q)
        post, info = jax.lax.scan(slot, pred, (zt, it, vt))
        count = jnp.sum(vt.astype(jnp.int32))
        out = (post, pred, jnp.sum(info.log_likelihood), jnp.sum(info.nis), count)
        return post, out

    _, (post, pred, ll, nis, count) = jax.lax.scan(step, initial, (controls, Q, z, ids, valid))
    filtered = Gaussian(
        mean=jnp.concatenate([initial.mean[None], post.mean]),
        cov=jnp.concatenate([initial.cov[None], post.cov]),
    )
    return FilterResult(
        filtered=filtered, predicted=pred, log_likelihood=ll, nis=nis, num_updates=count
    )


def smooth_localization(
    motion_fn: MotionFn,
    result: FilterResult,
    controls: Float[ArrayLike, "num_steps nu"],
    Q: Float[ArrayLike, "num_steps nw nw"] | Float[ArrayLike, "nw nw"],
) -> Gaussian:
    """RTS-smoothed poses of a :func:`localize` result (pass the same ``motion_fn``, ``controls``
    and ``Q``; ``Q`` only fixes the noise dimension ``nw``).

    ``A_t = ∂f/∂x`` at ``(μ_t, u_t, 0)`` (``jax.jacfwd``, the filtered mean — where
    :func:`predict` linearised), then :func:`rts_smooth` with the heading wrapped.

    Returns the smoothed beliefs, mean ``(T + 1, 3)``, cov ``(T + 1, 3, 3)``.

    Static arguments: ``motion_fn``; shapes. Batch:
    ``jax.vmap(lambda r, u: smooth_localization(f, r, u, Q))(results, controls)``.
    """
    controls = jnp.asarray(controls)
    T = controls.shape[0]
    Q = _per_step_Q(jnp.asarray(Q), T, "smooth_localization")
    w0 = jnp.zeros(Q.shape[1], dtype=result.filtered.mean.dtype)
    A = jax.vmap(lambda x, u: jax.jacfwd(motion_fn)(x, u, w0))(result.filtered.mean[:-1], controls)
    return rts_smooth(result.filtered, result.predicted, A, angle_indices=(2,))
