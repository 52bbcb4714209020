"""Filter consistency: NEES, NIS and χ² bounds on their averages."""

import functools
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
from jax.scipy.linalg import cho_factor, solve_triangular
from jaxtyping import Array, ArrayLike, Bool, Float

from .. import geometry
from ._checks import as_float as _as_float
from ._chi2 import chi2_ppf


def _mahalanobis(e: Array, P: Array, who: str, pname: str) -> Array:
    L, _ = cho_factor(P, lower=True)
    y = solve_triangular(L, e, lower=True)
    out = jnp.sum(y * y)
    return eqx.error_if(
        out,
        ~jnp.isfinite(out),
        f"{who}: {pname} is not symmetric positive definite (its Cholesky factorisation "
        "failed) or the error is not finite",
    )


@functools.partial(jax.jit, static_argnames="angle_indices")
def _nees_jit(x: Array, xh: Array, P: Array, angle_indices: tuple[int, ...]) -> Array:
    e = x - xh
    if angle_indices:
        ia = jnp.asarray(angle_indices)
        e = e.at[ia].set(geometry.wrap_angle(e[ia]))
    return _mahalanobis(e, P, "nees", "P")


@jax.jit
def _nis_jit(nu: Array, S: Array) -> Array:
    return _mahalanobis(nu, S, "nis", "S")


def nees(
    x_true: Float[ArrayLike, " d"],
    x_est: Float[ArrayLike, " d"],
    P: Float[ArrayLike, "d d"],
    *,
    angle_indices: Sequence[int] = (2,),
) -> Float[Array, ""]:
    """Normalised estimation error squared ``ε = eᵀ P⁻¹ e`` with ``e = x − x̂``.

    The components listed in ``angle_indices`` are wrapped, ``e_k = wrap(x_k − x̂_k)``; the
    default ``(2,)`` is the heading of a pose-first state ``[x, y, θ, …]`` (EKF-SLAM's layout):
    pass ``()`` for a state without angles. ``P⁻¹ e`` is a Cholesky solve ``P = L Lᵀ``,
    ``ε = ‖L⁻¹ e‖²``, never an explicit inverse. For a consistent filter ``ε ~ χ²_d``, mean ``d``.

    A ``P`` that is not positive definite (or a non-finite error) raises a runtime error, also
    under ``jit``/``vmap`` (``equinox.error_if``), instead of returning NaN.

    Args:
        x_true: the true state. x_est: the estimate. P: the estimate's covariance ``d × d``.
        angle_indices: state components that are angles in radians (static).

    Static arguments: ``angle_indices`` and the shapes.
    Batch with ``jax.vmap(nees)(x_trues, x_ests, Ps)`` (e.g. over time steps or runs).
    """
    x = _as_float(x_true)
    xh = _as_float(x_est)
    P = _as_float(P)
    if x.ndim != 1:
        raise ValueError(f"nees: x_true must be a 1-D state vector, got shape {x.shape}")
    if xh.shape != x.shape:
        raise ValueError(f"nees: x_est must have shape {x.shape} like x_true, got {xh.shape}")
    d = x.shape[0]
    idx = tuple(int(k) for k in angle_indices)
    for k in idx:
        if not 0 <= k < d:
            raise ValueError(f"nees: angle_indices entry {k} is outside the state dimension {d}")
    if P.shape != (d, d):
        raise ValueError(f"nees: P must have shape ({d}, {d}) to match the state, got {P.shape}")
    dtype = jnp.promote_types(jnp.promote_types(x.dtype, xh.dtype), P.dtype)
    return _nees_jit(x.astype(dtype), xh.astype(dtype), P.astype(dtype), idx)


