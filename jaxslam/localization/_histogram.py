"""Histogram (discrete Bayes) filter on a known 1D or 2D grid map: move = convolution with a
motion kernel, sense = multiplication by the measurement likelihood and normalisation."""

import functools
from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int

Boundary = Literal["cyclic", "clamp"]


class HistogramRun(eqx.Module):
    """Beliefs of :func:`histogram_filter` after each step, and the per-step evidence.

    ``log_evidence[t] = log Σ_x p(z_t | x) bel⁻_t(x)`` (the measurement's predictive likelihood;
    ``-inf`` when the measurement was impossible under the belief, see :func:`sense`).
    """

    beliefs: Float[Array, " num_steps *grid"]
    log_evidence: Float[Array, " num_steps"]


def _float(name: str, value, dtype=None) -> Array:
    a = jnp.asarray(value)
    if dtype is None:
        dtype = a.dtype if jnp.issubdtype(a.dtype, jnp.floating) else jnp.zeros(()).dtype
    if not (jnp.issubdtype(a.dtype, jnp.floating) or jnp.issubdtype(a.dtype, jnp.integer)):
        raise ValueError(f"{name} must hold real numbers, got dtype {a.dtype}")
    return a.astype(dtype)


def _concrete(a) -> np.ndarray | None:
    if isinstance(a, jax.core.Tracer):
        return None
    return np.asarray(a)


def _check_distribution(name: str, a: Array) -> None:
    v = _concrete(a)
    if v is None:
        return
    if not np.all(np.isfinite(v)) or np.any(v < 0):
        raise ValueError(f"{name} must be finite and non-negative")
    total = float(v.sum())
    tol = 1e-5 if v.dtype == np.float32 else 1e-9
    if abs(total - 1.0) > tol * max(1, v.size):
        raise ValueError(f"{name} must sum to 1 (a probability distribution), sums to {total!r}")


def _check_belief(belief) -> Array:
    b = _float("belief", belief)
    if b.ndim not in (1, 2) or 0 in b.shape:
        raise ValueError(
            f"belief must be a non-empty 1D (n,) or 2D (rows, cols) grid, got {b.shape}"
        )
    return b


def move(
    belief: Float[ArrayLike, "*grid"],
    kernel: Float[ArrayLike, "*kernel"],
    shift: Int[ArrayLike, "*ndim"],
    *,
    boundary: Boundary = "cyclic",
) -> Float[Array, "*grid"]:
    """Prediction step: shift the belief by the commanded motion, blurred by the motion kernel.

    ``bel⁻(x) = Σ_s K(s) bel(x − u − s)`` for every cell ``x``: the robot commanded to move by
    ``u`` cells ends up at ``u + s`` with probability ``K(s)``, where the kernel is centred
    (``kernel[k // 2]`` is the exact move ``s = 0``, odd sizes per axis). Boundary rules:

    - ``"cyclic"``: the world wraps (a circular corridor / torus): positions are taken modulo the
      grid size.
    - ``"clamp"``: the grid ends in walls: a robot commanded past a wall stops at the last cell,
      so the mass that would leave piles up in the border cells.

    Both conserve probability mass. Differentiable in ``belief`` and ``kernel``.

    Args:
        belief: probabilities over a 1D ``(n,)`` or 2D ``(rows, cols)`` grid (sum 1).
        kernel: motion-noise distribution with the same number of axes, odd sizes, sum 1.
        shift: commanded motion in cells, an integer (1D) or ``(d_row, d_col)`` (2D); may be
            traced.
        boundary: ``"cyclic"`` or ``"clamp"`` (static).

    Example (many beliefs): ``jax.vmap(lambda b: move(b, kernel, 1))(beliefs)``.

    Static arguments: ``boundary`` and the shapes of ``belief`` and ``kernel``.
    """
    b = _check_belief(belief)
    nd = b.ndim
    k = _float("kernel", kernel, b.dtype)
    if k.ndim != nd or any(s % 2 == 0 for s in k.shape):
        raise ValueError(
            f"kernel must have {nd} axes (like belief) with odd sizes (centre = exact move), "
            f"got shape {k.shape}"
        )
    _check_distribution("kernel", k)
    u = jnp.asarray(shift)
    if not jnp.issubdtype(u.dtype, jnp.integer):
        raise ValueError(f"shift must be an integer number of cells, got dtype {u.dtype}")
    if nd == 1 and u.ndim == 0:
        u = u.reshape(1)
    if u.shape != (nd,):
        raise ValueError(f"shift must have shape ({nd},) for a {nd}D belief, got {u.shape}")
    if boundary not in ("cyclic", "clamp"):
        raise ValueError(f"boundary must be 'cyclic' or 'clamp', got {boundary!r}")
    return _move(b, k, u.astype(jnp.int32), boundary)


