"""`dlo trial`: one trial end to end on the sim backend, each stage's refusal named, the rope
following the executed (not the planned) trajectory."""

from __future__ import annotations

import dataclasses
import json
import threading

import numpy as np
import pytest

from workbench.trial import run as trial_run
from workbench.trial.cell import sample_scene

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def cell():
    from models.insertion_policy import DEFAULT_POLICY_PATH, load_policy
    from sim.env import DLOInsertionEnv, TaskConfig
    from workbench.bridge.local import spawn_bridge
    from workbench.trial.grid import BridgeCell

    bridge = spawn_bridge(BridgeCell().args())
    try:
        yield {
            "model": load_policy(DEFAULT_POLICY_PATH),
            "env": DLOInsertionEnv(1, TaskConfig(flexibility="none")),
            "bridge": (bridge.endpoint, bridge.state_endpoint),
        }
    finally:
        bridge.stop()


def _held(scene):
    from workbench.perception.render import settle_ropes

    return settle_ropes([scene.material])[0]


@pytest.fixture(scope="module")
def medium_trial(cell):
    """A medium nylon at 90 degrees that the simulated primitive inserts, run for real, with the
    state stream it recorded."""
    scene = sample_scene("medium_nylon", 90.0, 7)
    kept = {}
    record = trial_run.clamp_trajectory

    def spy(recording, particle, dt, **kw):
        kept["recording"], kept["particle"] = recording, particle
        return record(recording, particle, dt, **kw)

    trial_run.clamp_trajectory = spy
    try:
        result = trial_run.run_trial(scene, cell["model"], cell["bridge"], cell["env"], _held(scene))
    finally:
        trial_run.clamp_trajectory = record
    return scene, result, kept


def test_a_trial_runs_every_stage_on_the_sim_backend_and_perceives_what_is_there(medium_trial):
    from models.insertion_policy import true_flexibility

    scene, result, _ = medium_trial
    assert result.failed_stage is None and result.success, result.reason
    assert result.avg_distance_cm > 0 and result.executed_s > 3.0 and result.state_rate_hz >= 50.0
    p = result.perceived
    assert np.linalg.norm(np.subtract(p["ring_centre_m"], scene.ring.centre_m)) < 0.003
    assert abs(p["ring_angle_deg"] - 90.0) < 1.0
    label = float(true_flexibility([scene.material])[0])
    assert abs(p["flexibility_per_m"] - label) < 0.25 * label  # the GNN on the perceived frame, not the label
    assert set(result.timings_s) == {"perception", "policy", "execution", "rope"}
    json.dumps(result.as_dict())


def test_the_rope_follows_the_executed_trajectory_not_the_plan(cell, medium_trial):
    """The same recording cut when the insertion is half done (as a stop would leave it) ends with
    the rope outside the ring: the outcome comes from what the arm did."""
    scene, result, kept = medium_trial
    rec, particle = kept["recording"], kept["particle"]
    env, grasp = cell["env"], None
    env.set_scenes(scene.env_scene())
    grasp = int(np.argmin(np.linalg.norm(env._start[0] - particle, axis=1)))
    full, _ = trial_run.clamp_trajectory(rec, particle, env.timing.frame_dt_s)
    insert = [k for k, s in enumerate(rec.step) if s == "insert"]
    cut = insert[0] + len(insert) // 3
    stopped = dataclasses.replace(rec, **{f: getattr(rec, f)[:cut] for f in ("t_s", "tcp_sim", "step", "motion_id")})
    short, _ = trial_run.clamp_trajectory(stopped, particle, env.timing.frame_dt_s)
    assert trial_run.rope_outcome(env, scene, grasp, full)["success"]
    assert not trial_run.rope_outcome(env, scene, grasp, short)["success"]
    # held where the hand closed on it: the clamp starts at the particle, not at the TCP above it
    assert np.allclose(full[0, :3], particle, atol=1e-6) and rec.tcp_sim[0][2] > particle[2] + 0.005