def nis(innovation: Float[ArrayLike, " m"], S: Float[ArrayLike, "m m"]) -> Float[Array, ""]:
    """Normalised innovation squared ``νᵀ S⁻¹ ν`` (Cholesky solve), ``~ χ²_m`` when consistent.

    ``ν = z − h(x̂)`` must already have its bearing components wrapped (the filter's innovation);
    ``S = H P Hᵀ + R`` is the innovation covariance. A non-PD ``S`` raises at run time, also under
    ``jit`` (``equinox.error_if``).

    Static arguments: shapes only. Batch with ``jax.vmap(nis)(innovations, Ss)``.
    """
    nu = _as_float(innovation)
    S = _as_float(S)
    if nu.ndim != 1:
        raise ValueError(f"nis: innovation must be a 1-D vector, got shape {nu.shape}")
    dtype = jnp.promote_types(nu.dtype, S.dtype)
    d = nu.shape[0]
    if S.shape != (d, d):
        raise ValueError(
            f"nis: S must have shape ({d}, {d}) to match the innovation, got {S.shape}"
        )
    return _nis_jit(nu.astype(dtype), S.astype(dtype))


class Chi2Interval(eqx.Module):
    """A two-sided χ² acceptance interval ``[lower, upper]`` for an average of NEES/NIS values."""

    lower: Float[Array, ""]
    upper: Float[Array, ""]


def chi2_interval(
    num_runs: int | ArrayLike, dim: int | ArrayLike, alpha: float | ArrayLike = 0.05
) -> Chi2Interval:
    """The two-sided ``(1 − α)`` interval of the average of ``N`` independent ``χ²_d`` values.

    If ``ε_1, …, ε_N ~ χ²_d`` independently then ``Σ ε_r ~ χ²_{N d}``, so the average NEES (or NIS)
    over ``N`` Monte Carlo runs lies in

        [χ²_{N d}(α/2) / N,  χ²_{N d}(1 − α/2) / N]

    with probability ``1 − α`` (Bar-Shalom, Li & Kirubarajan, §5.4). ``χ²_k(p)`` is
    :func:`chi2_ppf` (pure JAX, no SciPy).

    Args:
        num_runs: ``N ≥ 1``, the number of runs averaged at each step.
        dim: ``d ≥ 1``, the dimension of the state (NEES) or innovation (NIS).
        alpha: the total tail probability, e.g. 0.05 for a 95% interval.

    Static arguments: none. Out-of-range inputs give NaN bounds when traced and a ValueError when
    given as Python numbers.
    """
    for value, name, low in ((num_runs, "num_runs", 1), (dim, "dim", 1)):
        if isinstance(value, (int, float)) and not isinstance(value, bool) and value < low:
            raise ValueError(f"chi2_interval: {name} must be >= {low}, got {value}")
    if isinstance(alpha, (int, float)) and not 0 < alpha < 1:
        raise ValueError(f"chi2_interval: alpha must be in (0, 1), got {alpha}")
    dtype = jnp.result_type(float)
    N = jnp.asarray(num_runs).astype(dtype)
    d = jnp.asarray(dim).astype(dtype)
    a = jnp.asarray(alpha).astype(dtype)
    k = N * d
    return Chi2Interval(lower=chi2_ppf(0.5 * a, k) / N, upper=chi2_ppf(1.0 - 0.5 * a, k) / N)


@jax.jit
def fraction_inside(
    values: Float[ArrayLike, " num_steps"],
    interval: Chi2Interval,
    valid: Bool[ArrayLike, " num_steps"] | None = None,
) -> Float[Array, ""]:
    """Fraction of the valid steps whose value lies in ``[interval.lower, interval.upper]``.

    Typically ``values`` is the run-averaged NEES per time step; a consistent filter has about
    ``1 − α`` of its steps inside. With no valid step the result is 0. Static arguments: shapes.
    """
    v = _as_float(values)
    if v.ndim != 1:
        raise ValueError(
            f"fraction_inside: values must be 1-D (one value per step), got shape {v.shape}"
        )
    if valid is None:
        m = jnp.ones(v.shape, dtype=bool)
    else:
        m = jnp.asarray(valid)
        if m.shape != v.shape or m.dtype != jnp.bool_:
            raise ValueError(
                f"fraction_inside: valid must be a boolean mask of shape {v.shape}, "
                f"got {m.shape} {m.dtype}"
            )
    lo = jnp.asarray(interval.lower).astype(v.dtype)
    hi = jnp.asarray(interval.upper).astype(v.dtype)
    inside = m & (v >= lo) & (v <= hi)
    count = jnp.sum(m.astype(v.dtype))
    return jnp.sum(inside.astype(v.dtype)) / jnp.maximum(count, jnp.ones((), v.dtype))
