"""Rauch–Tung–Striebel fixed-interval smoother (the backward pass over a filtered sequence)."""

from collections.abc import Sequence

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
from jaxtyping import Array, ArrayLike, Float

from .. import geometry
from ._gaussian import Gaussian
from ._update import _symmetrize


def _wrap(v: Array, idx: tuple[int, ...]) -> Array:
    if not idx:
        return v
    ia = jnp.asarray(idx)
    return v.at[..., ia].set(geometry.wrap_angle(v[..., ia]))


def rts_smooth(
    filtered: Gaussian,
    predicted: Gaussian,
    A: Float[ArrayLike, "num_steps n n"],
    *,
    angle_indices: Sequence[int] = (),
) -> Gaussian:
    """RTS smoother: the marginals ``p(x_t | z_{0:T-1})`` from a forward filter's output.

    With ``filtered[t] = N(μ_t, P_t)`` (``t = 0..T``), ``predicted[t] = N(μ⁻_{t+1}, P⁻_{t+1})``
    (the prediction of ``filtered[t]`` through step ``t``) and ``A_t = ∂f/∂x`` at ``μ_t``, going
    backwards from ``μˢ_T = μ_T``, ``Pˢ_T = P_T``:

    ``G_t = P_t A_tᵀ (P⁻_{t+1})⁻¹`` (Cholesky solve),
    ``μˢ_t = μ_t + G_t (μˢ_{t+1} − μ⁻_{t+1})``, ``Pˢ_t = P_t + G_t (Pˢ_{t+1} − P⁻_{t+1}) G_tᵀ``
    (symmetrised). The components in ``angle_indices`` (radians) have the mean difference and the
    smoothed mean wrapped to [−π, π) (pass ``(2,)`` for a pose ``(x, y, θ)``).

    Args:
        filtered: stacked beliefs, mean ``(T + 1, n)``, cov ``(T + 1, n, n)``.
        predicted: stacked predictions, mean ``(T, n)``, cov ``(T, n, n)``.
        A: the motion Jacobians ``(T, n, n)`` at the filtered means (for a linear model, ``F``
            broadcast to ``(T, n, n)``).
        angle_indices: static tuple of angle components.

    Returns:
        The smoothed beliefs, stacked like ``filtered``; index ``T`` equals ``filtered[T]``.

    Static arguments: ``angle_indices``; shapes. A ``lax.scan`` in reverse; differentiable.
    Batch: ``jax.vmap(rts_smooth)(filtered_batch, predicted_batch, A_batch)``.
    """
    A = jnp.asarray(A)
    idx = tuple(int(k) for k in angle_indices)
    if filtered.mean.ndim != 2:
        raise ValueError(f"rts_smooth: filtered.mean must be (T + 1, n), got {filtered.mean.shape}")
    T1, n = filtered.mean.shape
    T = T1 - 1
    if predicted.mean.shape != (T, n) or predicted.cov.shape != (T, n, n):
        raise ValueError(
            f"rts_smooth: predicted must be mean ({T}, {n}) and cov ({T}, {n}, {n}), got "
            f"{predicted.mean.shape} and {predicted.cov.shape}"
        )
    if A.shape != (T, n, n):
        raise ValueError(f"rts_smooth: A must be ({T}, {n}, {n}), got {A.shape}")
    for k in idx:
        if not 0 <= k < n:
            raise ValueError(f"rts_smooth: angle index {k} outside the state dimension {n}")

    def step(nxt, xs):
        ms_next, Ps_next = nxt
        mf, Pf, mp, Pp, At = xs
        L = jnp.linalg.cholesky(_symmetrize(Pp))
        # G = Pf Aᵀ Pp⁻¹  <=>  Pp Gᵀ = A Pf
        G = jsl.cho_solve((L, True), At @ Pf).T
        ms = _wrap(mf + G @ _wrap(ms_next - mp, idx), idx)
        Ps = _symmetrize(Pf + G @ (Ps_next - Pp) @ G.T)
        return (ms, Ps), (ms, Ps)

    last = (filtered.mean[-1], filtered.cov[-1])
    xs = (filtered.mean[:-1], filtered.cov[:-1], predicted.mean, predicted.cov, A)
    _, (ms, Ps) = jax.lax.scan(step, last, xs, reverse=True)
    return Gaussian(
        mean=jnp.concatenate([ms, filtered.mean[-1:]]),
        cov=jnp.concatenate([Ps, filtered.cov[-1:]]),
    )
