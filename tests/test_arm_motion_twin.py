"""The arm's motion as a twin: the bridge executes each phase rest to rest (workbench/bridge/timing.py),
the task's PD primitive blends them; a floppy rope tells the two apart, and the rest-to-rest
profile (``sim.primitive.executed_on_arm``) predicts what the planned joint trajectory does."""

from __future__ import annotations

import numpy as np
import pytest

from sim.primitive import (
    PrimitiveConfig,
    executed_on_arm,
    layout_config,
    pd_trajectory,
    primitive_trajectory,
    rest_to_rest_trajectory,
)


def test_rest_to_rest_profile_stops_at_every_waypoint_and_keeps_the_pd_frames():
    dt = 1.0 / 60.0
    config = PrimitiveConfig()
    wps = np.array([[[0.0, 0.0, 0.0, np.pi], [0.0, 0.0, 0.3, np.pi], [0.2, 0.0, 0.2, 2.0], [0.3, 0.0, 0.1, 2.5]]])
    wps = np.concatenate([wps, wps[:, -1:]], axis=1)  # the hold phase
    poses = rest_to_rest_trajectory(wps, dt, config)
    assert poses.shape == pd_trajectory(wps, dt, config).shape
    ends = np.cumsum([int(round(d / dt)) for d in config.phase_durations_s])
    np.testing.assert_allclose(poses[0, ends], wps[0, 1:], atol=1e-12)  # every phase ends on its waypoint
    speed = np.linalg.norm(np.diff(poses[0, :, :3], axis=0), axis=1) / dt
    for e in ends[:-1]:
        assert speed[e - 1] < 0.02 and speed[e] < 0.02  # at rest on both sides of a waypoint [m/s]
    # straight: every pose of the transfer lies on the segment from the lifted pose to p0
    a, b = wps[0, 1, :3], wps[0, 2, :3]
    seg = poses[0, ends[0] : ends[1] + 1, :3]
    off = np.linalg.norm(np.cross(seg - a, b - a), axis=1) / np.linalg.norm(b - a)
    assert off.max() < 1e-12


def test_an_unknown_profile_is_refused_by_name():
    with pytest.raises(ValueError, match="rest_to_rest"):
        primitive_trajectory(
            np.zeros((1, 7)),
            np.zeros((1, 40, 3)),
            np.array([[0.5, 0.0, 0.2]]),
            np.array([1.5]),
            1 / 60,
            PrimitiveConfig(profile="bang_bang"),
        )


def _planned_outcome(env, scene, grasp: int, start, end, lift_m: float) -> bool:
    """The scene's rope driven by the bridge's planned joint trajectory (the sim backend executes
    the plan as planned), through the trial's own conversion from TCP samples to clamp poses."""
    from workbench.bridge.kinematics import READY_Q, Kinematics, robot_spec
    from workbench.bridge.planner import Planner, preview, ring_from_message
    from workbench.bridge_messages import ring_message
    from workbench.trial.run import Recording, bridge_primitive, clamp_trajectory, rope_outcome

    kin = Kinematics(robot_spec("panda"))
    table = env._start[0]
    plan = Planner(kin).plan_primitive(
        bridge_primitive(table[grasp], start, end, lift_m), READY_Q, ring=ring_from_message(ring_message(scene.ring))
    )
    pv = preview(plan, kin, 0.01, 0.5)
    t = np.asarray(pv["trajectory"]["t"])
    names = np.full(len(t), "", dtype=object)
    for st in pv["steps"]:
        if st["type"] == "segment":
            names[(t >= st["t_start_s"] - 1e-9) & (t <= st["t_start_s"] + st["duration_s"] + 1e-9)] = st["name"]
    rec = Recording(list(t), [tuple(p) for p in pv["trajectory"]["tcp_sim"]], list(names), [0] * len(t))
    clamp, _ = clamp_trajectory(rec, table[grasp], env.timing.frame_dt_s)
    return bool(rope_outcome(env, scene, grasp, clamp)["success"])


@pytest.mark.slow
def test_the_rest_to_rest_twin_predicts_the_arms_outcome_where_the_pd_primitive_does_not():
    """Thin nylon at 90 degrees, the Table III grid's scenes (seed 1), the shipped policy on the
    truth: the arm's planned motion misses some that the PD primitive inserts, and the rest-to-rest
    twin gives the arm's verdict on every one."""
    from models.insertion_policy import DEFAULT_POLICY_PATH, load_policy, true_flexibility
    from sim.env import DLOInsertionEnv, Flexibility, TaskConfig
    from workbench.trial.cell import PAPER_ANGLES_DEG, PAPER_DLOS
    from workbench.trial.grid import grid_scenes

    model = load_policy(DEFAULT_POLICY_PATH, expect_layout="arm")
    scenes = [s for s in grid_scenes(PAPER_DLOS, PAPER_ANGLES_DEG, 10, 1) if s.dlo == "thin_nylon"]
    scenes = [s for s in scenes if s.angle_deg == 90.0][:4]
    seen = DLOInsertionEnv(1, TaskConfig(flexibility=Flexibility.GIVEN), flexibility_fn=true_flexibility)
    blind = DLOInsertionEnv(1, TaskConfig(flexibility=Flexibility.NONE))
    arm = layout_config("arm")
    verdicts = []
    for scene in scenes:
        obs = seen.set_scenes({**scene.env_scene(), "flexibility": np.asarray(true_flexibility([scene.material]))})
        action = model.predict(obs, deterministic=True)[0]
        ring = scene.ring
        outcome = {}
        for name, config in (("pd", arm), ("twin", executed_on_arm(arm))):
            g, poses, decoded = primitive_trajectory(
                action,
                seen._start,
                np.array([ring.centre_m]),
                np.array([ring.angle_rad]),
                seen.timing.frame_dt_s,
                config,
            )
            from workbench.trial.run import rope_outcome

            outcome[name] = bool(rope_outcome(blind, scene, int(g[0]), poses[0])["success"])
        start, end = decoded["start_pose"][0], decoded["end_pose"][0]
        blind.set_scenes(scene.env_scene())
        outcome["arm"] = _planned_outcome(blind, scene, int(g[0]), start, end, arm.lift_height_m)
        verdicts.append(outcome)
    assert all(v["twin"] == v["arm"] for v in verdicts), verdicts
    assert any(v["pd"] and not v["arm"] for v in verdicts), verdicts
