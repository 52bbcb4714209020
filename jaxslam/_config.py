"""Precision policy helpers."""

import jax


def enable_x64(enable: bool = True) -> None:
    """Turn JAX's float64 mode on (or off). Call before any array is created.

    jaxslam's solvers and the tests run in float64; the simulators, models and filters are
    dtype-generic and also run in float32 (the default JAX dtype), e.g. for batched Monte Carlo.
    """
    jax.config.update("jax_enable_x64", bool(enable))
