"""Gaussian noise helpers: covariance ``Σ``, information ``Λ = Σ⁻¹``, square-root information ``R``.

Square-root information follows gtsam's ``noiseModel.Gaussian.R()``: ``R`` is **upper triangular**
with a positive diagonal and ``Rᵀ R = Λ = Σ⁻¹``, so a residual ``r`` is whitened as ``r ↦ R r`` and
``‖R r‖² = rᵀ Σ⁻¹ r`` (the Mahalanobis distance). Every function works under ``jax.jit``,
``jax.vmap`` and ``jax.grad``, in float32 and float64.

Validation (shared by all functions, through :func:`validate_cov`): the matrix must be square and
2D (always a ``ValueError`` at call/trace time), finite, symmetric to a relative tolerance, and
positive definite **by a successful Cholesky factorisation** (CONVENTIONS.md: INTEL's information
matrices have eigenvalue ratios near 4e-12 and must pass in float64). For concrete input (NumPy or
non-traced JAX arrays) a failure raises ``ValueError``; under a JAX transformation it raises at run
time through ``equinox.error_if`` (an ``EqxRuntimeError``, or per ``EQX_ON_ERROR``). Messages name
the argument. None of these functions has static arguments.
"""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
from jaxtyping import Array, ArrayLike, Float


def _sym_rtol(dtype) -> float:
    # Relative asymmetry accepted: sqrt(eps) (1.5e-8 in float64, 3.5e-4 in float32) is far above
    # the round-off of products such as A Σ Aᵀ yet far below any meaningful asymmetry.
    return math.sqrt(float(jnp.finfo(dtype).eps))


def _validated_cholesky(
    m: Float[ArrayLike, "n n"], name: str, rtol: float | None, reverse: bool = False
) -> tuple[Float[Array, "n n"], Float[Array, "n n"]]:
    """Check ``m`` and return ``(m, G)`` with ``G`` the lower Cholesky factor of ``m`` (of the
    index-reversed ``m[::-1, ::-1]`` when ``reverse``), gated by the checks."""
    m = jnp.asarray(m)
    if m.ndim != 2 or m.shape[0] != m.shape[1] or m.shape[0] == 0:
        raise ValueError(
            f"{name} must be a square, non-empty 2D matrix (n, n), got shape {m.shape}"
        )
    if not jnp.issubdtype(m.dtype, jnp.floating):
        raise ValueError(f"{name} must be a floating-point matrix, got dtype {m.dtype}")
    tol = _sym_rtol(m.dtype) if rtol is None else rtol
    finite = jnp.all(jnp.isfinite(m))
    asym = jnp.max(jnp.abs(m - m.T))
    scale = jnp.max(jnp.abs(m))
    symmetric = asym <= tol * scale
    G = jnp.linalg.cholesky(m[::-1, ::-1] if reverse else m)
    pd = jnp.all(jnp.isfinite(G))
    msgs = [
        f"{name} contains NaN or inf",
        f"{name} is not symmetric (max |{name} - {name}ᵀ| > {tol:.3g} * max |{name}|)",
        f"{name} is not positive definite (its Cholesky factorisation failed)",
    ]
    bad = jnp.logical_not(finite & symmetric & pd)
    # Under vmap equinox reports the largest index over the batch, so passing elements get 0.
    index = jnp.where(bad, jnp.where(~finite, 0, jnp.where(~symmetric, 1, 2)), 0)
    return _raise_if((m, G), bad, index, msgs)


def _raise_if(x, bad, index, msgs):
    """``ValueError(msgs[index])`` now when ``bad`` is concrete, else ``equinox`` run-time error."""
    if isinstance(bad, jax.core.Tracer) or isinstance(index, jax.core.Tracer):
        return eqx.branched_error_if(x, bad, index, msgs)
    if bool(bad):
        raise ValueError(msgs[int(index)])
    return x


def validate_cov(
    cov: Float[ArrayLike, "n n"], name: str = "cov", *, rtol: float | None = None
) -> Float[Array, "n n"]:
    """Check that ``cov`` is a valid covariance (or information) matrix and return it.

    Checks, in order: shape ``(n, n)``; all entries finite; symmetric,
    ``max |cov - covᵀ| <= rtol * max |cov|``; positive definite, meaning
    ``jnp.linalg.cholesky(cov)`` succeeds (no eigenvalue-ratio limit: an ill-conditioned but PD
    matrix passes).

    Args:
        cov: the matrix, shape ``(n, n)``.
        name: the argument name used in error messages, e.g. ``"information matrix of edge 3"``.
        rtol: relative symmetry tolerance; default ``sqrt(eps)`` of the dtype (1.5e-8 float64,
            3.5e-4 float32).

    Returns:
        ``cov`` as a JAX array (under jit it carries the run-time check; use the returned value).

    Raises:
        ValueError: bad shape (always), or any failed check on concrete input. Under ``jax.jit`` /
            ``vmap`` / ``grad`` the value checks raise at run time via ``equinox.error_if``.

    Static arguments: ``name``, ``rtol``. Batch: ``jax.vmap(validate_cov)(covs)``.
    """
    return _validated_cholesky(cov, name, rtol)[0]


def _eye_like(m: Array) -> Array:
    return jnp.eye(m.shape[0], dtype=m.dtype)


def _spd_inverse(m: Float[ArrayLike, "n n"], name: str) -> Float[Array, "n n"]:
    m, G = _validated_cholesky(m, name, None)
    Ginv = jsl.solve_triangular(G, _eye_like(m), lower=True)
    inv = Ginv.T @ Ginv  # m⁻¹ = G⁻ᵀ G⁻¹
    return 0.5 * (inv + inv.T)


