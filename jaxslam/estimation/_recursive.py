"""Robust recursive (on-line) mean and variance with rejection of unlikely samples."""

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.scipy.special as jsp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float


class RunningStats(eqx.Module):
    """On-line mean and variance of the samples accepted so far.

    ``var`` is the population (maximum-likelihood, ``ddof = 0``) variance ``(1/i) Σ (r_k − x)²``
    of the ``i = count`` accepted samples; ``sample_var`` is the unbiased ``ddof = 1`` one.
    """

    count: Float[Array, ""]
    mean: Float[Array, ""]
    var: Float[Array, ""]

    @property
    def sample_var(self) -> Float[Array, ""]:
        """Unbiased variance ``var · i / (i − 1)`` (NaN-free: 0 while ``i < 2``)."""
        i = self.count
        big = i > 1
        return jnp.where(big, self.var * i / jnp.where(big, i - 1, jnp.ones_like(i)), 0 * i)


class RobustTrace(eqx.Module):
    """Per-sample trace of :func:`robust_mean_var`: the estimate *after* each sample.

    ``accepted[k]`` says whether sample ``k`` entered the estimate and ``p_value[k]`` is its
    two-sided tail probability ``2 (1 − Φ(|r_k − x| / σ))`` under the estimate before it (1 while
    the gate is not yet active or the sample is invalid).
    """

    mean: Float[Array, " num_samples"]
    var: Float[Array, " num_samples"]
    count: Float[Array, " num_samples"]
    accepted: Bool[Array, " num_samples"]
    p_value: Float[Array, " num_samples"]


def init_stats(*, dtype=None) -> RunningStats:
    """Empty statistics (``count = mean = var = 0``). Static arguments: ``dtype``."""
    z = jnp.zeros((), dtype or jnp.zeros(()).dtype)
    return RunningStats(count=z, mean=z, var=z)


def _check_params(p_reject, min_samples) -> None:
    for name, v, ok, what in (
        ("p_reject", p_reject, lambda x: 0 <= x < 1, "in [0, 1)"),
        ("min_samples", min_samples, lambda x: x >= 2, ">= 2 (σ needs two samples)"),
    ):
        if isinstance(v, jax.core.Tracer):
            continue
        a = np.asarray(v)
        if a.shape != () or not np.isfinite(a) or not ok(float(a)):
            raise ValueError(f"{name} must be a scalar {what}, got {v!r}")


