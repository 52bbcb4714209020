"""EKF measurement update for any observation function ``z = h(x) + v``, ``v ~ N(0, R)``."""

import math
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
from jaxtyping import Array, ArrayLike, Bool, Float

from .. import geometry, models
from ._gaussian import Gaussian

ObsFn = Callable[[Array], Array]
ResidualFn = Callable[[Array, Array], Array]


class UpdateInfo(eqx.Module):
    """Diagnostics of one measurement update (arrays only; a plain ``jax.jit`` can return it).

    For a masked update (``valid = False``) ``innovation``, ``nis`` and ``log_likelihood`` are 0
    and ``S`` is still ``H P Hᵀ + R`` at the (unchanged) prior.
    """

    innovation: Float[Array, " m"]  # ν = residual(z, h(μ)), e.g. [Δrange, wrapped Δbearing]
    S: Float[Array, "m m"]  # innovation covariance H P Hᵀ + R
    nis: Float[Array, ""]  # squared Mahalanobis distance νᵀ S⁻¹ ν (~ χ²_m when consistent)
    log_likelihood: Float[Array, ""]  # log N(ν; 0, S) = −½(νᵀS⁻¹ν + log det 2πS)
    valid: Bool[Array, ""]  # whether the update was applied


def _symmetrize(P: Float[Array, "n n"]) -> Float[Array, "n n"]:
    return 0.5 * (P + P.T)


def _check_update_args(name: str, mean: Array, cov: Array, z: Array, R: Array, m: int) -> None:
    """Shape checks at trace time (``ValueError`` naming the argument)."""
    n = mean.shape[0] if mean.ndim == 1 else -1
    if mean.ndim != 1 or cov.shape != (n, n):
        raise ValueError(
            f"{name}: belief must hold mean (n,) and cov (n, n), got {mean.shape} and {cov.shape}"
        )
    if z.shape != (m,):
        raise ValueError(
            f"{name}: z must have shape ({m},) like the predicted measurement, got {z.shape}"
        )
    if R.shape != (m, m):
        raise ValueError(f"{name}: R must have shape ({m}, {m}) to match z, got {R.shape}")
    for arg, a in (("z", z), ("R", R), ("belief.mean", mean)):
        if not jnp.issubdtype(a.dtype, jnp.floating):
            raise ValueError(f"{name}: {arg} must be floating point, got dtype {a.dtype}")


def _gaussian_update(
    mean: Float[Array, " n"],
    P: Float[Array, "n n"],
    nu: Float[Array, " m"],
    H: Float[Array, "m n"],
    R: Float[Array, "m m"],
    valid: Bool[Array, ""],
) -> tuple[Float[Array, " n"], Float[Array, "n n"], UpdateInfo]:
    """The shared Kalman update arithmetic, given the innovation ``ν`` and ``H``.

    ``S = H P Hᵀ + R = L Lᵀ`` (Cholesky), ``K = P Hᵀ S⁻¹`` by two triangular solves,
    ``μ' = μ + K ν``, ``P' = (I − K H) P (I − K H)ᵀ + K R Kᵀ`` (Joseph), symmetrised. Where
    ``valid`` is False the prior is returned unchanged and ``ν``, NIS and the log-likelihood are 0
    (``ν`` is zeroed *before* the arithmetic, so padded garbage never reaches a gradient).
    """
    dtype = mean.dtype
    m = nu.shape[0]
    nu = jnp.where(valid, nu, jnp.zeros_like(nu))
    PHt = P @ H.T
    S = _symmetrize(H @ PHt + R)
    L = jnp.linalg.cholesky(S)
    # K = P Hᵀ S⁻¹  <=>  S Kᵀ = H P  (S symmetric); solve with the Cholesky factor.
    Kt = jsl.cho_solve((L, True), PHt.T)
    K = Kt.T
    new_mean = mean + K @ nu
    I_KH = jnp.eye(mean.shape[0], dtype=dtype) - K @ H
    new_P = _symmetrize(I_KH @ P @ I_KH.T + K @ R @ K.T)
    w = jsl.solve_triangular(L, nu, lower=True)
    nis = jnp.sum(w * w)
    logdet = 2.0 * jnp.sum(jnp.log(jnp.diagonal(L)))
    ll = -0.5 * (nis + logdet + jnp.asarray(m * math.log(2.0 * math.pi), dtype))
    zero = jnp.zeros((), dtype)
    new_mean = jnp.where(valid, new_mean, mean)
    new_P = jnp.where(valid, new_P, P)
    info = UpdateInfo(
        innovation=nu,
        S=S,
        nis=jnp.where(valid, nis, zero),
        log_likelihood=jnp.where(valid, ll, zero),
        valid=valid,
    )
    return new_mean, new_P, info


def _as_valid(valid) -> Bool[Array, ""]:
    v = jnp.asarray(valid)
    if v.shape != () or v.dtype != jnp.bool_:
        raise ValueError(f"valid must be a boolean scalar, got shape {v.shape} dtype {v.dtype}")
    return v


