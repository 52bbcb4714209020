"""Argument checks shared by the simulators (shapes always; values only when concrete)."""

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array


def float_array(name: str, value, shape: tuple[int | None, ...], what: str) -> Array:
    """``jnp.asarray(value)`` as a floating array of the given shape (``None`` = any size)."""
    a = jnp.asarray(value)
    if not jnp.issubdtype(a.dtype, jnp.floating):
        a = a.astype(jnp.zeros(()).dtype)
    if a.ndim != len(shape) or any(s is not None and s != n for s, n in zip(shape, a.shape)):
        want = (
            "("
            + ", ".join("N" if s is None else str(s) for s in shape)
            + ("," if len(shape) == 1 else "")
            + ")"
        )
        raise ValueError(f"{name} must have shape {want} as {what}, got shape {a.shape}")
    return a


def concrete(value) -> np.ndarray | None:
    """The value as a NumPy array when it is concrete (not traced), else ``None``."""
    if isinstance(value, jax.core.Tracer):
        return None
    try:
        return np.asarray(value)
    except (TypeError, jax.errors.ConcretizationTypeError):
        return None


def check_value(name: str, value, ok, what: str) -> None:
    """Raise ``ValueError`` naming ``name`` when a concrete ``value`` fails ``ok(np_array)``."""
    v = concrete(value)
    if v is not None and not bool(np.all(ok(v))):
        raise ValueError(f"{name} must be {what}, got {v.tolist()}")


def check_cov(name: str, value, n: int) -> None:
    """A concrete ``value`` must be a symmetric positive-definite (n, n) matrix.

    Positive definite means its Cholesky factorisation succeeds.
    """
    v = concrete(value)
    if v is None:
        return
    if not np.all(np.isfinite(v)) or not np.allclose(v, v.T, rtol=1e-6, atol=1e-12):
        raise ValueError(
            f"{name} must be a finite symmetric ({n}, {n}) covariance, got {v.tolist()}"
        )
    try:
        np.linalg.cholesky(v.astype(np.float64))
    except np.linalg.LinAlgError:
        raise ValueError(
            f"{name} must be positive definite (its Cholesky factorisation failed), "
            f"got {v.tolist()}"
        ) from None


def check_static_int(name: str, value, minimum: int, sets: str = "a shape") -> int:
    """``int(value)`` for an int (not a bool) ``>= minimum``, else a ``ValueError`` naming
    ``name``; ``sets`` says what the static value fixes (for the message)."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(
            f"{name} must be a Python int >= {minimum} (it is static: it sets {sets}), "
            f"got {value!r}"
        )
    return int(value)
