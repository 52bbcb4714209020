"""Grid FastSLAM's log-evidence as a function of the likelihood field's ``σ_hit``, for fitting it.

:func:`fastslam_log_likelihood` runs :func:`jaxslam.fastslam.run` with the ``"field"`` scorer
and ``likelihood.sigma_hit = exp(log σ_hit)`` and returns ``log Ẑ = Σ_t log Σ_i W_{t−1}^i
exp(λ l_t^i)``, the filter's estimate of ``log p(z_{1:T} | u_{1:T})`` (``l_t^i = log p(z_t |
x_t^i, m_{t−1}^i)`` at particle ``i``'s scan-matched pose, ``λ = likelihood_scale``).

The gradient (``jax.grad``, reverse mode through the whole filter) is Ścibior & Wood's (2021)
estimator, as in :func:`jaxslam.fitting.particle_log_likelihood`: resampling keeps its forward
values and gives each new particle the log-weight ``−log N + ℓ_a − stop_gradient(ℓ_a)``
(``FastSlamParams.score_correction``), so ``∇ log Ẑ = Σ_i W_T^i Σ_t λ ∇l_t^{i(t)}`` along each
final particle's ancestral path: the particle (Fisher-identity) estimate of ``∇ log p(z_{1:T})``
under the filter's own proposal. FastSLAM resamples systematically, not multinomially:
Ścibior and Wood derive the estimator for multinomial resampling, and the ancestral-path form
above holds for any scheme (the algebra uses only the weights), but its consistency rests on
that of the ancestral paths, which degenerate over long logs (as for every particle smoother).

What is differentiated: the particles' measurement log-likelihoods ``l_t^i`` in ``σ_hit`` (the
Gaussian of the endpoint's distance to the nearest obstacle, with its ``1/σ`` normaliser) and,
through the correction, the ancestor choices. What is not: the poses and the maps. The sampled
poses do not depend on ``σ_hit``; the hill climber's matched pose does, but only through
comparisons of scores (it is piecewise constant in ``σ_hit``: derivative 0 almost everywhere,
with jumps where a comparison flips), and the maps follow the poses. The ancestor indices and the
``N_eff`` test are discrete. So ``log Ẑ`` is piecewise smooth in ``σ_hit`` and ``jax.grad`` is
the derivative of the smooth piece plus the score terms. Without the score terms
(``score_correction=False``, or no resampling) and with a fixed key it equals a finite difference
that crosses no jump (``tests/test_fitting_fastslam.py`` checks this with resampling on).

Only the ``"field"`` scorer: the ``"kernel"`` scorer's log-likelihood ``Σ_b −d_b²/σ_l`` is not a
normalised density (it grows to 0 as ``σ_l → ∞``), so no likelihood can fit its ``σ_l``.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float, Int

from .. import fastslam, sim
from .._types import PRNGKey


class FastSlamLikelihood(eqx.Module):
    """Result of :func:`fastslam_log_likelihood` (arrays only).

    Fields:
        log_likelihood: ``log Ẑ``, the sum of ``log_evidence`` (nats).
        log_evidence: ``(T,)`` each scan's increment (0 for scans that are not updates).
        n_eff: ``(T,)`` effective sample size after each weighting.
        num_resamples: how many scans resampled.
        trajectory: ``(T, 3)`` the best final particle's path.
    """

    log_likelihood: Float[Array, ""]
    log_evidence: Float[Array, " num_scans"]
    n_eff: Float[Array, " num_scans"]
    num_resamples: Int[Array, ""]
    trajectory: Float[Array, "num_scans 3"]


def _check(params: fastslam.FastSlamParams) -> None:
    if not isinstance(params, fastslam.FastSlamParams):
        raise TypeError(f"params: expected a fastslam.FastSlamParams, got {type(params).__name__}")
    if params.scorer != "field":
        raise ValueError(
            f"params.scorer: expected 'field' (the likelihood field, a normalised density in "
            f"sigma_hit), got {params.scorer!r}: the 'kernel' scorer's log-likelihood -d²/σ_l "
            f"is not normalised, so its σ_l cannot be fitted by likelihood"
        )


def fastslam_log_likelihood(
    log_sigma_hit: Float[ArrayLike, ""],
    particles: fastslam.ParticleSet,
    odometry: Float[ArrayLike, "num_scans 3"],
    scans: Float[ArrayLike, "num_scans num_beams"],
    *,
    key: PRNGKey,
    params: fastslam.FastSlamParams,
) -> FastSlamLikelihood:
    """Grid FastSLAM over a log with ``σ_hit = exp(clip(log_sigma_hit, −12, 6))`` and its
    log-evidence ``log Ẑ``, differentiable in ``log_sigma_hit`` (see the module docstring for
    what the gradient is and is not).

    Args:
        log_sigma_hit: scalar ``log σ_hit`` (σ in metres) of ``params.likelihood``.
        particles: the initial set (:func:`jaxslam.fastslam.init_particles`).
        odometry, scans: as for :func:`jaxslam.fastslam.run`.
        key: PRNG key of the filter (keep it fixed across a fit: common random numbers).
        params: the filter's configuration; ``scorer`` must be ``"field"`` (a ``ValueError``
            otherwise). Its ``likelihood.sigma_hit`` is replaced. ``score_correction=False``
            gives plain stop-gradient resampling (a biased gradient; for comparison).

    Returns:
        A :class:`FastSlamLikelihood`.

    Runs under ``jax.jit``, ``jax.grad`` and ``jax.vmap`` (over runs and keys). The extent check
    of :func:`jaxslam.fastslam.run` is off: read ``fastslam.run(...).fits`` once for the
    configuration if the grid may be too small. Static: the fields of ``params`` that are static.
    """
    _check(params)
    ls = jnp.asarray(log_sigma_hit)
    if ls.shape != () or not jnp.issubdtype(ls.dtype, jnp.floating):
        raise ValueError(
            f"log_sigma_hit: expected a float scalar (log of sigma_hit in metres), got shape "
            f"{ls.shape} dtype {ls.dtype}"
        )
    dtype = particles.poses.dtype
    sigma = jnp.exp(jnp.clip(ls, -12.0, 6.0)).astype(dtype)
    p = eqx.tree_at(lambda q: q.likelihood.sigma_hit, params, sigma)
    res = fastslam.run(particles, odometry, scans, key=key, params=p, check_extent=False)
    return FastSlamLikelihood(
        log_likelihood=jnp.sum(res.log_evidence),
        log_evidence=res.log_evidence,
        n_eff=res.n_eff,
        num_resamples=jnp.sum(res.resampled.astype(jnp.int32)),
        trajectory=res.trajectory,
    )


def fastslam_nll(
    log_sigma_hit: Float[ArrayLike, ""],
    data: tuple[sim.LaserRun, PRNGKey],
    *,
    params: fastslam.FastSlamParams,
    num_particles: int,
) -> Float[Array, ""]:
    """``−Σ_runs log Ẑ`` of :func:`fastslam_log_likelihood` over a batch of simulated laser
    runs: ``data = (runs, keys)``, both with a leading batch axis (one key per run, fixed across
    a fit). Each run starts ``num_particles`` particles at ``runs.poses[:, 0]`` with empty maps
    of ``params.spec`` and uses ``runs.odometry`` / ``runs.scans``. A ``loss(params, data)`` for
    :func:`jaxslam.fitting.gradient_descent` once the keywords are bound (``functools.partial``).

    Static: ``params``' static fields and ``num_particles``.
    """
    _check(params)
    runs, keys = data

    def one(run, k):
        p0 = fastslam.init_particles(num_particles, run.poses[0], params.spec, run.scans.shape[0])
        return fastslam_log_likelihood(
            log_sigma_hit, p0, run.odometry, run.scans, key=k, params=params
        ).log_likelihood

    return -jnp.sum(jax.vmap(one)(runs, keys))
