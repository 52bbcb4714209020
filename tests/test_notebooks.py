"""Every notebook runs top to bottom in smoke mode (JAXSLAM_SMOKE=1) and ends with a figure."""

import os
import pathlib
import subprocess
import sys

import pytest

NOTEBOOKS = sorted(
    (pathlib.Path(__file__).resolve().parents[1] / "notebooks").glob("[0-9][0-9]*_*.py")
)
# notebooks whose smoke run is dominated by running, not compiling (-O0 made them slower)
RUNTIME_BOUND = {"04_pose_graphs", "05_grid_fastslam", "08a_toolbox_planning"}


def test_there_are_notebooks():
    assert NOTEBOOKS, "notebooks/NN_topic.py files are missing"


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_runs_in_smoke_mode(path, tmp_path):
    env = dict(os.environ, JAXSLAM_SMOKE="1", JAXSLAM_NOTEBOOK_OUT=str(tmp_path), MPLBACKEND="Agg")
    if path.stem in RUNTIME_BOUND:
        # at smoke sizes compilation is most of a notebook's cost, and the suite compiles with
        # most optimisations off (conftest.py, inherited here); these are run-time bound (measured)
        env["JAX_DISABLE_MOST_OPTIMIZATIONS"] = "0"
    p = subprocess.run(
        [sys.executable, str(path)],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-4000:]
    pngs = list(tmp_path.glob("*.png"))
    assert pngs and all(f.stat().st_size > 0 for f in pngs), "a notebook must end with a figure"
