"""Fitting noise parameters by gradient descent through an estimator.

A loss is any differentiable ``loss(params, data) -> scalar``; :func:`minimise` hands it to an
optimistix minimiser (BFGS by default: ``jax.grad`` through the whole filter), and
:func:`gradient_descent` takes plain Adam steps and records the loss curve. For EKF localization
:func:`localization_nll` is the negative log-likelihood of the measurements (the innovations'
Gaussian log-densities, summed over steps and runs) as a function of log standard deviations.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import optimistix as optx
from jaxtyping import Array, Float, Int

from .. import filters, geometry, metrics, models, sim


class LocalizationNoise(eqx.Module):
    """Log standard deviations of the noise an EKF localization assumes (arrays only).

    ``log_sigma_odometry``: (3,) of the odometry increment ``(dx, dy, dθ)`` noise (m, m, rad);
    ``log_sigma_measurement``: (2,) of the ``[range, bearing]`` noise (m, rad). Covariances are
    ``diag(exp(2 · clip(log σ, −12, 6)))``: every parameter value is a valid (PD) covariance, also
    the wild trial points of a line search (σ is kept in [6e-6, 403]; the loss is flat outside).
    """

    log_sigma_odometry: Float[Array, "3"]
    log_sigma_measurement: Float[Array, "2"]

    @property
    def odometry_cov(self) -> Float[Array, "3 3"]:
        return jnp.diag(jnp.exp(2.0 * jnp.clip(self.log_sigma_odometry, -12.0, 6.0)))

    @property
    def measurement_cov(self) -> Float[Array, "2 2"]:
        return jnp.diag(jnp.exp(2.0 * jnp.clip(self.log_sigma_measurement, -12.0, 6.0)))

    @staticmethod
    def from_sigmas(odometry, measurement) -> LocalizationNoise:
        return LocalizationNoise(
            log_sigma_odometry=jnp.log(jnp.asarray(odometry)),
            log_sigma_measurement=jnp.log(jnp.asarray(measurement)),
        )


def localization_nll(params: LocalizationNoise, runs: sim.LandmarkRun) -> Float[Array, ""]:
    """Negative log-likelihood of all measurements of a batch of runs under EKF localization with
    the noise ``params`` (odometry-increment motion, known map and ids).

    ``−Σ_runs Σ_t log p(z_t | z_<t, u)``, each term the innovation density ``N(ν; 0, S)`` of the
    sequential updates (:func:`jaxslam.filters.localize`). ``runs`` carries a leading batch axis
    (``jax.vmap(lambda k: sim.simulate(config, key=k))(keys)``). Differentiable in ``params``.
    """

    def one(run):
        return -_localize(params, run).total_log_likelihood

    return jnp.sum(jax.vmap(one)(runs))


def _initial_belief(run: sim.LandmarkRun) -> filters.Gaussian:
    return filters.Gaussian(
        mean=run.poses[0], cov=jnp.diag(jnp.array([1e-6, 1e-6, 1e-8], dtype=run.poses.dtype))
    )


def _localize(params: LocalizationNoise, run: sim.LandmarkRun):
    return filters.localize(
        models.odometry_motion, _initial_belief(run), run.odometry, params.odometry_cov,
        run.z, run.ids, run.valid, run.landmarks, params.measurement_cov,
    )  # fmt: skip


def _pose_error(mean: Array, truth: Array) -> Array:
    """``(x, y, wrapped θ)`` differences of filtered means and true poses, ``(T, 3)``."""
    d = mean - truth
    return d.at[:, 2].set(geometry.angle_diff(mean[:, 2], truth[:, 2]))


def localization_state_error(params: LocalizationNoise, runs: sim.LandmarkRun) -> Float[Array, ""]:
    """Mean squared error of EKF localization's filtered means against the true poses:
    ``Σ_runs mean_t (|Δp_t|² + Δθ_t²)`` over steps ``1..T`` (metres², radians² added: a choice;
    weight them yourself for another), with the noise ``params`` (as :func:`localization_nll`).

    A loss on the estimates only: a common factor on both covariances barely changes the gains
    (only through the fixed initial covariance), so this loss pins down the ratio of motion to
    measurement noise, not their scale; :func:`localization_true_state_nll` and
    :func:`localization_nll` do. Differentiable in ``params``.
    """

    def one(run):
        d = _pose_error(_localize(params, run).filtered.mean[1:], run.poses[1:])
        return jnp.mean(jnp.sum(d**2, axis=-1))

    return jnp.sum(jax.vmap(one)(runs))


def localization_true_state_nll(
    params: LocalizationNoise, runs: sim.LandmarkRun
) -> Float[Array, ""]:
    """Negative log-likelihood of the true poses under EKF localization's filtered beliefs:
    ``−Σ_runs Σ_{t=1..T} log N(x_t; μ_t, Σ_t)`` (heading difference wrapped), with the noise
    ``params``. Penalises both error and over/under-confidence, so it sets the noise scale as
    well as the ratio. Differentiable in ``params``.
    """

    def one(run):
        f = _localize(params, run).filtered
        mean, cov = f.mean[1:], f.cov[1:]
        # metrics.nees: the wrapped Mahalanobis term, with its check of the covariance
        maha = jax.vmap(metrics.nees)(run.poses[1:], mean, cov)
        logdet = jnp.linalg.slogdet(cov)[1]
        return 0.5 * jnp.sum(maha + logdet + 3.0 * jnp.log(2.0 * jnp.pi))

    return jnp.sum(jax.vmap(one)(runs))


def ekfslam_nll(params: LocalizationNoise, runs: sim.LandmarkRun) -> Float[Array, ""]:
    """Negative log-likelihood of the measurements under EKF-SLAM with known data association
    and the noise ``params`` (odometry increments and [range, bearing] σ's, as
    :func:`localization_nll`): ``−Σ_runs Σ_t log N(ν; 0, S)`` of the updates. A landmark's first
    sighting initialises it and is not scored (its predictive density is improper without a
    prior on the map), so only re-sightings inform the fit. Slots: one per landmark of the run's
    map (``runs.landmarks`` gives the count; the map itself is not used). Differentiable in
    ``params``.
    """

    def one(run):
        res = filters.run_ekf_slam(
            models.odometry_motion, _initial_belief(run), run.odometry, params.odometry_cov,
            run.z, run.ids, run.valid, params.measurement_cov,
            max_landmarks=run.landmarks.shape[0],
        )  # fmt: skip
        return -res.total_log_likelihood

    return jnp.sum(jax.vmap(one)(runs))


class FitResult(eqx.Module):
    """Fitted parameters, the loss before/after, the loss curve (gradient descent; NaN-padded for
    BFGS, which records none) and the number of steps taken."""

    params: Any
    initial_loss: Float[Array, ""]
    final_loss: Float[Array, ""]
    losses: Float[Array, " max_steps"]
    num_steps: Int[Array, ""]
    converged: Array


def minimise(
    loss: Callable[[Any, Any], Array],
    params0: Any,
    data: Any,
    *,
    rtol: float = 1e-8,
    atol: float = 1e-8,
    max_steps: int = 200,
) -> FitResult:
    """Minimise ``loss(params, data)`` with ``optimistix.BFGS`` (gradients by ``jax.grad`` through
    the estimator). ``throw=False``: a failed fit reports ``converged = False``.

    Static arguments: ``loss``, ``rtol``, ``atol``, ``max_steps``.
    """
    sol = optx.minimise(
        loss, optx.BFGS(rtol=rtol, atol=atol), params0, args=data, max_steps=max_steps, throw=False
    )
    l0 = loss(params0, data)
    return FitResult(
        params=sol.value,
        initial_loss=l0,
        final_loss=loss(sol.value, data),
        losses=jnp.full((max_steps,), jnp.nan, dtype=l0.dtype),
        num_steps=jnp.asarray(sol.stats["num_steps"]),
        converged=sol.result == optx.RESULTS.successful,
    )


def gradient_descent(
    loss: Callable[[Any, Any], Array],
    params0: Any,
    data: Any,
    *,
    steps: int = 100,
    learning_rate: float = 0.05,
    b1: float = 0.9,
    b2: float = 0.999,
    eps: float = 1e-8,
) -> FitResult:
    """Adam steps on ``loss(params, data)`` in a ``lax.scan``, recording the loss curve.

    ``m ← b1 m + (1−b1) g``, ``v ← b2 v + (1−b2) g²``, ``p ← p − lr · m̂ / (√v̂ + eps)``.
    Static arguments: ``loss``, ``steps``.
    """
    vg = jax.value_and_grad(loss)
    zeros = jax.tree_util.tree_map(jnp.zeros_like, params0)

    def step(carry, k):
        p, m, v = carry
        value, g = vg(p, data)
        m = jax.tree_util.tree_map(lambda a, b: b1 * a + (1 - b1) * b, m, g)
        v = jax.tree_util.tree_map(lambda a, b: b2 * a + (1 - b2) * b * b, v, g)
        t = (k + 1).astype(value.dtype)
        p = jax.tree_util.tree_map(
            lambda x, mm, vv: x
            - learning_rate * (mm / (1 - b1**t)) / (jnp.sqrt(vv / (1 - b2**t)) + eps),
            p, m, v,
        )  # fmt: skip
        return (p, m, v), value

    (p, _, _), losses = jax.lax.scan(step, (params0, zeros, zeros), jnp.arange(steps))
    final = loss(p, data)
    return FitResult(
        params=p,
        initial_loss=losses[0],
        final_loss=final,
        losses=losses,
        num_steps=jnp.asarray(steps),
        converged=jnp.isfinite(final),
    )
