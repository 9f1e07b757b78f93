"""The `dlo` commands a researcher scripts against: one JSON object on stdout, clear errors."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

DLO = [sys.executable, "-m", "workbench.cli"]


def _dlo(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(DLO + list(args), capture_output=True, text=True, timeout=600)


def test_sim_hang_prints_the_static_shape_as_json():
    out = _dlo("sim", "hang", "--bend-stiffness", "1e-4", "--linear-density", "0.01",
               "--particles", "30", "--grasp-index", "5", "--clamp-angle", "0.3", "--json")
    assert out.returncode == 0, out.stderr
    points = np.array(json.loads(out.stdout)["points"])
    assert points.shape == (25, 2)
    np.testing.assert_allclose(points[0], [0.0, 0.0], atol=1e-7)
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    np.testing.assert_allclose(seg, 0.012, rtol=0.01)  # inextensible, and in the clamp's plane
    assert points[1, 1] < 0 and points[1, 0] > 0  # leaves the clamp tilted down along +x
    assert points[-1, 1] < points[1, 1]  # and sags under gravity


def test_sim_hang_refuses_bad_parameters_with_the_range():
    out = _dlo("sim", "hang", "--bend-stiffness", "-1", "--linear-density", "0.01", "--json")
    assert out.returncode == 2
    assert "bend_stiffness_nm2" in out.stderr and "valid range" in out.stderr
    assert out.stdout == ""


@pytest.mark.slow
def test_bench_sim_reports_one_entry_per_configuration():
    out = _dlo("bench", "sim", "--envs", "1,2", "--device", "cpu", "--repeats", "1", "--json")
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    assert [r["envs"] for r in result["results"]] == [1, 2]
    for r in result["results"]:
        assert r["device"] == "cpu" and r["rollouts_per_s"] > 0 and r["sim_seconds_per_s"] > 0
        assert r["diverged"] == 0 and r["max_stretch_ratio"] < 1.02
