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

from .. import filters, models, sim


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
        b0 = filters.Gaussian(
            mean=run.poses[0], cov=jnp.diag(jnp.array([1e-6, 1e-6, 1e-8], dtype=run.poses.dtype))
        )
        res = filters.localize(
            models.odometry_motion, b0, run.odometry, params.odometry_cov,
            run.z, run.ids, run.valid, run.landmarks, params.measurement_cov,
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
