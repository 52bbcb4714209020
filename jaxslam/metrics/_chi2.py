"""The χ² quantile function in pure JAX (no SciPy at run time)."""

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.special import gammainc, gammaincc, gammaln, ndtri
from jaxtyping import Array, ArrayLike, Float

_MAX_ITERATIONS = 200


def chi2_ppf(
    p: Float[ArrayLike, "*batch"], dof: Float[ArrayLike, "*batch"]
) -> Float[Array, "*batch"]:
    """Quantile of the χ² distribution: the ``x`` with ``P(X ≤ x) = p`` for ``X ~ χ²_dof``.

    Solves ``P(k/2, x/2) = p`` (regularised lower incomplete gamma), or for ``p > 1/2`` the upper
    form ``Q(k/2, x/2) = 1 − p``, so upper-tail quantiles keep their accuracy. Newton steps act on
    the log of the tail probability: in ``log x`` for the lower tail, in ``x`` for the upper one
    (both nearly linear there), with ``f(x) = x^{k/2−1} e^{−x/2} / (2^{k/2} Γ(k/2))``. The start
    is Wilson–Hilferty, ``x₀ = k (1 − 2/(9k) + z √(2/(9k)))³`` with ``z = Φ⁻¹(p)``, or the
    small-``x`` expansion ``2 (p Γ(k/2 + 1))^{2/k}`` in the lower tail. Steps are safeguarded by
    the Laurent–Massart bracket ``[max(0, k − 2√(k L₀)), k + 2√(k L₁) + 2 L₁]``,
    ``L₀ = −log p``, ``L₁ = −log(1 − p)`` (bisection when a step leaves it) and stop below 4 ulp
    (at most 200 steps). Agrees with ``scipy.stats.chi2.ppf`` to ~1e-13 relative in float64 for
    ``dof`` in [1, 10⁴] and ``p`` in [1e-8, 1 − 1e-8] (tested); ~1e-5 in float32.

    ``p = 0`` gives 0 and ``p = 1`` gives ``inf``; ``p`` outside [0, 1] or ``dof ≤ 0`` gives NaN
    (elementwise, traceable; check inputs on the host when they are not traced).
    Not differentiable (a ``while_loop``); it is meant for bounds, not for losses.

    The result has the floating dtype of the inputs (the default float for integer inputs).

    Static arguments: none (``p`` and ``dof`` broadcast elementwise). When ``dof`` is a concrete
    (not traced) value equal to 2 everywhere — the range-bearing gates — the closed form
    ``−2 log(1 − p)`` is used instead of the iteration (same values to rounding, and no
    ``while_loop`` for XLA to compile).
    """
    if not isinstance(dof, jax.core.Tracer):
        d = np.asarray(dof)
        if d.size and np.all(d == 2):
            return _chi2_ppf_dof2(p, dof)
    return _chi2_ppf_iterative(p, dof)


def _chi2_ppf_dof2(p, dof) -> Array:
    """χ²₂ quantile in closed form: ``P(X ≤ x) = 1 − e^{−x/2}`` gives ``x = −2 log(1 − p)``."""
    p = jnp.asarray(p)
    dtype = jnp.promote_types(p.dtype, jnp.asarray(dof).dtype)
    if not jnp.issubdtype(dtype, jnp.floating):
        dtype = jnp.result_type(float)
    p, _ = jnp.broadcast_arrays(p.astype(dtype), jnp.asarray(dof, dtype))
    x = -2.0 * jnp.log1p(-jnp.clip(p, 0.0, 1.0))
    return jnp.where((p >= 0) & (p <= 1), x, jnp.asarray(jnp.nan, dtype))


