"""The linear Kalman filter: the EKF's special case ``f(x, u) = F x + B u``, ``h(x) = H x``."""

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from .. import models
from ._gaussian import Gaussian
from ._update import UpdateInfo, _as_valid, _gaussian_update, _symmetrize


class FilterResult(eqx.Module):
    """A filtered sequence (arrays only; a plain ``jax.jit`` can return it).

    Time convention (as :class:`jaxslam.sim.LandmarkRun`): step ``t`` predicts ``filtered[t]``
    with control ``t`` into ``predicted[t]`` and then updates it with measurement set ``t`` into
    ``filtered[t + 1]``; ``filtered[0]`` is the initial belief.
    """

    filtered: Gaussian  # mean (num_steps + 1, n), cov (num_steps + 1, n, n)
    predicted: Gaussian  # mean (num_steps, n), cov (num_steps, n, n)
    # Σ over the step's applied updates of log N(ν; 0, S)
    log_likelihood: Float[Array, " num_steps"]
    nis: Float[Array, " num_steps"]  # Σ over the step's applied updates of νᵀ S⁻¹ ν
    num_updates: Int[Array, " num_steps"]  # number of applied (valid) updates in the step

    @property
    def total_log_likelihood(self) -> Float[Array, ""]:
        """``Σ_t log p(z_t | z_{<t})``: the log marginal likelihood of all measurements."""
        return jnp.sum(self.log_likelihood, axis=-1)


def kf_predict(
    belief: Gaussian,
    F: Float[ArrayLike, "n n"],
    Q: Float[ArrayLike, "n n"],
    *,
    B: Float[ArrayLike, "n nu"] | None = None,
    u: Float[ArrayLike, " nu"] | None = None,
) -> Gaussian:
    """Linear Kalman prediction ``μ' = F μ + B u``, ``P' = F P Fᵀ + Q`` (symmetrised).

    ``B`` and ``u`` come together (both or neither). Static arguments: whether ``B``/``u`` are
    given. Batch: ``jax.vmap(lambda b: kf_predict(b, F, Q))(beliefs)``.
    """
    F, Q = jnp.asarray(F), jnp.asarray(Q)
    n = belief.mean.shape[0]
    if F.shape != (n, n) or Q.shape != (n, n):
        raise ValueError(f"kf_predict: F and Q must be ({n}, {n}), got {F.shape} and {Q.shape}")
    if (B is None) != (u is None):
        raise ValueError("kf_predict: pass both B and u, or neither")
    mean = F @ belief.mean
    if B is not None:
        B, u = jnp.asarray(B), jnp.asarray(u)
        if B.ndim != 2 or B.shape[0] != n or u.shape != (B.shape[1],):
            raise ValueError(
                f"kf_predict: B must be ({n}, nu) and u (nu,), got {B.shape} and {u.shape}"
            )
        mean = mean + B @ u
    return Gaussian(mean=mean, cov=_symmetrize(F @ belief.cov @ F.T + Q))


def kf_update(
    belief: Gaussian,
    z: Float[ArrayLike, " m"],
    H: Float[ArrayLike, "m n"],
    R: Float[ArrayLike, "m m"],
    *,
    valid: bool | Bool[ArrayLike, ""] = True,
) -> tuple[Gaussian, UpdateInfo]:
    """Linear Kalman update with ``z = H x + v``, ``v ~ N(0, R)``.

    ``ν = z − H μ``, ``S = H P Hᵀ + R``, ``K = P Hᵀ S⁻¹`` (Cholesky solve), ``μ' = μ + K ν``,
    ``P' = (I − K H) P (I − K H)ᵀ + K R Kᵀ`` (Joseph form). Same arithmetic and
    :class:`UpdateInfo` as :func:`update`; ``valid = False`` is an exact no-op. ``R`` is
    validated (``ValueError`` naming ``R``).

    Static arguments: none. Batch: ``jax.vmap(lambda b, z: kf_update(b, z, H, R))(beliefs, zs)``.
    """
    z, H = jnp.asarray(z), jnp.asarray(H)
    R = models.validate_cov(R, "R")
    n = belief.mean.shape[0]
    m = z.shape[0] if z.ndim == 1 else -1
    if z.ndim != 1 or H.shape != (m, n) or R.shape != (m, m):
        raise ValueError(
            f"kf_update: need z (m,), H (m, {n}), R (m, m); got {z.shape}, {H.shape}, {R.shape}"
        )
    valid = _as_valid(valid)
    z_safe = jnp.where(valid, z, H @ belief.mean)
    nu = z_safe - H @ belief.mean
    mean, cov, info = _gaussian_update(belief.mean, belief.cov, nu, H, R, valid)
    return Gaussian(mean=mean, cov=cov), info


