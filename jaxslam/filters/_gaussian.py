"""Gaussian belief container."""

import equinox as eqx
from jaxtyping import Array, Float


class Gaussian(eqx.Module):
    """A Gaussian belief ``N(mean, cov)`` over an ``n``-dimensional state (arrays only); stacked
    beliefs (a trajectory, a batch) carry leading axes on both fields.

    For a robot pose the state is ``(x, y, theta)`` in metres and radians.
    """

    mean: Float[Array, "*batch n"]
    cov: Float[Array, "*batch n n"]
