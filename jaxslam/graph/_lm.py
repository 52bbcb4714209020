"""The sparse Gauss-Newton / Levenberg-Marquardt loop shared by :func:`solve_sparse` (poses) and
:func:`solve_landmarks` (poses and landmarks): one ``lax.while_loop`` over linearise, (damp,)
solve on the block pattern, retract, and gtsam's acceptance and convergence tests. The two
solvers differ only in their cost, linearisation and retraction, which they pass in."""

from __future__ import annotations

import sys
from collections.abc import Callable
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import optimistix as optx
from jaxtyping import Array

from ._edge_solve import EdgeSystem, solve_edges
from ._sparse import BlockSparseMatrix, _solve_direct, damp, matvec, solve_pcg

_SUCCESS = int(optx.RESULTS.successful._value)
_MAX_STEPS = int(optx.RESULTS.nonlinear_max_steps_reached._value)
_DIVERGED = int(optx.RESULTS.nonlinear_divergence._value)
_SINGULAR = int(optx.RESULTS.singular._value)
_NONFINITE = int(optx.RESULTS.nonfinite._value)

#: gtsam's ``LevenbergMarquardtParams`` defaults used here.
_LAMBDA_FACTOR = 10.0
_LAMBDA_UPPER = 1e5
_MIN_MODEL_FIDELITY = 1e-3


class SolveProgress(NamedTuple):
    """One step of :func:`solve_sparse` or :func:`solve_landmarks`, as passed to their
    ``progress`` callback (host values).

    Fields:
        step: 1-based count of linear solves so far (accepted and rejected steps).
        iteration: accepted steps so far, this one included (gtsam's iterations).
        cost: the minimised objective after this step's decision (F, or the robust cost with
            ``robust``, plus the gauge prior's ½‖W·Logmap‖²).
        trial_cost: the objective at this step's trial point (``inf``/``nan`` if it failed).
        lam: the LM damping λ this step was solved with (0 for GN).
        accepted: whether the step was accepted.
    """

    step: int
    iteration: int
    cost: float
    trial_cost: float
    lam: float
    accepted: bool


def print_progress(p: SolveProgress, file=None) -> None:
    """The default ``progress=True`` printer: one line per step on ``file`` (stderr)."""
    mark = "accepted" if p.accepted else "rejected"
    print(
        f"step {p.step:3d}  iteration {p.iteration:3d}  cost {p.cost:.10g}  "
        f"trial {p.trial_cost:.10g}  lambda {p.lam:.3g}  {mark}",
        file=sys.stderr if file is None else file,
        flush=True,
    )


def _progress_host(fn):
    def cb(step, iteration, cost, trial, lam, accepted):
        fn(
            SolveProgress(
                step=int(step),
                iteration=int(iteration),
                cost=float(cost),
                trial_cost=float(trial),
                lam=float(lam),
                accepted=bool(accepted),
            )
        )

    return cb


def _progress_fn(progress) -> Callable[[SolveProgress], None] | None:
    """The solvers' ``progress`` argument as a callback: ``True`` is :func:`print_progress`,
    ``False``/``None`` none, a callable itself; anything else is a ``TypeError``."""
    if progress is True:
        return print_progress
    if progress is False or progress is None:
        return None
    if callable(progress):
        return progress
    raise TypeError(f"progress: expected a bool or a callable, got {type(progress).__name__}")


class LoopState(eqx.Module):
    """The loop's state; after :func:`gauss_newton_loop`, ``status`` is final."""

    x: Array
    cost: Array  # the objective at ``x``
    lam: Array
    num_steps: Array
    num_accepted: Array
    done: Array
    status: Array