def kalman_filter(
    initial: Gaussian,
    zs: Float[ArrayLike, "num_steps m"],
    F: Float[ArrayLike, "n n"],
    H: Float[ArrayLike, "m n"],
    Q: Float[ArrayLike, "n n"],
    R: Float[ArrayLike, "m m"],
    *,
    B: Float[ArrayLike, "n nu"] | None = None,
    controls: Float[ArrayLike, "num_steps nu"] | None = None,
    valid: Bool[ArrayLike, " num_steps"] | None = None,
) -> FilterResult:
    """Run a linear Kalman filter over a sequence: per step :func:`kf_predict` then
    :func:`kf_update` (a ``lax.scan``).

    Model: ``x_{t+1} = F x_t + B u_t + w_t``, ``w ~ N(0, Q)``; ``z_t = H x_{t+1} + v_t``,
    ``v ~ N(0, R)`` (measurement ``t`` is taken after control ``t``, see :class:`FilterResult`).
    ``valid[t] = False`` skips update ``t`` (its log-likelihood is 0).

    Returns a :class:`FilterResult`; ``result.total_log_likelihood`` is ``log p(z_{0:T-1})``.

    Static arguments: whether ``B``/``controls``/``valid`` are given; shapes.
    Batch over sequences: ``jax.vmap(lambda zs: kalman_filter(b0, zs, F, H, Q, R))(zs_batch)``.
    """
    zs = jnp.asarray(zs)
    T = zs.shape[0]
    if zs.ndim != 2:
        raise ValueError(f"kalman_filter: zs must be (num_steps, m), got {zs.shape}")
    if (B is None) != (controls is None):
        raise ValueError("kalman_filter: pass both B and controls, or neither")
    if controls is not None:
        controls = jnp.asarray(controls)
        if controls.ndim != 2 or controls.shape[0] != T:
            raise ValueError(f"kalman_filter: controls must be ({T}, nu), got {controls.shape}")
    valid = jnp.ones((T,), dtype=bool) if valid is None else jnp.asarray(valid)
    if valid.shape != (T,) or valid.dtype != jnp.bool_:
        raise ValueError(
            f"kalman_filter: valid must be a boolean ({T},) mask, got {valid.shape} {valid.dtype}"
        )
    R = models.validate_cov(R, "R")

    def step(b, xs):
        z, u, ok = xs
        pred = kf_predict(b, F, Q) if u is None else kf_predict(b, F, Q, B=B, u=u)
        post, info = kf_update(pred, z, H, R, valid=ok)
        return post, (post, pred, info)

    _, (post, pred, info) = jax.lax.scan(step, initial, (zs, controls, valid))
    filtered = Gaussian(
        mean=jnp.concatenate([initial.mean[None], post.mean]),
        cov=jnp.concatenate([initial.cov[None], post.cov]),
    )
    return FilterResult(
        filtered=filtered,
        predicted=pred,
        log_likelihood=info.log_likelihood,
        nis=info.nis,
        num_updates=info.valid.astype(jnp.int32),
    )
