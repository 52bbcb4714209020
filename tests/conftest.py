"""Shared test configuration: float64, strict promotion, a PRNG fixture, the dataset path."""

import getpass
import os
import pathlib
import tempfile

# Test programs are small: XLA compilation, not running, is most of the suite's cost. Compile with
# JAX's "disable most optimizations" switch (LLVM at -O0, no expensive passes: the same programs,
# only less optimised machine code). The environment variable reaches the subprocesses
# (notebooks, the sharding test); a value already set is kept (JAX_DISABLE_MOST_OPTIMIZATIONS=0
# pytest runs the suite as users compile it). Tests whose cost is running, not compiling, are
# marked ``runtime_bound`` and compile fully optimised (the fixture below; notebooks: see
# test_notebooks.py).
os.environ.setdefault("JAX_DISABLE_MOST_OPTIMIZATIONS", "1")
# XLA:CPU's MLIR fusion emitters (the default in this jaxlib) cost about twice the compile time
# of its classic LLVM IR emitters on these small programs: measured on test_graph_implicit,
# test_ekf and test_models together, 251 vs 142 CPU-seconds, and 63 vs 35 ms for one eager op.
# The suite uses the classic emitters (an XLA_FLAGS value naming the option wins).
if "xla_cpu_use_fusion_emitters" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (
        os.environ.get("XLA_FLAGS", "") + " --xla_cpu_use_fusion_emitters=false"
    ).strip()
# JAX's persistent compilation cache, shared by the xdist workers and the subprocesses of one run
# (and kept between runs on one machine): a program compiled twice (the same function and shapes
# jitted again, e.g. by a fresh ``jax.jit`` of a lambda, a CLI ``main()`` call, a notebook) is
# compiled once. Entries are keyed by the program, the compile options (the optimisation switch
# above included) and the jax/jaxlib versions, so a hit is the same executable. Measured on a
# cold cache (2 cores): the whole suite -4 % CPU time. Values set explicitly win
# (``JAX_ENABLE_COMPILATION_CACHE=false pytest`` runs without it).
try:
    _user = getpass.getuser()
except Exception:  # no login name (some containers)
    _user = "user"
os.environ.setdefault(
    "JAX_COMPILATION_CACHE_DIR",
    os.path.join(tempfile.gettempdir(), f"jaxslam-tests-xla-cache-{_user}"),
)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.1")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")

import jax  # noqa: E402
import jax.random as jr  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
jax.config.update("jax_numpy_dtype_promotion", "strict")


@pytest.fixture(autouse=True)
def _full_optimisation_for_runtime_bound_tests(request):
    """``@pytest.mark.runtime_bound`` tests compile with XLA's optimisations on (what they compile
    in module-scoped fixtures, before this runs, keeps the suite's setting)."""
    if request.node.get_closest_marker("runtime_bound") is None:
        yield
        return
    previous = jax.config.values["jax_disable_most_optimizations"]
    jax.config.update("jax_disable_most_optimizations", False)
    try:
        yield
    finally:
        jax.config.update("jax_disable_most_optimizations", previous)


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
