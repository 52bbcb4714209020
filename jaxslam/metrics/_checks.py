"""Argument checks shared by the metrics (trace-time: they look at shapes and dtypes only)."""

import jax.numpy as jnp
from jaxtyping import Array


def as_float(x) -> Array:
    """``x`` as a JAX array, integer/bool input cast to the default float dtype."""
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.result_type(float))
    return x


def check_rows(x: Array, name: str, width: int, shape_text: str) -> None:
    """Raise ``ValueError`` naming ``name`` unless ``x`` has shape ``(n, width)``."""
    if x.ndim != 2 or x.shape[1] != width:
        raise ValueError(f"{name} must have shape {shape_text}, got {x.shape}")


def paired_rows(
    a, b, names: tuple[str, str], width: int, shape_text: str
) -> tuple[Array, Array, jnp.dtype]:
    """Row-matched inputs ``a``, ``b``: both ``(n, width)``, the same shape, one float dtype."""
    a, b = as_float(a), as_float(b)
    check_rows(a, names[0], width, shape_text)
    check_rows(b, names[1], width, shape_text)
    if a.shape != b.shape:
        raise ValueError(
            f"{names[0]} and {names[1]} must have the same shape, got {a.shape} and {b.shape}"
        )
    dtype = jnp.promote_types(a.dtype, b.dtype)
    return a.astype(dtype), b.astype(dtype), dtype


def check_valid(valid, n: int, name: str = "valid") -> Array:
    """Return ``valid`` as a bool array of shape ``(n,)`` (all true when ``None``)."""
    if valid is None:
        return jnp.ones((n,), dtype=bool)
    valid = jnp.asarray(valid)
    if valid.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},) to match the points, got {valid.shape}")
    if valid.dtype != jnp.bool_:
        raise ValueError(f"{name} must be a boolean mask, got dtype {valid.dtype}")
    return valid
