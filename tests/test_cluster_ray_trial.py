"""`dlo trial --ray` and the twin-search row's `dlo policy eval --method twin-search --ray` on a local
Ray instance of its own (issue 19): the same trials as one local cell, the same evaluation as the
local one.

Apart from tests/test_cluster_ray.py's instance: there, in two of three full-suite runs, the Ctrl-C
test's child outlived its cancelled task by more than 30 s after trial tasks had run on the same
workers (cause not found; alone, after this module's test, it passed)."""

from __future__ import annotations

import json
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


@pytest.mark.slow
def test_the_twin_search_row_on_ray_is_the_local_evaluation_batch_by_batch(cluster, tmp_path):
    """One task per evaluation batch, each from the policy's bytes with its own searcher and planner:
    the same outcomes, true f and log lines (all but each batch's wall time) as the local run; and
    the same from `--workers 2`'s local processes."""
    from models.insertion_policy import DEFAULT_POLICY_PATH, load_policy, true_flexibility
    from models.policy_eval import _run_episodes, twin_search_evaluator
    from models.twin_search import SearchConfig
    from sim.env import Flexibility
    from workbench.local_pool import LocalPool
    from workbench.policy_reach import arm_plannable
    from workbench.search_eval import run_search_eval

    config = SearchConfig(  # every stage, deepening too, at a few rollouts each
        screen_twins=2,
        explore_candidates=6,
        explore_twins=1,
        policy_samples=2,
        family_members=2,
        refine_candidates=4,
        refine_twins=1,
        verify_candidates=2,
        verify_twins=2,
        deepen_rounds=1,
        deepen_candidates=2,
    )
    model = load_policy(DEFAULT_POLICY_PATH)
    searcher, on_step = twin_search_evaluator(model, 7, "arm", arm_plannable("arm"), config, tmp_path / "local.jsonl")
    success, distance, materials = _run_episodes(
        model, "rand", Flexibility.GIVEN, 24, 7, 0.01, 12, searcher, None, "arm", on_step
    )
    (remote,) = run_search_eval(
        cluster, [DEFAULT_POLICY_PATH], "rand", 24, 7, log_paths=[tmp_path / "ray.jsonl"], config=config, num_envs=12
    )
    assert remote["success"] == success and remote["avg_distance_cm"] == distance
    assert remote["f_true_per_m"] == [float(f) for f in true_flexibility(materials)]

    def lines(name):
        rows = [json.loads(line) for line in (tmp_path / name).read_text().splitlines()]
        return [{k: v for k, v in r.items() if k != "batch_seconds"} for r in rows]

    local, ray_log = lines("local.jsonl"), lines("ray.jsonl")
    assert len(local) == 24 and ray_log == local
    assert [r["batch"] for r in ray_log] == [0] * 12 + [1] * 12
    assert any("verify" in r["stages"] for r in local), "no scene went past the screen: nothing was compared"

    # `--workers 2`: the same tasks as spawned processes of this machine, no Ray
    (pooled,) = run_search_eval(
        LocalPool(2),
        [DEFAULT_POLICY_PATH],
        "rand",
        24,
        7,
        log_paths=[tmp_path / "pool.jsonl"],
        config=config,
        num_envs=12,
    )
    assert pooled == remote and lines("pool.jsonl") == local