def gauss_newton_loop(
    cost: Callable[[Array], Array],
    linearise: Callable[[Array], tuple[BlockSparseMatrix, Array] | EdgeSystem],
    retract: Callable[[Array, Array], Array],
    x0: Array,
    max_steps: Array,
    rtol: Array,
    atol: Array,
    lambda_initial: Array,
    *,
    solver: str,
    linear: str,
    pcg_rtol: float | None,
    pcg_max_steps: int,
    progress: Callable[[SolveProgress], None] | None = None,
) -> LoopState:
    """Minimise ``cost`` from ``x0``: each step solves ``(H + λI) δ = −g`` (``λ = 0`` for
    ``solver="gn"``) with ``H, g = linearise(x)`` by :func:`solve_direct` or :func:`solve_pcg`,
    and tries ``retract(x, δ)``. For direct solves ``linearise`` may instead return an
    :class:`EdgeSystem` (the edges' residuals and Jacobian blocks), which the host assembles
    and solves in one callback (:func:`solve_edges`).

    LM (gtsam's ``LevenbergMarquardtParams`` defaults): accept when the cost decreases and
    ``ΔF / ΔF_lin > 1e-3`` (or the linear model predicts no decrease), ``λ/10`` on acceptance,
    ``10 λ`` on rejection, give up past ``λ = 1e5``. GN: accept any decrease, stop at the first
    failure. Converged when an accepted decrease is ``≤ max(atol, rtol · cost)``, or a rejected
    step's actual and predicted changes are both that small. ``status``: an
    ``optimistix.RESULTS`` code (successful, nonlinear_max_steps_reached, nonlinear_divergence,
    singular for a failed GN solve, nonfinite for a non-finite start)."""
    dt = x0.dtype
    c = lambda v: jnp.asarray(v, dt)

    def linear_solve(A, b, stopped):
        if linear == "direct":
            sol = _solve_direct(A, b, stopped, check=False)
            return sol.x, sol.converged
        sol = solve_pcg(A, b, rtol=pcg_rtol, max_steps=pcg_max_steps)
        # an inexact CG step is still a descent direction; the accept test guards it
        return sol.x, jnp.all(jnp.isfinite(sol.x))

    def body(s: LoopState) -> LoopState:
        lin = linearise(s.x)
        lam_used = s.lam if solver == "lm" else c(0.0)
        # Under vmap the loop runs until every member has stopped, and the stopped members'
        # results are discarded: the host skips their factorisations, and PCG gets a zero
        # right-hand side (it stops at once).
        stopped = s.done | (s.num_steps >= max_steps)
        # The decrease of the undamped linear model is -(gᵀδ + ½ δᵀHδ). A direct solve
        # satisfies (H + λI) δ = -g to rounding, so δᵀHδ = -gᵀδ - λ‖δ‖² and the decrease is
        # ½(-gᵀδ + λ‖δ‖²): a sum of two terms non-negative in exact arithmetic (SPD H + λI),
        # without a product with H.
        if isinstance(lin, EdgeSystem):  # H and g summed on the host (direct solves only)
            if linear != "direct":
                raise ValueError(f"an EdgeSystem is solved directly, not with linear={linear!r}")
            delta, gd, ok = solve_edges(lin, lam_used, stopped)
            pred = 0.5 * (lam_used * jnp.sum(delta * delta) - gd)
        else:
            H, g = lin
            A = damp(H, s.lam, mode="identity") if solver == "lm" else H
            delta, ok = linear_solve(A, jnp.where(stopped, c(0.0), -g), stopped)
            gd = jnp.sum(g * delta)
            if linear == "direct":
                pred = 0.5 * (lam_used * jnp.sum(delta * delta) - gd)
            else:  # an inexact CG step: the model evaluated
                pred = -(gd + 0.5 * jnp.sum(delta * matvec(H, delta)))
        new = retract(s.x, delta)
        new_cost = cost(new)
        ok = ok & jnp.isfinite(new_cost)
        actual = s.cost - new_cost
        tol = jnp.maximum(atol, rtol * s.cost)
        negligible = ok & (jnp.abs(actual) <= tol) & (pred <= tol)
        rho = actual / jnp.where(pred > 0, pred, c(1.0))
        if solver == "lm":
            accept = ok & (actual > 0) & ((pred <= 0) | (rho > _MIN_MODEL_FIDELITY))
            lam = jnp.where(accept, s.lam / _LAMBDA_FACTOR, s.lam * _LAMBDA_FACTOR)
            converged = (accept & (actual <= tol)) | (~accept & negligible)
            gave_up = ~accept & ~converged & (lam > _LAMBDA_UPPER)
            done = converged | gave_up
            status = jnp.where(converged, _SUCCESS, _DIVERGED)
        else:
            accept = ok & (actual > 0)
            lam = s.lam
            converged = (accept & (actual <= tol)) | (~accept & negligible)
            done = converged | ~accept
            status = jnp.where(converged, _SUCCESS, jnp.where(ok, _DIVERGED, _SINGULAR))
        if progress is not None:
            jax.debug.callback(
                _progress_host(progress),
                s.num_steps + 1,
                s.num_accepted + accept.astype(jnp.int32),
                jnp.where(accept, new_cost, s.cost),
                new_cost,
                s.lam if solver == "lm" else jnp.zeros_like(s.lam),
                accept,
                ordered=True,
            )
        return LoopState(
            x=jnp.where(accept, new, s.x),
            cost=jnp.where(accept, new_cost, s.cost),
            lam=lam,
            num_steps=s.num_steps + 1,
            num_accepted=s.num_accepted + accept.astype(jnp.int32),
            done=done,
            status=jnp.where(done, status, _SUCCESS).astype(jnp.int32),
        )

    cost0 = cost(x0)
    finite0 = jnp.isfinite(cost0) & jnp.all(jnp.isfinite(x0))
    init = LoopState(
        x=x0,
        cost=cost0,
        lam=lambda_initial,
        num_steps=jnp.zeros((), jnp.int32),
        num_accepted=jnp.zeros((), jnp.int32),
        done=~finite0,
        status=jnp.where(finite0, _SUCCESS, _NONFINITE).astype(jnp.int32),
    )
    out = jax.lax.while_loop(lambda s: ~s.done & (s.num_steps < max_steps), body, init)
    status = jnp.where(out.done, out.status, _MAX_STEPS).astype(jnp.int32)
    return eqx.tree_at(lambda s: s.status, out, status)