def cov_to_info(cov: Float[ArrayLike, "n n"]) -> Float[Array, "n n"]:
    """Information matrix ``Λ = Σ⁻¹`` of a covariance, via Cholesky ``Σ = G Gᵀ``: ``Λ = G⁻ᵀ G⁻¹``.

    ``cov`` is validated (see :func:`validate_cov`). The result is exactly symmetric.
    Static arguments: none. Batch: ``jax.vmap(cov_to_info)(covs)``.
    """
    return _spd_inverse(cov, "cov")


def info_to_cov(info: Float[ArrayLike, "n n"]) -> Float[Array, "n n"]:
    """Covariance ``Σ = Λ⁻¹`` of an information matrix, via Cholesky ``Λ = G Gᵀ``: ``Σ = G⁻ᵀ G⁻¹``.

    ``info`` is validated (see :func:`validate_cov`). The result is exactly symmetric.
    Static arguments: none. Batch: ``jax.vmap(info_to_cov)(infos)``.
    """
    return _spd_inverse(info, "info")


def sqrt_info_from_cov(cov: Float[ArrayLike, "n n"]) -> Float[Array, "n n"]:
    """Square-root information ``R`` of a covariance: upper triangular, ``Rᵀ R = Σ⁻¹`` (gtsam's
    ``noiseModel.Gaussian.Covariance(Σ).R()``).

    Computed without forming ``Σ⁻¹``: with ``P`` the index reversal, the lower Cholesky factor
    ``G`` of ``P Σ P`` gives ``Σ = U Uᵀ``, ``U = P G P`` upper triangular, and ``R = U⁻¹``. Whiten a
    residual with ``R @ r``; ``‖R r‖² = rᵀ Σ⁻¹ r``.

    ``cov`` is validated (see :func:`validate_cov`). Static arguments: none.
    Batch: ``jax.vmap(sqrt_info_from_cov)(covs)``.
    """
    cov, G = _validated_cholesky(cov, "cov", None, reverse=True)
    U = G[::-1, ::-1]
    return jsl.solve_triangular(U, _eye_like(cov), lower=False)


def sqrt_info_from_info(info: Float[ArrayLike, "n n"]) -> Float[Array, "n n"]:
    """Square-root information ``R`` of an information matrix: upper triangular, ``Rᵀ R = Λ``
    (``R = Gᵀ`` for the lower Cholesky factor ``Λ = G Gᵀ``; gtsam's
    ``noiseModel.Gaussian.Information(Λ).R()``).

    ``info`` is validated (see :func:`validate_cov`). Static arguments: none.
    Batch: ``jax.vmap(sqrt_info_from_info)(infos)``.
    """
    _, G = _validated_cholesky(info, "info", None)
    return G.T


def cov_from_sqrt_info(sqrt_info: Float[ArrayLike, "n n"]) -> Float[Array, "n n"]:
    """Covariance ``Σ = (Rᵀ R)⁻¹ = R⁻¹ R⁻ᵀ`` from a square-root information matrix ``R``.

    ``R`` need not be triangular: any square nonsingular ``R`` (e.g. a rotated one) works. The
    check is that ``R`` is square and finite and that the resulting ``Σ`` passes
    :func:`validate_cov` (a singular ``R`` fails it); errors name ``sqrt_info``.

    Static arguments: none. Batch: ``jax.vmap(cov_from_sqrt_info)(sqrt_infos)``.
    """
    R = jnp.asarray(sqrt_info)
    if R.ndim != 2 or R.shape[0] != R.shape[1] or R.shape[0] == 0:
        raise ValueError(
            f"sqrt_info must be a square, non-empty 2D matrix (n, n), got shape {R.shape}"
        )
    if not jnp.issubdtype(R.dtype, jnp.floating):
        raise ValueError(f"sqrt_info must be a floating-point matrix, got dtype {R.dtype}")
    finite = jnp.all(jnp.isfinite(R))
    Rinv = jnp.linalg.solve(R, _eye_like(R))
    cov = Rinv @ Rinv.T
    cov = 0.5 * (cov + cov.T)
    pd = jnp.all(jnp.isfinite(jnp.linalg.cholesky(cov)))
    msgs = [
        "sqrt_info contains NaN or inf",
        "sqrt_info is singular ((Rᵀ R)⁻¹ is not positive definite)",
    ]
    bad = ~(finite & pd)
    index = jnp.where(bad & finite, 1, 0)
    return _raise_if(cov, bad, index, msgs)


def diag_cov(sigmas: Float[ArrayLike, " n"]) -> Float[Array, "n n"]:
    """Diagonal covariance ``diag(σ²)`` from standard deviations ``σ`` (metres, radians, ...).

    ``sigmas`` must be a 1D array of positive finite values (``ValueError`` naming ``sigmas`` on
    concrete input; ``equinox.error_if`` under a transformation). Static arguments: none.
    """
    s = jnp.asarray(sigmas)
    if s.ndim != 1 or s.shape[0] == 0:
        raise ValueError(
            f"sigmas must be a non-empty 1D array of standard deviations, got shape {s.shape}"
        )
    if not jnp.issubdtype(s.dtype, jnp.floating):
        raise ValueError(f"sigmas must be floating point, got dtype {s.dtype}")
    ok = jnp.all(jnp.isfinite(s) & (s > 0))
    s = _raise_if(s, ~ok, 0, ["sigmas must be finite and > 0"])
    return jnp.diag(s * s)
