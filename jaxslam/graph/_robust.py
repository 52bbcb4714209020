"""Robust kernels (M-estimators) for pose-graph edges, as gtsam's ``noiseModel.Robust``.

A robust edge replaces its Gaussian cost ``½ e²`` (``e = ‖r‖``, the norm of the whitened
residual ``r = L · Logmap(between(z, between(x_i, x_j)))``) by a kernel ``ρ(e)``; iteratively
reweighted least squares (IRLS) linearises it as a Gaussian edge whose whitened residual and
Jacobian are scaled by ``√w(e)``, ``w(e) = ρ'(e)/e``, evaluated at the linearisation point.
Formulas (threshold ``k``; gtsam 4.3's ``noiseModel.mEstimator`` ``loss`` and ``weight``):

========================  ==============================================  ======================
kind                      ρ(e)                                            w(e)
========================  ==============================================  ======================
``huber``                 ``e²/2`` (e ≤ k), ``k e − k²/2`` (e > k)         ``1``, ``k/e``
``cauchy``                ``(k²/2) log(1 + e²/k²)``                        ``k²/(k² + e²)``
``gemanmcclure``          ``(k²/2) e²/(k² + e²)``                          ``k⁴/(k² + e²)²``
``dcs``                   ``e²/2`` (e² ≤ k), ``k(3e² − k)/(2(k + e²))``    ``1``, ``(2k/(k + e²))²``
========================  ==============================================  ======================

(DCS, dynamic covariance scaling, Agarwal et al. ICRA 2013: its threshold ``Φ = k`` is compared
with ``e²``, not ``e``.) Every kernel has ``ρ(e) = e²/2 + O(e⁴)`` near 0 and ``w(0) = 1``.

The kernels are computed from ``s = e²`` so that nothing divides by or takes the square root of
zero: the branches are guarded with the double-``where`` idiom and ``log1p(u)/u`` uses its series
for tiny ``u``, so values and derivatives are finite everywhere, including ``e = 0``.
"""

from __future__ import annotations

import math
import numbers
from typing import Literal

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

#: kernel names accepted by :class:`Robust` (and the CLI's ``--robust KIND:THRESHOLD``).
KINDS = ("huber", "cauchy", "gemanmcclure", "dcs")

RobustKind = Literal["huber", "cauchy", "gemanmcclure", "dcs"]