def _ekf_update(obs_fn, belief, z, R, valid, residual_fn):
    """:func:`update` without input validation of ``R`` (used inside scans whose caller checked)."""
    mean, P = belief.mean, belief.cov
    z_hat = obs_fn(mean)
    _check_update_args("update", mean, P, z, R, z_hat.shape[0] if z_hat.ndim == 1 else -1)
    H = jax.jacfwd(obs_fn)(mean)
    # A padded z may hold anything (even NaN): replace it by the prediction, so ν = 0 there.
    z_safe = jnp.where(valid, z, jax.lax.stop_gradient(z_hat))
    nu = z_safe - z_hat if residual_fn is None else residual_fn(z_safe, z_hat)
    new_mean, new_P, info = _gaussian_update(mean, P, nu, H, R, valid)
    return Gaussian(mean=new_mean, cov=new_P), info


def update(
    obs_fn: ObsFn,
    belief: Gaussian,
    z: Float[ArrayLike, " m"],
    R: Float[ArrayLike, "m m"],
    *,
    valid: bool | Bool[ArrayLike, ""] = True,
    residual_fn: ResidualFn | None = None,
) -> tuple[Gaussian, UpdateInfo]:
    """EKF measurement update with ``z = h(x) + v``, ``v ~ N(0, R)``.

    ``H = ∂h/∂x`` at ``μ`` (``jax.jacfwd``), ``ν = residual(z, h(μ))``, ``S = H P Hᵀ + R``,
    ``K = P Hᵀ S⁻¹`` (Cholesky solve, no explicit inverse), ``μ' = μ + K ν``,
    ``P' = (I − K H) P (I − K H)ᵀ + K R Kᵀ`` (Joseph form, symmetrised).

    Args:
        obs_fn: ``h(x) -> ẑ`` of shape ``(m,)``, usually a closure over known quantities, e.g.
            ``lambda x: models.range_bearing(x, landmark)`` ([range, bearing]).
        belief: prior ``N(μ, P)`` over the ``n``-dim state.
        z: the measurement, shape ``(m,)`` (units of ``h``).
        R: measurement noise covariance ``(m, m)``; validated (symmetric, PD by Cholesky; a
            ``ValueError`` naming ``R``, or an ``equinox`` runtime error under ``jit``).
        valid: ``False`` marks a padded/masked measurement: an exact no-op (belief returned
            unchanged, NIS and log-likelihood 0), by ``jnp.where``, so it works under
            ``jit``/``vmap``.
        residual_fn: ``residual(z, ẑ) -> ν``; default ``z − ẑ``. Pass
            ``models.range_bearing_residual`` so bearing innovations are wrapped to [−π, π).

    Returns:
        ``(posterior, info)`` with :class:`UpdateInfo` (innovation, ``S``, NIS ``νᵀS⁻¹ν``, and the
        log-likelihood ``−½(νᵀS⁻¹ν + log det 2πS)``).

    The state is not wrapped (``θ`` of a pose may leave [−π, π) by ``K ν``); wrap in the caller
    where the state holds angles (:func:`localize` does). Differentiable in ``belief``, ``z``,
    ``R`` and anything ``obs_fn`` closes over; the masked branch passes zero gradient.

    Static arguments: ``obs_fn``, ``residual_fn`` (new function objects retrace under jit).
    Batch: ``jax.vmap(lambda b, z, p: update(lambda x: h(x, p), b, z, R))(beliefs, zs, landmarks)``.
    """
    z = jnp.asarray(z)
    R = models.validate_cov(R, "R")
    return _ekf_update(obs_fn, belief, z, R, _as_valid(valid), residual_fn)


def range_bearing_update(
    belief: Gaussian,
    z: Float[ArrayLike, "2"],
    landmark: Float[ArrayLike, "2"],
    R: Float[ArrayLike, "2 2"],
    *,
    valid: bool | Bool[ArrayLike, ""] = True,
) -> tuple[Gaussian, UpdateInfo]:
    """:func:`update` of a pose-first state ``[x, y, θ, ...]`` with a **[range, bearing]**
    measurement of a known landmark (world frame, metres): ``h = models.range_bearing(x[:3], p)``,
    bearing innovation wrapped (``models.range_bearing_residual``); ``θ`` of the posterior mean is
    wrapped to [−π, π).

    Static arguments: none. Batch: ``jax.vmap(range_bearing_update, in_axes=(0, 0, 0, None))``.
    """
    landmark = jnp.asarray(landmark)
    obs = lambda x: models.range_bearing(x[:3], landmark)
    post, info = update(obs, belief, z, R, valid=valid, residual_fn=models.range_bearing_residual)
    return _wrap_heading(post, info.valid), info


def _wrap_heading(b: Gaussian, valid: Bool[Array, ""]) -> Gaussian:
    """Wrap ``θ = mean[2]`` to [−π, π) after an applied update (untouched when masked, so a
    masked update stays bit-exact)."""
    theta = jnp.where(valid, geometry.wrap_angle(b.mean[2]), b.mean[2])
    return Gaussian(mean=b.mean.at[2].set(theta), cov=b.cov)
