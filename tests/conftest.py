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


def pytest_collection_modifyitems(config, items):
    """Scheduling groups for ``pytest-xdist --dist loadgroup`` (the README's command): each test
    file is one group (its compiled functions are shared within one worker process), except that
    every notebook is its own group — they are the longest tests, run in subprocesses and share
    nothing — and they are queued first so that no worker is left alone with them at the end."""
    nb = [it for it in items if it.nodeid.startswith("tests/test_notebooks.py")]
    rest = [it for it in items if not it.nodeid.startswith("tests/test_notebooks.py")]
    for it in nb:
        it.add_marker(pytest.mark.xdist_group(it.nodeid))
    for it in rest:
        if not any(True for _ in it.iter_markers("xdist_group")):
            it.add_marker(pytest.mark.xdist_group(it.nodeid.split("::")[0]))
    items[:] = nb + rest
