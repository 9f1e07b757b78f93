"""`dlo trial --ray` on a local Ray instance of its own (issue 19): the same trials as one local cell.

Apart from tests/test_cluster_ray.py's instance: there, in two of three full-suite runs, the Ctrl-C
test's child outlived its cancelled task by more than 30 s after trial tasks had run on the same
workers (cause not found; alone, after this module's test, it passed)."""

from __future__ import annotations

import os

import pytest
import ray

from workbench.cluster import Resources, connect


@pytest.fixture(scope="module")
def cluster():
    os.environ.setdefault("RAY_worker_niceness", "0")  # what `connect` gives a local instance it starts
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        yield connect(resources=Resources(num_cpus=1))  # joins the instance above
    finally:
        ray.shutdown()


@pytest.mark.slow
def test_trials_on_ray_run_the_local_grid(cluster):
    """`dlo trial --ray`'s grid: each task a cell of its own from the policy's bytes; the same scenes,
    perception, chosen primitives and outcomes as one local cell. The rope follows the executed
    motion as the bridge's state stream reported it (wall-clock samples), so distances agree to
    within that stream's jitter, not bit for bit."""
    from models.insertion_policy import DEFAULT_POLICY_PATH, load_policy
    from workbench.trial.grid import run_grid

    model = load_policy(DEFAULT_POLICY_PATH)
    grid = dict(dlos=["medium_nylon", "silk"], angles_deg=[90.0], trials=3, seed=1, search=False)
    local = run_grid(model, DEFAULT_POLICY_PATH, cells=1, **grid)
    remote = run_grid(model, DEFAULT_POLICY_PATH, cluster=cluster, **grid)
    assert remote["ray_tasks"] == 2 and remote["cells"] is None  # 6 trials, 5 per task
    assert len(remote["trials"]) == len(local["trials"]) == 6
    for a, b in zip(local["trials"], remote["trials"]):
        assert (a["dlo"], a["angle_deg"], a["seed"]) == (b["dlo"], b["angle_deg"], b["seed"])
        assert a["perceived"] == b["perceived"] and a["action"] == b["action"]
        assert (a["success"], a["failed_stage"]) == (b["success"], b["failed_stage"]), (a, b)
        if a["avg_distance_cm"] is not None:
            assert abs(a["avg_distance_cm"] - b["avg_distance_cm"]) < 0.2, (a, b)
    assert [r["successes"] for r in local["rows"]] == [r["successes"] for r in remote["rows"]]
    assert all(r.frame is not None for r in remote["results"])  # the contact sheet's frames came back


def test_trials_on_ray_refuse_a_real_arm(capsys, tmp_path):
    from workbench.cli import main

    code = main(["trial", "--backend", "franka", "--robot-ip", "10.0.0.2", "--ray", "--out", str(tmp_path / "t")])
    assert code == 2 and "a real arm is one cell" in capsys.readouterr().err
    assert not (tmp_path / "t").exists()