def test_a_frame_without_the_rope_is_a_perception_failure(cell, monkeypatch):
    from workbench.trial import cell as cell_module

    real = cell_module.render_estimation_frame

    def no_rope(scene, held):
        _, background, camera = real(scene, held)
        return background, background, camera

    monkeypatch.setattr(trial_run, "render_estimation_frame", no_rope)
    scene = sample_scene("thin_nylon", 66.0, 3)
    result = trial_run.run_trial(scene, cell["model"], cell["bridge"], cell["env"], _held(scene))
    assert result.failed_stage == "perception" and "NoRopeFound" in result.reason and not result.success
    assert result.frame is not None  # the refused frame is kept for the contact sheet


def test_a_plan_the_bridge_refuses_is_a_plan_failure(cell, monkeypatch):
    def out_of_reach(model, perceived, table, config, dt, *search):
        action, grasp, start, end = real_decide(model, perceived, table, config, dt, *search)
        return action, grasp, start, np.array([2.0, 0.0, 0.3, end[3]])  # 2 m away

    real_decide = trial_run.decide
    monkeypatch.setattr(trial_run, "decide", out_of_reach)
    scene = sample_scene("thin_nylon", 66.0, 3)
    result = trial_run.run_trial(scene, cell["model"], cell["bridge"], cell["env"], _held(scene))
    assert result.failed_stage == "plan" and "out_of_workspace" in result.reason, result.reason


def test_a_motion_stopped_by_the_e_stop_is_an_execution_failure(cell):
    from workbench.bridge.client import BridgeClient

    scene = sample_scene("thin_nylon", 66.0, 3)
    done = threading.Event()

    def stop_during_the_motion():
        with BridgeClient(cell["bridge"][0]) as client:
            while not done.is_set():
                state = client.status()
                if state.motion.get("step") == "transfer":
                    client.stop()
                    return
                done.wait(0.02)

    stopper = threading.Thread(target=stop_during_the_motion)
    stopper.start()
    try:
        result = trial_run.run_trial(scene, cell["model"], cell["bridge"], cell["env"], _held(scene))
    finally:
        done.set()
        stopper.join()
    assert result.failed_stage == "execution" and "stopped" in result.reason, result.reason
    # the next trial recovers the e-stop and homes the arm first
    trial_run.home_arm(cell["bridge"][0])


def test_dlo_trial_refuses_bad_arguments_in_one_line(capsys):
    from workbench.cli import main

    for argv, words in (
        (["--dlos", "hemp"], "unknown"),
        (["--angles", "200"], "outside"),
        (["--backend", "franka"], "--robot-ip"),
        (["--trials", "0"], "at least 1"),
        (["--search", "--policy", "static/models/policies/arm_theta-rand_flex-false_seed-0.pt"], "takes no f"),
    ):
        assert main(["trial", *argv]) == 2
        err = capsys.readouterr().err.strip()
        assert words in err and len(err.splitlines()) == 1, err


def test_a_trial_executes_through_the_franka_backend_against_franky_sim():
    """The real arm's code path (franky) on franky-sim's FR3: the same stages, the rope following
    what franky-sim's arm did."""
    from models.insertion_policy import DEFAULT_POLICY_PATH, load_policy
    from sim.env import DLOInsertionEnv, TaskConfig
    from workbench.bridge.local import spawn_bridge
    from workbench.trial.grid import BridgeCell

    bridge = spawn_bridge(BridgeCell("franka", franky_sim=True).args())
    try:
        scene = sample_scene("thin_nylon", 90.0, 11)
        result = trial_run.run_trial(
            scene,
            load_policy(DEFAULT_POLICY_PATH),
            (bridge.endpoint, bridge.state_endpoint),
            DLOInsertionEnv(1, TaskConfig(flexibility="none")),
            _held(scene),
        )
    finally:
        bridge.stop()
    assert result.failed_stage in (None, "insertion"), result.reason
    assert result.executed_s > 3.0 and result.state_rate_hz >= 50.0 and result.avg_distance_cm is not None


def test_the_operator_judges_a_real_arm_and_the_twin_is_kept_beside():
    scene = sample_scene("silk", 110.0, 0)
    answers = iter(["maybe", "y", "3.5"])
    assert trial_run.operator_judge(scene, ask=lambda _prompt: next(answers)) == (True, 3.5)
    answers = iter(["n", ""])
    assert trial_run.operator_judge(scene, ask=lambda _prompt: next(answers)) == (False, None)