class Robust(eqx.Module):
    """A robust kernel applied to each edge's whitened residual norm (gtsam ``noiseModel.Robust``).

    ``Robust("huber", 1.0)``; ``kind`` is one of :data:`KINDS` and ``threshold`` the kernel's
    ``k`` (> 0, in whitened units — σ's of the edge). Both are static (hashable; a different
    kernel recompiles the solvers that take it). See the module docstring for ``ρ`` and ``w``.

    Methods take ``e = ‖r‖ ≥ 0`` (gtsam's ``loss(e)``/``weight(e)``) or ``s = e²`` (the ``*_sq``
    forms, which the solvers use; smooth at ``s = 0``). All are elementwise on arrays and keep the
    input's floating dtype.
    """

    kind: str = eqx.field(static=True)
    threshold: float = eqx.field(static=True)

    def __init__(self, kind: RobustKind, threshold: float):
        if not isinstance(kind, str) or kind.lower() not in KINDS:
            raise ValueError(f"kind: expected one of {', '.join(KINDS)}, got {kind!r}")
        if isinstance(threshold, bool | np.bool_) or not isinstance(threshold, numbers.Real):
            raise ValueError(f"threshold: expected a positive number, got {threshold!r}")
        if not (math.isfinite(float(threshold)) and float(threshold) > 0):
            raise ValueError(f"threshold: expected a finite number > 0, got {threshold!r}")
        if not 1e-15 <= float(threshold) <= 1e15:
            # k² must stay a normal float32 number: the kernels square the threshold
            raise ValueError(f"threshold: expected a value in [1e-15, 1e15], got {threshold!r}")
        self.kind = kind.lower()
        self.threshold = float(threshold)

    # -- functions of s = e² -------------------------------------------------------------------

    def loss_sq(self, s: Float[ArrayLike, "*shape"]) -> Float[Array, "*shape"]:
        """``ρ(√s)``: the robust cost of an edge with squared whitened norm ``s``."""
        s = _as_float(s)
        k = jnp.asarray(self.threshold, s.dtype)
        if self.kind == "huber":
            big = s > k * k
            s_big = jnp.where(big, s, k * k)  # double where: sqrt never sees 0
            return jnp.where(big, k * jnp.sqrt(s_big) - 0.5 * k * k, 0.5 * s)
        if self.kind == "cauchy":
            return 0.5 * k * k * jnp.log1p(s / (k * k))
        if self.kind == "gemanmcclure":
            return 0.5 * k * k * s / (k * k + s)
        # dcs
        big = s > k
        return jnp.where(big, k * (3.0 * s - k) / (2.0 * (k + s)), 0.5 * s)

    def weight_sq(self, s: Float[ArrayLike, "*shape"]) -> Float[Array, "*shape"]:
        """``w(√s) = ρ'(e)/e``: the IRLS weight of an edge with squared whitened norm ``s``."""
        s = _as_float(s)
        k = jnp.asarray(self.threshold, s.dtype)
        one = jnp.ones_like(s)
        if self.kind == "huber":
            big = s > k * k
            s_big = jnp.where(big, s, k * k)
            return jnp.where(big, k / jnp.sqrt(s_big), one)
        if self.kind == "cauchy":
            return k * k / (k * k + s)
        if self.kind == "gemanmcclure":
            d = k * k + s
            return (k * k) * (k * k) / (d * d)
        big = s > k
        f = 2.0 * k / (k + s)
        return jnp.where(big, f * f, one)

    def ratio_sq(self, s: Float[ArrayLike, "*shape"]) -> Float[Array, "*shape"]:
        """``2ρ(√s)/s`` (1 at ``s = 0``): scaling ``r`` by its square root gives a residual whose
        ``½‖·‖²`` is exactly ``ρ`` — the form the dense :func:`graph.solve` minimises."""
        s = _as_float(s)
        k = jnp.asarray(self.threshold, s.dtype)
        one = jnp.ones_like(s)
        if self.kind == "huber":
            big = s > k * k
            s_big = jnp.where(big, s, k * k)
            return jnp.where(big, (2.0 * k * jnp.sqrt(s_big) - k * k) / s_big, one)
        if self.kind == "cauchy":
            u = s / (k * k)
            small = u < 1e-5
            u_safe = jnp.where(small, one, u)
            series = 1.0 - u / 2.0 + u * u / 3.0  # log1p(u)/u, error < u³/4
            return jnp.where(small, series, jnp.log1p(u_safe) / u_safe)
        if self.kind == "gemanmcclure":
            return k * k / (k * k + s)
        big = s > k
        s_big = jnp.where(big, s, k)
        return jnp.where(big, k * (3.0 * s_big - k) / (s_big * (k + s_big)), one)

    # -- gtsam's API: functions of e -----------------------------------------------------------

    def loss(self, e: Float[ArrayLike, "*shape"]) -> Float[Array, "*shape"]:
        """``ρ(e)`` of the whitened residual norm ``e ≥ 0`` (gtsam ``mEstimator.loss``)."""
        e = _as_float(e)
        return self.loss_sq(e * e)

    def weight(self, e: Float[ArrayLike, "*shape"]) -> Float[Array, "*shape"]:
        """``w(e) = ρ'(e)/e`` of the whitened residual norm ``e ≥ 0`` (gtsam
        ``mEstimator.weight``)."""
        e = _as_float(e)
        return self.weight_sq(e * e)

    def whiten(
        self,
        r: Float[Array, "m d"],
        J_i: Float[Array, "m d 3"],
        J_j: Float[Array, "m d 3"],
    ) -> tuple[Float[Array, "m d"], Float[Array, "m d 3"], Float[Array, "m d 3"]]:
        """gtsam's ``Robust::WhitenSystem`` for ``m`` factors: each whitened residual and its
        two Jacobian blocks scaled by ``√w(‖r‖)`` (IRLS weights at the linearisation point)."""
        sw = jnp.sqrt(self.weight_sq(jnp.sum(r * r, axis=-1)))
        return r * sw[:, None], J_i * sw[:, None, None], J_j * sw[:, None, None]

    def __str__(self) -> str:
        return f"{self.kind}:{self.threshold:g}"


def _as_float(x) -> Array:
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(float)
    return x


def parse_robust(spec: str) -> Robust:
    """Parse ``"KIND:THRESHOLD"`` (e.g. ``"huber:1.0"``, case-insensitive kind) into a
    :class:`Robust`; the CLI's ``--robust`` format.

    Raises:
        ValueError: naming the spec, when the form, the kind or the threshold is wrong.
    """
    if not isinstance(spec, str) or spec.count(":") != 1:
        raise ValueError(
            f"robust kernel {spec!r}: expected KIND:THRESHOLD with KIND one of "
            f"{'|'.join(KINDS)}, e.g. huber:1.0"
        )
    kind, _, value = spec.partition(":")
    kind = kind.strip().lower()
    if kind not in KINDS:
        raise ValueError(
            f"robust kernel {spec!r}: unknown kind {kind!r}, expected one of {'|'.join(KINDS)}"
        )
    try:
        k = float(value)
    except ValueError:
        raise ValueError(f"robust kernel {spec!r}: threshold {value!r} is not a number") from None
    if not (math.isfinite(k) and k > 0):
        raise ValueError(f"robust kernel {spec!r}: threshold must be a finite number > 0")
    return Robust(kind, k)  # type: ignore[arg-type]
