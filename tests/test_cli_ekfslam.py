"""``jaxslam ekfslam --association nn|jcbb``: landmark ids hidden from the filter, decisions
scored against the file's ids, on a tiny simulated load2D run (``jaxslam simulate``)."""

import json

import numpy as np
import pytest

from jaxslam import metrics
from jaxslam.cli import main


def last_json(out: str) -> dict:
    lines = [l for l in out.splitlines() if l.strip()]
    return json.loads(lines[-1])


def read_csv(path) -> tuple[np.ndarray, np.ndarray]:
    header, *rows = path.read_text().splitlines()
    assert header == "id,x,y"
    ids = np.array([int(r.split(",")[0]) for r in rows])
    xy = np.array([r.split(",")[1:] for r in rows], float).reshape(-1, 2)
    return ids, xy


@pytest.fixture(scope="module")
def sim_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim")
    assert main(["simulate", "--out", str(out), "--steps", "40", "--quiet"]) == 0
    return out


@pytest.mark.parametrize("assoc", ["nn", "jcbb"])
def test_hidden_id_association_on_a_simulated_run(sim_run, tmp_path, capsys, assoc):
    capsys.readouterr()
    out = tmp_path / assoc
    rc = main(["ekfslam", str(sim_run / "run.txt"), "--out", str(out), "--json", "--quiet",
               "--association", assoc])  # fmt: skip
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    res = last_json(cap.out)
    assert res["association"] == assoc
    c = res["association_counts"]
    # every sighting of the file gets exactly one decision (count the BR lines independently)
    lines = (sim_run / "run.txt").read_text().splitlines()
    n_br = sum(1 for l in lines if l.startswith("BR "))
    assert c["sightings"] == n_br > 50
    assert c["updated"] + c["initialised"] + c["rejected"] + c["dropped"] == n_br
    assert c["updated"] == res["updates"]
    assert res["association_error_rate"] == pytest.approx((c["wrong"] + c["duplicates"]) / n_br)
    # the default scenario's landmarks are metres apart with σ_b = 0.02 rad: near-perfect
    # association is expected (a handful of ambiguous sightings may be rejected)
    assert res["association_error_rate"] <= 0.02
    assert c["rejected"] <= 0.1 * n_br
    # each slot is named after the landmark whose sighting created it; the map is close to the
    # truth after alignment
    ids, xy = read_csv(out / "landmarks.csv")
    assert len(ids) == res["landmarks"] == c["initialised"]
    true_ids, true_xy = read_csv(sim_run / "landmarks.csv")
    lookup = dict(zip(true_ids.tolist(), true_xy))
    assert set(ids.tolist()) <= set(true_ids.tolist())
    tru = np.stack([lookup[i] for i in ids.tolist()])
    assert float(metrics.landmark_rmse(xy, tru).rmse) < 0.2
    assert (out / "trajectory.tum").is_file() and (out / "map.png").stat().st_size > 0


def test_bad_association_options_are_usage_errors(sim_run, tmp_path, capsys):
    f = str(sim_run / "run.txt")
    assert main(["ekfslam", f, "--out", str(tmp_path / "a"), "--association", "ml"]) == 2
    assert main(["ekfslam", f, "--out", str(tmp_path / "b"), "--slots", "0"]) == 2
    assert "--slots" in capsys.readouterr().err


# MRCLAM robot 1 with the a priori noise (map RMSE, NIS): tests/test_cli.py, one shared run
