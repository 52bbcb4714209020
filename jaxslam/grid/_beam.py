"""The beam model of a range finder (Probabilistic Robotics, §6.3) on an occupancy grid.

Each beam's reading ``z`` is a mixture of four causes given the expected range ``z*`` (the
distance to the first obstacle along the beam, ray cast in the grid, capped at ``z_max``):

- hit: ``p_hit(z) = η N(z; z*, σ_hit²)`` on ``[0, z_max]``, with
  ``η = 1 / (Φ((z_max - z*) / σ_hit) - Φ(-z* / σ_hit))`` (the Gaussian truncated to the range);
- short (unexpected objects): ``p_short(z) = λ e^{-λ z} / (1 - e^{-λ z*})`` on ``[0, z*]``;
- max (no return): a point mass at ``z = z_max``;
- random: ``p_rand(z) = 1 / z_max`` on ``[0, z_max)``.

``p(z | z*) = w_hit p_hit + w_short p_short + w_rand p_rand`` for ``z < z_max`` (a density) and
``p(z_max | z*) = w_max`` (the probability of the atom), so the measure integrates to exactly 1
(``w`` = the mixture weights normalised by their sum). Readings ``z >= z_max`` count as max
readings. The mixture is evaluated in the log domain (``logsumexp`` of the component log
densities), so small weights and long tails do not underflow.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
from jax.scipy.special import ndtr
from jaxtyping import Array, ArrayLike, Bool, Float

from ..sim._checks import check_value
from ..sim._raycast import raycast_grid
from ._spec import GridSpec


def _scalar(x) -> Array:
    a = jnp.asarray(x)
    if not jnp.issubdtype(a.dtype, jnp.floating):
        a = a.astype(jnp.zeros(()).dtype)
    return a


class BeamModelParams(eqx.Module):
    """Parameters of the beam model (Probabilistic Robotics, Table 6.1), metres.

    Attributes:
        z_hit, z_short, z_max, z_rand: mixture weights (>= 0, at least one of ``z_hit``,
            ``z_short``, ``z_rand`` positive); they are divided by their sum, so any positive
            scale gives the same model (convenient for fitting by gradients).
        sigma_hit: std of the hit Gaussian, m (> 0).
        lambda_short: rate of the exponential of short readings, 1/m (> 0).
        max_range: static; the sensor's maximum range ``z_max`` (readings ``>= max_range`` are
            max readings) and the cap of the ray casting (it fixes the number of samples).
        step: static ray-casting step in metres; ``None`` = half the grid resolution.

    The arrays are differentiable (e.g. ``jax.grad`` w.r.t. ``sigma_hit``). Static fields:
    ``max_range``, ``step``.
    """

    z_hit: Float[Array, ""] = eqx.field(converter=_scalar, default=0.8)
    z_short: Float[Array, ""] = eqx.field(converter=_scalar, default=0.1)
    z_max: Float[Array, ""] = eqx.field(converter=_scalar, default=0.05)
    z_rand: Float[Array, ""] = eqx.field(converter=_scalar, default=0.05)
    sigma_hit: Float[Array, ""] = eqx.field(converter=_scalar, default=0.1)
    lambda_short: Float[Array, ""] = eqx.field(converter=_scalar, default=0.5)
    max_range: float = eqx.field(static=True, converter=float, default=8.0)
    step: float | None = eqx.field(static=True, default=None)

    def __check_init__(self):
        for name in ("z_hit", "z_short", "z_max", "z_rand", "sigma_hit", "lambda_short"):
            if getattr(self, name).shape != ():
                raise ValueError(f"{name} must be a scalar, got shape {getattr(self, name).shape}")
        for name in ("z_hit", "z_short", "z_max", "z_rand"):
            check_value(name, getattr(self, name), lambda v: v >= 0, ">= 0")
        check_value(
            "z_hit + z_short + z_rand",
            self.z_hit + self.z_short + self.z_rand,
            lambda v: v > 0,
            "> 0 (a reading below max_range must have a positive density)",
        )
        check_value("sigma_hit", self.sigma_hit, lambda v: v > 0, "> 0")
        check_value("lambda_short", self.lambda_short, lambda v: v > 0, "> 0")
        if not (math.isfinite(self.max_range) and self.max_range > 0):
            raise ValueError(f"max_range must be a positive finite number, got {self.max_range}")
        if self.step is not None and not (math.isfinite(self.step) and self.step > 0):
            raise ValueError(f"step must be None or a positive finite number, got {self.step}")


def _log_weights(params: BeamModelParams, dtype) -> Array:
    w = jnp.stack([params.z_hit, params.z_short, params.z_max, params.z_rand]).astype(dtype)
    total = jnp.sum(w)
    pos = w > 0
    # double where: log(0) = -inf without a NaN gradient for a zero weight
    return jnp.where(pos, jnp.log(jnp.where(pos, w, jnp.ones_like(w))), -jnp.inf) - jnp.log(total)


def beam_component_log_densities(
    z: Float[ArrayLike, " *batch"],
    z_expected: Float[ArrayLike, " *batch"],
    params: BeamModelParams,
) -> Float[Array, " *batch 4"]:
    """Log densities of the four causes ``(hit, short, max, rand)`` at reading ``z``.

    ``log p_hit``, ``log p_short`` and ``log p_rand`` are densities in 1/m (``-inf`` outside
    their support: ``[0, z_max]``, ``[0, z*]``, ``[0, z_max)``); the ``max`` entry is the log of
    the indicator ``z >= z_max`` (``0`` or ``-inf``), the mass of the atom. Expected ranges are
    clipped to ``[0, z_max]``. Near ``z* = 0`` the short component has no support left: below
    ``z* = 1e-6 z_max`` it is ``-inf`` everywhere (a double ``where`` keeps gradients finite).

    Static arguments: ``params.max_range``.
    """
    z = jnp.asarray(z)
    dtype = z.dtype if jnp.issubdtype(z.dtype, jnp.floating) else jnp.zeros(()).dtype
    z = z.astype(dtype)
    zs = jnp.asarray(z_expected).astype(dtype)
    z, zs = jnp.broadcast_arrays(z, zs)
    z_max = jnp.asarray(params.max_range, dtype)
    zs = jnp.clip(zs, 0.0, z_max)
    sigma = params.sigma_hit.astype(dtype)
    lam = params.lambda_short.astype(dtype)
    ninf = jnp.full_like(z, -jnp.inf)
    in_range = (z >= 0) & (z <= z_max)
    below_max = (z >= 0) & (z < z_max)
    # hit: Gaussian truncated to [0, z_max]
    mass = ndtr((z_max - zs) / sigma) - ndtr(-zs / sigma)
    log_hit = (
        -0.5 * ((z - zs) / sigma) ** 2
        - jnp.log(sigma)
        - 0.5 * math.log(2 * math.pi)
        - jnp.log(mass)
    )
    log_hit = jnp.where(in_range, log_hit, ninf)
    # short: exponential truncated to [0, z*]
    ok = zs > 1e-6 * z_max
    zs_safe = jnp.where(ok, zs, jnp.ones_like(zs))
    log_short = jnp.log(lam) - lam * z - jnp.log(-jnp.expm1(-lam * zs_safe))
    log_short = jnp.where(ok & (z >= 0) & (z <= zs), log_short, ninf)
    # max: the atom at z_max
    log_max = jnp.where(z >= z_max, jnp.zeros_like(z), ninf)
    # rand: uniform on [0, z_max)
    log_rand = jnp.where(below_max, -jnp.log(z_max) + jnp.zeros_like(z), ninf)
    return jnp.stack([log_hit, log_short, log_max, log_rand], axis=-1)


def beam_log_prob(
    z: Float[ArrayLike, " *batch"],
    z_expected: Float[ArrayLike, " *batch"],
    params: BeamModelParams,
) -> Float[Array, " *batch"]:
    """``log p(z | z*)`` of the beam-model mixture, elementwise.

    ``z < z_max``: ``log(w_hit p_hit(z) + w_short p_short(z) + w_rand / z_max)`` (a density);
    ``z >= z_max``: ``log w_max`` (the probability of a max reading, ``-inf`` if ``w_max = 0``).
    ``w`` = the mixture weights divided by their sum. A negative reading gets ``-inf`` (mask
    invalid beams before, as :func:`beam_model_log_prob` does).

    Differentiable in ``z``, ``z*`` and every array field of ``params``.
    Static arguments: ``params.max_range``.
    """
    z = jnp.asarray(z)
    dtype = z.dtype if jnp.issubdtype(z.dtype, jnp.floating) else jnp.zeros(()).dtype
    z, zs = jnp.broadcast_arrays(z.astype(dtype), jnp.asarray(z_expected).astype(dtype))
    z_max = jnp.asarray(params.max_range, dtype)
    is_max = z >= z_max
    negative = z < 0
    # The densities are evaluated at a reading inside [0, z_max) where the atom (or -inf) wins,
    # so the unused branch stays finite and passes no NaN into the gradient.
    z_safe = jnp.where(is_max | negative, jnp.zeros_like(z), z)
    comp = beam_component_log_densities(z_safe, zs, params)
    lw = _log_weights(params, dtype)
    keep = jnp.array([0, 1, 3])  # hit, short, rand
    c3 = comp[..., keep]
    dens = jax.nn.logsumexp(c3 + lw[keep].reshape((1,) * (c3.ndim - 1) + (3,)), axis=-1)
    out = jnp.where(is_max, lw[2] + jnp.zeros_like(dens), dens)
    return jnp.where(negative, jnp.full_like(out, -jnp.inf), out)


def expected_ranges(
    occupied: Bool[ArrayLike, "rows cols"],
    spec: GridSpec,
    pose: Float[ArrayLike, "3"],
    angles: Float[ArrayLike, " num_beams"],
    *,
    max_range: float,
    step: float | None = None,
) -> Float[Array, " num_beams"]:
    """Expected range ``z*`` of each beam: the first occupied cell along it, by grid ray casting.

    Beam ``k`` leaves ``(x, y)`` at world angle ``theta + angles[k]``; samples ``s_j = j step``
    (``j = 1 .. ceil(max_range / step)``) are tested against ``occupied`` and the first
    occupied one gives ``z*`` (``max_range`` when none is; cells outside the grid are free). This
    is :func:`jaxslam.sim.raycast_grid` once per beam (arbitrary, not only evenly spaced,
    angles), so ``z*`` overestimates the distance to the cell boundary by less than ``step``.
    Not differentiable (a hard lookup: the gradient w.r.t. the pose is zero).

    Args:
        occupied: ``(rows, cols)`` True where a cell is an obstacle, ``grid[row, col]`` as in
            :class:`GridSpec`.
        spec: its grid.
        pose: sensor pose ``(x, y, theta)``, world frame.
        angles: beam angles in the sensor frame, radians.
        max_range: static cap, metres.
        step: static sampling step, metres (default: half the resolution).

    Example (many particles): ``jax.vmap(lambda p: expected_ranges(occ, spec, p, angles,
    max_range=8.0))(poses)``.

    Static arguments: ``spec.resolution``, ``spec.shape``, ``max_range``, ``step``.
    """
    occ = jnp.asarray(occupied)
    if occ.shape != spec.shape:
        raise ValueError(f"occupied must have the spec's shape {spec.shape}, got {occ.shape}")
    if occ.dtype != jnp.bool_:
        raise ValueError(f"occupied must be a boolean array, got dtype {occ.dtype}")
    pose = jnp.asarray(pose)
    if pose.shape != (3,):
        raise ValueError(f"pose must have shape (3,) as (x, y, theta), got {pose.shape}")
    if not jnp.issubdtype(pose.dtype, jnp.floating):
        pose = pose.astype(jnp.zeros(()).dtype)
    a = jnp.asarray(angles).astype(pose.dtype)
    if a.ndim != 1:
        raise ValueError(f"angles must be 1D (num_beams,), got shape {a.shape}")

    def one(angle):
        p = jnp.stack([pose[0], pose[1], pose[2] + angle])
        return raycast_grid(
            p,
            occ,
            resolution=spec.resolution,
            origin=spec.origin,
            n_beams=1,
            fov=0.0,
            max_range=max_range,
            step=step,
        )[0]

    return jax.vmap(one)(a)


def beam_model_log_prob(
    occupied: Bool[ArrayLike, "rows cols"],
    spec: GridSpec,
    pose: Float[ArrayLike, "3"],
    ranges: Float[ArrayLike, " num_beams"],
    angles: Float[ArrayLike, " num_beams"],
    params: BeamModelParams,
    *,
    valid: Bool[ArrayLike, " num_beams"] | None = None,
) -> Float[Array, ""]:
    """``log p(scan | pose, map) = sum_k log p(z_k | z*_k)`` of the beam model, beams independent.

    ``z*_k`` from :func:`expected_ranges` (``max_range = params.max_range``), ``log p`` from
    :func:`beam_log_prob`. A beam with a non-finite or negative range, or with
    ``valid[k] = False``, contributes 0. Same argument order as
    :func:`jaxslam.grid.likelihood_field_log_prob` (with the boolean map in place of the
    distance map). Differentiable in ``params`` and ``ranges``; not in the pose (ray casting is a
    hard lookup).

    Args:
        occupied: ``(rows, cols)`` obstacle mask of the known map.
        spec: its grid.
        pose: sensor pose ``(x, y, theta)``, world frame.
        ranges: measured ranges, metres (``>= params.max_range`` = no return).
        angles: beam angles in the sensor frame, radians.
        params: the model.
        valid: optional mask of the beams to use.

    Example (weights of many particles): ``jax.vmap(lambda p: beam_model_log_prob(occ, spec, p,
    ranges, angles, params))(poses)``.

    Static arguments: ``spec.resolution``, ``spec.shape``, ``params.max_range``, ``params.step``;
    the number of beams is a shape.
    """
    pose = jnp.asarray(pose)
    if not jnp.issubdtype(pose.dtype, jnp.floating):
        pose = pose.astype(jnp.zeros(()).dtype)
    dtype = pose.dtype
    r = jnp.asarray(ranges).astype(dtype)
    a = jnp.asarray(angles).astype(dtype)
    if r.ndim != 1 or a.shape != r.shape:
        raise ValueError(
            f"ranges and angles must be 1D of equal length, got {r.shape} and {a.shape}"
        )
    ok = jnp.isfinite(r) & (r >= 0)
    if valid is not None:
        v = jnp.asarray(valid)
        if v.shape != r.shape or v.dtype != jnp.bool_:
            raise ValueError(
                f"valid must be a boolean mask of shape {r.shape}, got {v.dtype}{list(v.shape)}"
            )
        ok = ok & v
    r = jnp.where(ok, r, jnp.zeros_like(r))
    zs = expected_ranges(
        occupied, spec, pose, a, max_range=params.max_range, step=params.step
    ).astype(dtype)
    lp = beam_log_prob(r, zs, params)
    return jnp.sum(jnp.where(ok, lp, jnp.zeros_like(lp)))