def update_stats(
    stats: RunningStats,
    sample: Float[ArrayLike, ""],
    *,
    p_reject: float | Float[ArrayLike, ""] = 0.01,
    min_samples: int | Float[ArrayLike, ""] = 10,
    valid: bool | Bool[ArrayLike, ""] = True,
) -> tuple[RunningStats, Bool[Array, ""], Float[Array, ""]]:
    """One robust recursive update: gate the sample, then fold it into the mean and variance.

    Gate: once ``count ≥ min_samples``, the sample ``r`` is rejected when its two-sided p-value
    under ``N(x, σ²)`` is below ``p_reject``: ``p = 2 (1 − Φ(|r − x| / σ)) = erfc(|r − x| /
    (σ √2)) < p_reject`` (for 1 %: ``|r − x| > 2.576 σ``). With ``σ = 0`` any ``r ≠ x`` has
    ``p = 0``. Accepted samples update, with ``i = count + 1``,

    ``x(i) = x(i−1) (i−1)/i + r/i`` and ``σ²(i) = (i−1)/i · σ²(i−1) + (r − x(i))² / (i−1)``
    (``σ²(1) = 0``), which is exactly the population variance ``np.var(accepted, ddof=0)``.
    (The variant ``… + (r − x(i))²/i`` misses a factor ``i/(i−1)`` in each increment, since
    ``r − x(i−1) = i/(i−1) · (r − x(i))``; it equals neither ``ddof = 0`` nor ``ddof = 1``.)
    Rejected or invalid samples leave the statistics unchanged.

    Args:
        stats: current :class:`RunningStats`.
        sample: the new scalar measurement (e.g. a range in metres).
        p_reject: rejection level of the two-sided test; 0 disables rejection.
        min_samples: accepted samples needed before the gate is active (≥ 2).
        valid: False skips the sample (padding).

    Returns:
        ``(new_stats, accepted, p_value)``.

    Static arguments: none (every argument may be traced).
    """
    _check_params(p_reject, min_samples)
    dtype = stats.mean.dtype
    r = jnp.asarray(sample).astype(dtype)
    if r.shape != ():
        raise ValueError(f"sample must be a scalar, got shape {r.shape}")
    count, mean, var = stats.count, stats.mean, stats.var
    d = jnp.abs(r - mean)
    sigma = jnp.sqrt(jnp.maximum(var, 0 * var))
    pos = sigma > 0
    sigma_safe = jnp.where(pos, sigma, jnp.ones_like(sigma))
    p_gauss = jsp.erfc(d / (sigma_safe * jnp.sqrt(jnp.asarray(2.0, dtype))))
    p_value = jnp.where(pos, p_gauss, jnp.where(d == 0, jnp.ones_like(d), jnp.zeros_like(d)))
    gate = count >= jnp.asarray(min_samples).astype(dtype)
    p_value = jnp.where(gate & valid, p_value, jnp.ones_like(p_value))
    accept = jnp.asarray(valid) & ~(p_value < jnp.asarray(p_reject).astype(dtype))
    i = count + 1
    new_mean = mean * ((i - 1) / i) + r / i
    im1 = jnp.where(i > 1, i - 1, jnp.ones_like(i))
    new_var = jnp.where(i > 1, var * ((i - 1) / i) + (r - new_mean) ** 2 / im1, 0 * var)
    new = RunningStats(count=i, mean=new_mean, var=new_var)
    out = jax.tree_util.tree_map(lambda a, b: jnp.where(accept, a, b), new, stats)
    return out, accept, p_value


def robust_mean_var(
    samples: Float[ArrayLike, " num_samples"],
    *,
    p_reject: float | Float[ArrayLike, ""] = 0.01,
    min_samples: int | Float[ArrayLike, ""] = 10,
    valid: Bool[ArrayLike, " num_samples"] | None = None,
) -> RobustTrace:
    """Robust recursive mean and variance over a 1D series (``lax.scan`` of :func:`update_stats`).

    See :func:`update_stats` for the recursion and the gate (two-sided ``p < p_reject`` under
    ``N(x, σ²)`` once ``min_samples`` samples are in). The final estimate is
    ``trace.mean[-1]``, ``trace.var[-1]``. With ``p_reject = 0`` it is the plain running mean and
    population variance (``np.mean``, ``np.var`` of every prefix). Note the gate trusts the first
    ``min_samples`` samples: an outlier among them widens σ until enough inliers dilute it.

    Args:
        samples: the series (e.g. ranges in metres).
        p_reject: two-sided rejection level.
        min_samples: accepted samples before rejection starts (≥ 2).
        valid: optional mask; False entries are skipped (padding).

    Example (many series): ``jax.vmap(lambda s: robust_mean_var(s).mean[-1])(series)``.

    Static arguments: the length of ``samples``.
    """
    s = jnp.asarray(samples)
    if s.ndim != 1:
        raise ValueError(f"samples must have shape (num_samples,), got {s.shape}")
    if not jnp.issubdtype(s.dtype, jnp.floating):
        s = s.astype(jnp.zeros(()).dtype)
    if valid is None:
        v = jnp.ones(s.shape, dtype=bool)
    else:
        v = jnp.asarray(valid)
        if v.shape != s.shape or v.dtype != jnp.bool_:
            raise ValueError(
                f"valid must be a boolean array of shape {s.shape}, got {v.dtype} {v.shape}"
            )
    _check_params(p_reject, min_samples)

    def step(stats, inp):
        r, ok = inp
        stats, acc, p = update_stats(stats, r, p_reject=p_reject, min_samples=min_samples, valid=ok)
        return stats, (stats.mean, stats.var, stats.count, acc, p)

    _, (m, var, c, acc, p) = jax.lax.scan(step, init_stats(dtype=s.dtype), (s, v))
    return RobustTrace(mean=m, var=var, count=c, accepted=acc, p_value=p)
