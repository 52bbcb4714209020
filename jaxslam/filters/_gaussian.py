"""Gaussian belief container."""

import equinox as eqx
from jaxtyping import Array, Float


class Gaussian(eqx.Module):
    """A Gaussian belief ``N(mean, cov)`` over an ``n``-dimensional state (arrays only).

    For a robot pose the state is ``(x, y, theta)`` in metres and radians.
    """

    mean: Float[Array, " n"]
    cov: Float[Array, "n n"]
