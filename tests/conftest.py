"""Shared test configuration: float64, strict promotion, a PRNG fixture, the dataset path."""

import os
import pathlib

import jax
import jax.random as jr
import pytest

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
jax.config.update("jax_numpy_dtype_promotion", "strict")


@pytest.fixture
def getkey():
    """Return a function that yields a fresh PRNG key on each call (deterministic per test)."""
    state = {"key": jr.key(0)}

    def _getkey():
        state["key"], sub = jr.split(state["key"])
        return sub

    return _getkey


def data_dir() -> pathlib.Path | None:
    """The shared datasets directory from ``JAXSLAM_DATA``, or ``None`` when it is unset."""
    value = os.environ.get("JAXSLAM_DATA")
    return pathlib.Path(value) if value else None


@pytest.fixture
def datasets() -> pathlib.Path:
    """Path of the shared datasets; skips the test (with the reason) when JAXSLAM_DATA is unset."""
    d = data_dir()
    if d is None:
        pytest.skip(
            "JAXSLAM_DATA is not set (point it at shared/datasets to run data-backed tests)"
        )
    if not d.is_dir():
        pytest.fail(f"JAXSLAM_DATA={d} is not a directory")
    return d