@functools.partial(jax.jit, static_argnums=(3,))
def _move(b: Array, k: Array, u: Array, boundary: str) -> Array:
    nd = b.ndim
    # static kernel offsets relative to its centre, (nd, K)
    offs = np.indices(k.shape).reshape(nd, -1) - (np.array(k.shape)[:, None] // 2)
    cells = jnp.indices(b.shape, dtype=jnp.int32)  # (nd, *grid)
    expand = (slice(None),) * nd + (None,)
    lin = jnp.zeros(b.shape + (offs.shape[1],), dtype=jnp.int32)
    for a in range(nd):
        dest = cells[a][expand] + u[a] + jnp.asarray(offs[a], jnp.int32).reshape((1,) * nd + (-1,))
        n = b.shape[a]
        dest = jnp.mod(dest, n) if boundary == "cyclic" else jnp.clip(dest, 0, n - 1)
        lin = lin * n + dest
    vals = b[expand] * k.reshape((1,) * nd + (-1,))
    out = jnp.zeros(b.size, b.dtype).at[lin.reshape(-1)].add(vals.reshape(-1))
    return out.reshape(b.shape)


def _sense(b: Array, likelihood) -> tuple[Array, Array]:
    L = _float("likelihood", likelihood, b.dtype)
    if L.shape != b.shape:
        raise ValueError(f"likelihood must have the belief's shape {b.shape}, got {L.shape}")
    v = _concrete(L)
    if v is not None and (not np.all(np.isfinite(v)) or np.any(v < 0)):
        raise ValueError("likelihood must be finite and non-negative")
    return _sense_core(b, L)


@jax.jit
def _sense_core(b: Array, L: Array) -> tuple[Array, Array]:
    joint = b * L
    evidence = jnp.sum(joint)
    ok = evidence > 0
    safe = jnp.where(ok, evidence, jnp.ones_like(evidence))  # double where: no 0/0 in grads
    post = jnp.where(ok, joint / safe, b)
    log_ev = jnp.where(ok, jnp.log(safe), -jnp.inf)
    return post, log_ev


def sense(
    belief: Float[ArrayLike, "*grid"], likelihood: Float[ArrayLike, "*grid"]
) -> Float[Array, "*grid"]:
    """Measurement update: ``bel(x) = p(z | x) bel⁻(x) / Σ_x' p(z | x') bel⁻(x')``.

    A measurement that is impossible under the belief (evidence ``Σ p(z | x) bel⁻(x) = 0``) leaves
    the belief unchanged instead of producing NaN; :func:`histogram_filter` reports it as
    ``log_evidence = -inf``. Differentiable (double ``where`` at zero evidence).

    Args:
        belief: probabilities over the grid.
        likelihood: ``p(z | x)`` per cell, non-negative, same shape (need not sum to 1); see
            :func:`match_likelihood`.

    Static arguments: the shapes.
    """
    return _sense(_check_belief(belief), likelihood)[0]


def match_likelihood(
    world: Int[ArrayLike, "*grid"],
    measurement: Int[ArrayLike, ""],
    p_hit: float | Float[ArrayLike, ""],
    p_miss: float | Float[ArrayLike, ""],
    *,
    dtype=None,
) -> Float[Array, "*grid"]:
    """Likelihood of observing feature ``measurement`` from each cell of a labelled map.

    ``p(z | x) = p_hit`` where ``world[x] == z`` and ``p_miss`` elsewhere (the classic
    "red/green door" sensor). Static arguments: ``dtype``.
    """
    w = jnp.asarray(world)
    z = jnp.asarray(measurement)
    if not jnp.issubdtype(w.dtype, jnp.integer) or not jnp.issubdtype(z.dtype, jnp.integer):
        raise ValueError("world and measurement must be integer feature labels")
    if z.ndim != 0:
        raise ValueError(f"measurement must be a scalar label, got shape {z.shape}")
    dtype = dtype or jnp.zeros(()).dtype
    for name, p in (("p_hit", p_hit), ("p_miss", p_miss)):
        v = _concrete(p)
        if v is not None and not (np.isfinite(v) and v >= 0):
            raise ValueError(f"{name} must be a finite probability >= 0, got {p!r}")
    hit = jnp.asarray(p_hit).astype(dtype)
    miss = jnp.asarray(p_miss).astype(dtype)
    return jnp.where(w == z.astype(w.dtype), hit, miss)


def histogram_filter(
    prior: Float[ArrayLike, "*grid"],
    kernel: Float[ArrayLike, "*kernel"],
    shifts: Int[ArrayLike, " num_steps *ndim"],
    likelihoods: Float[ArrayLike, " num_steps *grid"],
    *,
    boundary: Boundary = "cyclic",
    sense_first: bool = False,
) -> HistogramRun:
    """Run the histogram filter over a sequence (``lax.scan``): move then sense at every step.

    ``bel⁻_t = move(bel_{t−1}, K, u_t)``, ``bel_t ∝ p(z_t | x) bel⁻_t`` (see :func:`move`,
    :func:`sense`). With ``sense_first=True`` each step senses ``z_t`` before moving by ``u_t``
    (the order of the classic 5-cell exercise). A step without a measurement takes a likelihood
    of ones.

    Args:
        prior: initial belief over a 1D ``(n,)`` or 2D grid (sum 1).
        kernel: motion-noise kernel (odd sizes, centred, sum 1).
        shifts: commanded motions in cells, ``(num_steps,)`` or ``(num_steps, 1)`` in 1D and
            ``(num_steps, 2)`` in 2D.
        likelihoods: ``p(z_t | x)`` per step and cell.
        boundary: ``"cyclic"`` or ``"clamp"`` (static).
        sense_first: sense before moving in each step (static).

    Returns:
        :class:`HistogramRun` with the belief after each step.

    Example (a batch of runs): ``jax.vmap(lambda L: histogram_filter(p0, K, u, L))(Ls)``.

    Static arguments: ``boundary``, ``sense_first`` and the shapes.
    """
    b0 = _check_belief(prior)
    _check_distribution("prior", b0)
    nd = b0.ndim
    u = jnp.asarray(shifts)
    if nd == 1 and u.ndim == 1:
        u = u[:, None]
    if u.ndim != 2 or u.shape[1] != nd:
        raise ValueError(f"shifts must have shape (num_steps, {nd}), got {jnp.shape(shifts)}")
    L = _float("likelihoods", likelihoods, b0.dtype)
    if L.shape != (u.shape[0],) + b0.shape:
        raise ValueError(
            f"likelihoods must have shape (num_steps, *grid) = {(u.shape[0],) + b0.shape}, "
            f"got {L.shape}"
        )
    # validate once on concrete inputs (the scan body sees tracers)
    move(b0, kernel, u[0] if u.shape[0] else jnp.zeros(nd, jnp.int32), boundary=boundary)
    _sense(b0, L[0] if L.shape[0] else jnp.ones_like(b0))

    def step(bel, inp):
        ut, Lt = inp
        if sense_first:
            bel, log_ev = _sense(bel, Lt)
            bel = move(bel, kernel, ut, boundary=boundary)
        else:
            bel = move(bel, kernel, ut, boundary=boundary)
            bel, log_ev = _sense(bel, Lt)
        return bel, (bel, log_ev)

    _, (beliefs, log_ev) = jax.lax.scan(step, b0, (u, L))
    return HistogramRun(beliefs=beliefs, log_evidence=log_ev)
