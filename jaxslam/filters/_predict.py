"""EKF prediction for any motion model ``x' = f(x, u, w)``, and dead reckoning built on it."""

from collections.abc import Callable

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ._gaussian import Gaussian

MotionFn = Callable[[Array, Array, Array], Array]


def _symmetrize(P: Float[Array, "n n"]) -> Float[Array, "n n"]:
    return 0.5 * (P + P.T)


def predict(
    motion_fn: MotionFn,
    belief: Gaussian,
    u: Float[Array, " nu"],
    Q: Float[Array, "nw nw"],
) -> Gaussian:
    """EKF prediction through a motion model with explicit noise ``w ~ N(0, Q)``.

    ``μ' = f(μ, u, 0)``, ``Σ' = A Σ Aᵀ + W Q Wᵀ`` with ``A = ∂f/∂x`` and ``W = ∂f/∂w`` from
    ``jax.jacfwd`` at ``(μ, u, 0)``; the result is symmetrised.

    Args:
        motion_fn: ``f(x, u, w) -> x'``, e.g. ``models.odometry_motion``.
        belief: the current Gaussian over the state.
        u: the control / odometry increment (units of the motion model).
        Q: covariance of the noise ``w`` (its size fixes ``w``'s dimension).

    Returns:
        The predicted Gaussian.

    Static arguments: ``motion_fn``. Batch: ``jax.vmap(lambda b, u: predict(f, b, u, Q))(bs, us)``.
    Differentiable in ``belief``, ``u`` and ``Q``.
    """
    w0 = jnp.zeros(Q.shape[0], dtype=belief.mean.dtype)
    mean = motion_fn(belief.mean, u, w0)
    A, W = jax.jacfwd(motion_fn, argnums=(0, 2))(belief.mean, u, w0)
    cov = A @ belief.cov @ A.T + W @ Q @ W.T
    return Gaussian(mean=mean, cov=_symmetrize(cov))


def dead_reckon(
    motion_fn: MotionFn,
    initial: Gaussian,
    controls: Float[Array, "num_steps nu"],
    Q: Float[Array, "num_steps nw nw"],
) -> Gaussian:
    """Integrate controls with :func:`predict` alone (no measurements): the belief of dead
    reckoning, whose covariance grows with every step.

    Returns a :class:`Gaussian` with stacked ``mean (num_steps + 1, n)`` and
    ``cov (num_steps + 1, n, n)``; index 0 is ``initial``. A ``lax.scan`` over steps.

    Static arguments: ``motion_fn``; the number of steps (a shape). Batch over Monte Carlo runs
    with ``jax.vmap(lambda c, q: dead_reckon(f, b0, c, q))(controls, Qs)``.
    """
    if controls.ndim != 2 or Q.ndim != 3 or Q.shape[0] != controls.shape[0]:
        raise ValueError(
            "dead_reckon: controls must be (num_steps, nu) and Q (num_steps, nw, nw) with the same "
            f"num_steps; got controls {controls.shape} and Q {Q.shape}"
        )

    def step(b, uq):
        u, q = uq
        nb = predict(motion_fn, b, u, q)
        return nb, nb

    _, traj = jax.lax.scan(step, initial, (controls, Q))
    mean = jnp.concatenate([initial.mean[None], traj.mean], axis=0)
    cov = jnp.concatenate([initial.cov[None], traj.cov], axis=0)
    return Gaussian(mean=mean, cov=cov)