@jax.jit
def _chi2_ppf_iterative(p, dof) -> Array:
    p = jnp.asarray(p)
    dof = jnp.asarray(dof)
    dtype = jnp.promote_types(p.dtype, dof.dtype)
    if not jnp.issubdtype(dtype, jnp.floating):
        dtype = jnp.result_type(float)  # integer inputs: the default float (x64 or not)
    p, dof = jnp.broadcast_arrays(p.astype(dtype), dof.astype(dtype))
    ok = (p > 0) & (p < 1) & (dof > 0)
    half = jnp.asarray(0.5, dtype)
    ps = jnp.where(ok, p, half)
    k = jnp.where(ok, dof, jnp.ones((), dtype))
    a = 0.5 * k
    upper = ps > half
    q = 1.0 - ps
    target = jnp.where(upper, q, ps)

    log_target = jnp.log(target)

    def newton_step(x):
        # Lower tail: solve log P(a, x/2) = log p by Newton in u = log x (log P is close to linear
        # in u as x -> 0). Upper tail: solve log Q(a, x/2) = log(1 - p) by Newton in x (log Q is
        # close to linear in x as x -> inf). Both residuals r increase with x.
        xs = jnp.maximum(x, jnp.finfo(dtype).tiny)
        half_x = 0.5 * xs
        log_pdf = (a - 1.0) * jnp.log(half_x) - half_x - gammaln(a) - jnp.log(2.0)
        P = gammainc(a, half_x)
        Q = gammaincc(a, half_x)
        tail = jnp.where(upper, Q, P)
        tail_safe = jnp.where(tail > 0, tail, jnp.ones_like(tail))
        log_tail = jnp.log(tail_safe)
        r = jnp.where(upper, log_target - log_tail, log_tail - log_target)
        r = jnp.where(tail > 0, r, jnp.where(upper, jnp.inf, -jnp.inf))
        dlog = jnp.exp(log_pdf - log_tail)  # f / tail, the derivative of the log tail in x
        x_up = xs - r / dlog
        x_lo = xs * jnp.exp(jnp.clip(-r / (xs * dlog), -50.0, 50.0))
        x_new = jnp.where(upper, x_up, x_lo)
        ok_step = jnp.isfinite(x_new) & (tail > 0) & (dlog > 0)
        return r, x_new, ok_step

    # Starting point: Wilson-Hilferty, or for the lower tail the small-x expansion
    # P(a, x/2) ≈ (x/2)^a / Γ(a + 1) when smaller (it bounds P from above, so its root lies below
    # the quantile and is accurate for small p).
    L0 = -jnp.log(ps)
    L1 = -jnp.log1p(-ps)
    lo = jnp.maximum(k - 2.0 * jnp.sqrt(k * L0), jnp.zeros((), dtype))
    hi = k + 2.0 * jnp.sqrt(k * L1) + 2.0 * L1
    z = ndtri(ps)
    c = 2.0 / (9.0 * k)
    x_wh = k * jnp.maximum(1.0 - c + z * jnp.sqrt(c), jnp.zeros((), dtype)) ** 3
    x_pow = 2.0 * jnp.exp((jnp.log(ps) + gammaln(a + 1.0)) / a)
    x0 = jnp.where(upper, x_wh, jnp.where(x_wh > 0, jnp.minimum(x_wh, x_pow), x_pow))
    x0 = jnp.where((x0 > lo) & (x0 < hi), x0, 0.5 * (lo + hi))
    rtol = 4.0 * jnp.finfo(dtype).eps

    def cond(state):
        it, _, _, _, done = state
        return (it < _MAX_ITERATIONS) & ~jnp.all(done)

    def body(state):
        it, x, lo, hi, done = state
        r, x_new, ok_step = newton_step(x)
        lo = jnp.where(r < 0, x, lo)
        hi = jnp.where(r > 0, x, hi)
        inside = ok_step & (x_new > lo) & (x_new < hi)
        x_new = jnp.where(inside, x_new, 0.5 * (lo + hi))
        x_new = jnp.where((r == 0) | done, x, x_new)
        converged = (
            (jnp.abs(x_new - x) <= rtol * jnp.abs(x)) | (r == 0) | (hi - lo <= rtol * jnp.abs(x))
        )
        return it + 1, x_new, lo, hi, done | converged

    done0 = ~ok
    _, x, _, _, _ = jax.lax.while_loop(cond, body, (jnp.asarray(0), x0, lo, hi, done0))
    nan = jnp.asarray(jnp.nan, dtype)
    valid_input = (p >= 0) & (p <= 1) & (dof > 0)
    out = jnp.where(ok, x, jnp.where(p == 0, jnp.zeros((), dtype), jnp.asarray(jnp.inf, dtype)))
    return jnp.where(valid_input, out, nan)
