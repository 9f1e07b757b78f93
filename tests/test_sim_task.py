"""The insertion task's pieces: primitive decoding, the PD trajectory, equation (3), the env."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from sim.env import DLOInsertionEnv, TaskConfig
from sim.insertion import insertion_metrics
from sim.primitive import GRASP_PITCH_RAD, PrimitiveConfig, decode_action, head_down_pitch, pd_trajectory

RING = dict(ring_centre_m=(0.2, 0.0, 0.2), ring_angle_rad=0.0, inner_radius_m=0.015, depth_m=0.04)


def _vertical_rope(head_z: float, x: float = 0.2) -> np.ndarray:
    """A rope whose head (particle 0) is lowest, hanging straight down at x."""
    return np.stack([np.full(40, x), np.zeros(40), head_z + 0.012 * np.arange(40)], axis=1)


def test_rope_through_the_hole_is_in_and_out():
    m = insertion_metrics(_vertical_rope(0.10), max_stretch_ratio=1.0, **RING)
    assert m["rope_in"] and m["rope_out"] and m["success"]
    assert m["d_floor_m"] == pytest.approx(0.08, abs=1e-9)
    assert m["avg_distance_cm"] == pytest.approx(8.0)
    assert m["reward"] == pytest.approx(0.5 * 2 + 10 * 0.08)


def test_rope_halfway_in_the_hole_is_in_not_out():
    m = insertion_metrics(_vertical_rope(0.19), max_stretch_ratio=1.0, **RING)
    assert m["rope_in"] and not m["rope_out"]
    assert m["reward_terms"]["distance"] == pytest.approx(5 * m["d_ceil_m"])


def test_rope_beside_the_ring_is_not_in_and_pays_its_distance():
    m = insertion_metrics(_vertical_rope(0.10, x=0.30), max_stretch_ratio=1.0, **RING)
    assert not m["rope_in"] and not m["success"]
    assert m["reward"] == pytest.approx(-10 * m["d_floor_m"])
    assert m["avg_distance_cm"] < 0


def test_overstretched_rope_is_penalised_and_terms_sum_to_the_reward():
    m = insertion_metrics(_vertical_rope(0.10), max_stretch_ratio=1.25, **RING)
    assert m["reward_terms"]["stretch_penalty"] == -2.0
    assert m["reward"] == pytest.approx(sum(m["reward_terms"].values()))


def test_actions_map_into_the_ring_frame_rectangles():
    cfg = PrimitiveConfig()
    rng = np.random.default_rng(0)
    act = rng.uniform(-1, 1, (200, 7))
    angle = rng.uniform(0, 0.75 * np.pi, 200)
    centre = np.tile([0.2, 0.0, 0.2], (200, 1))
    d = decode_action(act, centre, angle, 40, cfg)
    assert d["grasp_index"].min() >= 1 and d["grasp_index"].max() <= 38
    a = np.stack([np.sin(angle), np.zeros(200), -np.cos(angle)], axis=1)  # the paper's theta
    s0 = np.einsum("ij,ij->i", d["start_pose"][:, :3] - centre, a)
    assert np.all((s0 >= cfg.p0_s_range_m[0] - 1e-9) & (s0 <= cfg.p0_s_range_m[1] + 1e-9))
    assert np.all(d["start_pose"][:, 1] == 0.0)
    for pose in (d["start_pose"], d["end_pose"]):
        rotation = pose[:, 3] - GRASP_PITCH_RAD  # the hand never turns past level: wrist above the fingers
        assert np.all(np.abs(rotation) <= np.pi / 2 + 1e-9)
        assert np.all(pose[:, 2] >= cfg.min_gripper_height_m - 1e-12)
    pitch = head_down_pitch(angle)  # the head (behind the clamp) then points along a, within reach
    assert np.allclose(-np.stack([np.cos(pitch), np.zeros(200), -np.sin(pitch)], axis=1), a)
    assert np.all(np.abs(pitch - GRASP_PITCH_RAD) <= np.pi / 2 + 1e-9)
    corners = decode_action(
        np.array([[1, 1, 1, 1, 1, 1, 1], [-1, -1, -1, -1, -1, -1, -1.0]]), centre[:2], np.full(2, np.pi / 2), 40, cfg
    )
    assert corners["grasp_index"].tolist() == [38, 1]
    assert np.allclose(corners["end_pose"][:, 0] - 0.2, [cfg.pT_s_range_m[1], cfg.pT_s_range_m[0]])
    assert cfg.pT_s_range_m[1] <= -0.02 - 0.015  # the fingers stay out of the 4 cm deep ring
    assert np.allclose(corners["end_pose"][:, 3] - GRASP_PITCH_RAD, [np.pi / 2, -np.pi / 2])
    with pytest.raises(ValueError, match="NaN"):
        decode_action(np.full((1, 7), np.nan), centre[:1], angle[:1], 40)


def test_ring_angle_is_the_papers_theta():
    from sim.ring import Ring, angle_of_direction

    assert np.allclose(Ring(angle_rad=0.0).axis, [0.0, 0.0, -1.0])  # hole faces up: insert downwards
    assert np.allclose(Ring(angle_rad=np.pi / 2).axis, [1.0, 0.0, 0.0])  # fix theta: horizontal
    assert Ring(angle_rad=0.75 * np.pi).axis[2] > 0.0  # the hardest angles insert upwards
    assert np.isclose(angle_of_direction(Ring(angle_rad=2.0).axis), 2.0)


def test_pd_trajectory_respects_the_speed_limit_and_arrives():
    cfg = PrimitiveConfig()
    wps = np.array(
        [[[0, 0, 0, 0], [0, 0, 0.3, 0], [0.3, 0, 0.4, -1.5], [0.35, 0, 0.2, -1.6], [0.35, 0, 0.2, -1.6]]], dtype=float
    )
    poses = pd_trajectory(wps, 1 / 60, cfg)
    speed = np.linalg.norm(np.diff(poses[0, :, :3], axis=0), axis=1) * 60
    assert speed.max() <= cfg.max_speed_m_per_s + 1e-9
    np.testing.assert_allclose(poses[0, -1], wps[0, -1], atol=2e-3)


def test_env_passes_gymnasium_and_sb3_checks():
    from gymnasium.utils.env_checker import check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    env = gym.make("DLOInsertion-v0", task=TaskConfig(flexibility="random"))
    check_env(env.unwrapped, skip_render_check=True)
    sb3_check_env(DLOInsertionEnv(task=TaskConfig(flexibility="random")), warn=True)


def test_env_is_deterministic_for_a_seed_and_logs_its_reward_terms():
    env = DLOInsertionEnv(num_envs=4, task=TaskConfig(theta="fix"))
    action = np.random.default_rng(3).uniform(-1, 1, (4, 7))
    obs_a = env.reset_batch(seed=7)
    rew_a, infos = env.step_batch(action)
    obs_b = env.reset_batch(seed=7)
    rew_b, _ = env.step_batch(action)
    np.testing.assert_array_equal(obs_a, obs_b)
    np.testing.assert_allclose(rew_a, rew_b, atol=1e-6)
    for info, r in zip(infos, rew_a):
        assert info["reward"] == pytest.approx(r) == pytest.approx(sum(info["reward_terms"].values()))
    assert np.allclose(obs_a[:, 80 + 2], np.pi / 2)  # fix theta


def test_a_sensible_primitive_inserts_most_ropes_into_a_wide_ring():
    """Grasp 10 cm behind the head, start before the ring with the hand level (at fix theta the
    head then points along the axis), push up to the gripper's stop 2 cm before the entry face:
    the head reaches 4 cm past the exit face. A hand-written policy must succeed often, or the
    task is broken."""
    env = DLOInsertionEnv(num_envs=16, task=TaskConfig(theta="fix"))
    env.reset_batch(seed=1, options={"ring_radius_m": 0.025})
    action = np.zeros((16, 7))
    action[:, 0], action[:, 3] = -0.55, 1.0
    _, infos = env.step_batch(action)
    assert sum(i["success"] for i in infos) >= 8
    assert not any(i["diverged"] for i in infos)


def test_env_refuses_bad_configuration():
    with pytest.raises(ValueError, match="theta"):
        DLOInsertionEnv(task=TaskConfig(theta="sideways"))
    with pytest.raises(ValueError, match="flexibility_fn"):
        DLOInsertionEnv(task=TaskConfig(flexibility="given"))
    with pytest.raises(RuntimeError, match="reset"):
        DLOInsertionEnv().step(np.zeros(7))


def test_set_scenes_poses_explicit_scenes_and_names_what_is_wrong():
    from sim.env import F_REF_PER_M, RADIUS_REF_M
    from sim.materials import PRESETS

    env = DLOInsertionEnv(2, task=TaskConfig(flexibility="random"))
    scenes = {
        "ring_centre_m": [[0.2, 0.0, 0.2], [0.25, 0.0, 0.2]],
        "ring_angle_rad": [1.0, 1.5],
        "ring_radius_m": [0.01, 0.02],
        "materials": [PRESETS["silk"], PRESETS["wire_rope"]],
        "head_x_m": [-0.4, -0.35],
        "flexibility": [30.0, 3.0],
    }
    obs = env.set_scenes(scenes)
    assert obs.shape == (2, 85)
    assert np.allclose(obs[:, -1], np.array([30.0, 3.0]) / F_REF_PER_M)  # f scaled to order one
    assert np.allclose(obs[:, -2], np.array([0.01, 0.02]) / RADIUS_REF_M)
    assert np.isclose(obs[1, 0], -0.35)  # the rope's head x
    with pytest.raises(ValueError, match="flexibility"):
        env.set_scenes({k: v for k, v in scenes.items() if k != "flexibility"})
    with pytest.raises(ValueError, match="inner_radius"):
        env.set_scenes({**scenes, "ring_radius_m": [0.01, 0.5]})


def _random_scenes(rng, E):
    centre = np.zeros((E, 3))
    centre[:, 0] = rng.uniform(0.15, 0.25, E)
    centre[:, 2] = rng.uniform(0.20, 0.35, E)
    return centre, rng.uniform(0.0, 0.75 * np.pi, E)


def test_the_paper_layouts_picker_never_enters_the_hole_or_the_wall():
    """Every frame of 2,000 random primitives (and of actions aimed straight at the entry face)
    stays out of the ring's cylinder past its entry face; a path driven straight through the ring
    is stopped at the face by the projection, which moves no frame outside the cylinder."""
    import dataclasses

    from sim.env import table_rope
    from sim.primitive import layout_config, primitive_trajectory
    from sim.ring import Ring, insertion_direction

    rng = np.random.default_rng(3)
    E = 2000
    actions = rng.uniform(-1.0, 1.0, (E, 7))
    actions[:50, 3], actions[:50, 4] = 1.0, 0.0  # pT on the entry face, on the axis
    centre, theta = _random_scenes(rng, E)
    rope = np.repeat(table_rope(0.0)[None], E, axis=0)
    ring, paper = Ring(), layout_config("paper")

    def inside(poses):
        a = insertion_direction(theta)[:, None, :]
        d = poses[..., :3] - centre[:, None]
        u = np.sum(d * a, axis=-1)
        rho = np.linalg.norm(d - u[..., None] * a, axis=-1)
        return (rho < ring.outer_radius_m) & (u > -0.5 * ring.depth_m + 1e-9)

    _, poses, _ = primitive_trajectory(actions, rope, centre, theta, 1 / 60, paper)
    _, raw, _ = primitive_trajectory(
        actions, rope, centre, theta, 1 / 60, dataclasses.replace(paper, stop_at_entry_face=False)
    )
    assert not inside(poses).any() and not inside(raw).any()  # the rectangles alone keep the PD out
    from sim.primitive import stop_at_entry_face

    through = np.zeros((1, 101, 4))  # along the axis of a ring at theta = pi/2, from 10 cm before to 10 cm past
    through[0, :, 0] = 0.2 + np.linspace(-0.1, 0.1, 101)
    through[0, :, 2] = 0.3
    beside = through.copy()
    beside[0, :, 2] += 0.05  # 5 cm off the axis: outside the 4 cm outer radius
    for path, moved in ((through, True), (beside, False)):
        out = stop_at_entry_face(path, np.array([[0.2, 0.0, 0.3]]), np.array([np.pi / 2]), 0.04, 0.04)
        assert np.max(out[0, :, 0]) == pytest.approx(0.2 - 0.02 if moved else 0.3)
        assert np.array_equal(out[0, :40], path[0, :40])  # before the face: untouched


def test_the_arm_layout_is_the_default_primitive_and_keeps_its_rectangles():
    from sim.primitive import LAYOUTS, layout_config

    assert layout_config("arm") == PrimitiveConfig() and not PrimitiveConfig().stop_at_entry_face
    arm, paper = LAYOUTS["arm"], LAYOUTS["paper"]
    assert arm.pT_s_range_m == (-0.12, -0.04) and arm.rotation_range_rad == (-np.pi / 2, np.pi / 2)
    assert paper.pT_s_range_m[1] == -0.02 and paper.stop_at_entry_face  # up to the 4 cm ring's face
    assert paper.rotation_range_rad == arm.rotation_range_rad
    with pytest.raises(ValueError, match="arm.*paper"):
        layout_config("softgym")


def test_visual_baseline_without_f_inserts_a_stiff_rope_in_the_paper_layout_not_on_the_arm():
    """VB w/o f grasps 4.8 cm behind the head: the paper's picker takes that stub to the entry face
    and through the 4 cm hole; the arm's hand stops 2 cm before the face, so it cannot."""
    from models.visual_baselines import visual_baseline_actions
    from sim.env import ROPE_RADIUS_M
    from sim.materials import PRESETS, RopeMaterial
    from sim.primitive import layout_config

    wire = PRESETS["wire_rope"]
    wire = RopeMaterial(wire.bend_stiffness_nm2, wire.linear_density_kg_per_m, radius_m=ROPE_RADIUS_M)
    outcome = {}
    for layout in ("arm", "paper"):
        env = DLOInsertionEnv(3, TaskConfig(theta="fix"), primitive=layout_config(layout))
        env.set_scenes(
            {
                "ring_centre_m": [(0.2, 0.0, 0.3)] * 3,
                "ring_angle_rad": [np.pi / 2, 0.6, 1.2],
                "ring_radius_m": [0.01] * 3,
                "materials": [wire] * 3,
                "head_x_m": [0.0] * 3,
            }
        )
        _, infos = env.step_batch(visual_baseline_actions(env, with_flexibility=False))
        outcome[layout] = [i["success"] for i in infos]
    assert outcome == {"paper": [True, True, True], "arm": [False, False, False]}
