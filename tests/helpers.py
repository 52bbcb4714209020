"""Test helpers shared across test files (oracles, finite differences, tree comparison)."""

import jax
import jax.numpy as jnp
import numpy as np


def tree_allclose(a, b, *, rtol=1e-8, atol=1e-10) -> bool:
    """True when two pytrees have the same structure and allclose leaves."""
    la, ta = jax.tree_util.tree_flatten(a)
    lb, tb = jax.tree_util.tree_flatten(b)
    if ta != tb:
        return False
    return all(
        np.allclose(np.asarray(x), np.asarray(y), rtol=rtol, atol=atol) for x, y in zip(la, lb)
    )


def finite_difference_jacobian(f, x, eps=1e-6):
    """Central finite-difference Jacobian of ``f`` at ``x`` (float64), an autodiff-free oracle."""
    x = jnp.asarray(x, dtype=jnp.float64)
    cols = []
    for k in range(x.size):
        e = jnp.zeros_like(x).reshape(-1).at[k].set(eps).reshape(x.shape)
        cols.append((jnp.asarray(f(x + e)) - jnp.asarray(f(x - e))).reshape(-1) / (2 * eps))
    return jnp.stack(cols, axis=-1)


def finite_difference_jvp(f, x, v, eps=1e-6):
    """Central finite-difference JVP ``(f(x + eps v) - f(x - eps v)) / (2 eps)``."""
    return (f(x + eps * v) - f(x - eps * v)) / (2 * eps)
