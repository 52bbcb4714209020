"""Small linear-algebra helpers shared by the sub-packages (private)."""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float


def psd_factor(cov: Float[Array, "n n"]) -> Float[Array, "n n"]:
    """``L`` with ``L Lᵀ = Q`` for a symmetric PSD ``Q`` (eigen-decomposition, so a singular ``Q``
    such as exact odometry ``Q = 0`` works, where a Cholesky factor would be NaN)."""
    lam, V = jnp.linalg.eigh(0.5 * (cov + cov.T))
    return V * jnp.sqrt(jnp.maximum(lam, 0.0))[None, :]
