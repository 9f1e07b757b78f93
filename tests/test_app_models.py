"""The Flexibility and Policy folders without a browser: the estimate follows the material, Suggest /
Preview / Preflight work with a (real, untrained) SAC checkpoint, and a missing or corrupt model
disables only its own folder, with the reason."""

from __future__ import annotations

import math

import numpy as np
import pytest
from browser import free_port, wait_until

from models.flex_data import label_flexibility
from sim.env import DLOInsertionEnv, TaskConfig
from sim.materials import PRESETS
from workbench.app import WorkbenchViewer
from workbench.app.flexibility import FlexibilityMonitor
from workbench.app.policy import MISSING_PREFIX, table_rope
from workbench.app.scene import SUGGESTED_PARTICLE_COLOR


def untrained_policy(path) -> str:
    """A real SB3 SAC checkpoint, untrained, of the shipped policy's kind (rand theta, with f)."""
    from stable_baselines3 import SAC

    from models.insertion_policy import InsertionVecEnv

    SAC("MlpPolicy", InsertionVecEnv(4, "rand", "true")).save(path)
    return str(path)


@pytest.fixture(scope="module")
def policy_file(tmp_path_factory):
    return untrained_policy(tmp_path_factory.mktemp("policy") / "untrained_sac.zip")


@pytest.fixture(scope="module")
def viewer(policy_file):
    """Not stepping: tests call controller.step() themselves; the flexibility worker runs."""
    v = WorkbenchViewer(port=free_port(), policy_path=policy_file)
    v.flexibility.start()
    yield v
    v.stop()


def test_flexibility_estimate_follows_the_material_and_falls_with_stiffness():
    monitor = FlexibilityMonitor()
    assert monitor.error is None, monitor.error
    gnn_soft, analytic_soft = monitor.compute(PRESETS["medium_nylon"])
    gnn_stiff, analytic_stiff = monitor.compute(PRESETS["thick_nylon"])
    assert math.isclose(analytic_soft, float(label_flexibility([PRESETS["medium_nylon"]])[0]), rel_tol=1e-9)
    assert gnn_stiff < gnn_soft and analytic_stiff < analytic_soft
    assert abs(gnn_soft - analytic_soft) < 0.1 * analytic_soft  # the shipped GNN is within 10 % here


def test_a_rope_the_sliders_allow_but_the_estimator_does_not_know_is_named_in_words(viewer):
    """The sliders' corner (EI 1e-7 N m^2, 10 g/m) did not settle: 'RuntimeError: ... raise
    max_time_s' named a code setting, and the EI line kept the previous material."""
    controller, panel, monitor = viewer.controller, viewer.flex_panel, viewer.flexibility
    controller.set_bend_stiffness_log10(-7.0)
    controller.set_linear_density_g_per_m(10.0)
    monitor.request(controller.state.material)
    assert wait_until(lambda: monitor.failure is not None, timeout_s=30)
    assert "outside what the estimator knows" in monitor.failure and "stiffer or lighter" in monitor.failure
    panel.refresh()
    assert "no estimate" in panel.readout.content and "max_time_s" not in panel.readout.content
    assert "EI 1e-07" in panel.detail.content and "10 g/m" in panel.detail.content
    controller.set_preset("medium_nylon")
    monitor.request(controller.state.material)
    assert wait_until(
        lambda: monitor.failure is None and monitor.latest.material == controller.state.material, timeout_s=30
    )


def test_stiffness_slider_updates_the_flexibility_readout_and_plot(viewer):
    p, panel = viewer.panels, viewer.flex_panel
    p.stiffness.value = -3.5
    material = viewer.state.material
    viewer.flexibility.request(material)  # the frame loop does this when it is running
    assert wait_until(lambda: panel.shown is not None and panel.shown.material == material, timeout_s=10)
    first = panel.readout.content
    p.stiffness.value = -5.0
    viewer.flexibility.request(viewer.state.material)
    assert wait_until(lambda: panel.shown.material == viewer.state.material, timeout_s=10)
    assert panel.readout.content != first and "GNN estimate f =" in panel.readout.content
    panel.refresh()
    panel.refresh()
    assert len(panel.plot.data[0]) >= 2 and panel.plot.data[1][-1] == pytest.approx(panel.shown.gnn_per_m)


def test_table_rope_is_the_rope_the_env_observes():
    env = DLOInsertionEnv(1, task=TaskConfig(flexibility="none"))
    rope = table_rope()
    obs = env.set_scenes(
        {
            "ring_centre_m": [[0.2, 0.0, 0.2]],
            "ring_angle_rad": [1.0],
            "ring_radius_m": [0.015],
            "materials": [PRESETS["medium_nylon"]],
            "head_x_m": [rope[0, 0]],
        }
    )
    assert np.allclose(obs[0, :80].reshape(40, 2), rope[:, [0, 2]], atol=1e-7)


def test_suggest_draws_the_grasp_and_poses_and_preview_plays_it_in_the_simulation(viewer):
    panel, c = viewer.policy_panel, viewer.controller
    assert panel.enabled and not panel.suggest_button.disabled and panel.preview_button.disabled
    s = panel.suggest()
    assert s is not None and 1 <= s.grasp_index <= 38
    assert s.flexibility_per_m == pytest.approx(viewer.flexibility.latest.gnn_per_m)
    assert np.allclose(s.trajectory[0, :3], s.rope_m[s.grasp_index]) and s.start_pose[1] == s.end_pose[1] == 0.0
    assert "grasp particle" in panel.suggestion_info.content and not panel.preview_button.disabled
    assert viewer.markers.grasp_index == s.grasp_index and viewer.markers.marker is not None
    viewer.scene.suggested_index = viewer.markers.grasp_index
    viewer.scene.update(c.step())
    assert tuple(viewer.scene._particles.colors[s.grasp_index]) == SUGGESTED_PARTICLE_COLOR

    assert panel.preview() and c.state.previewing and c.state.grasp_index == s.grasp_index
    for k in range(1, 30):
        c.step()
        assert np.allclose(c.state.gripper_pose, s.trajectory[k])  # one trajectory frame per frame
    while c.state.previewing:
        c.step()
    assert panel.preview_outcome.startswith("preview: ") and "average distance" in panel.preview_info.content
    assert c.state.grasp_index == c.config.grasp_index and c.state.resets == 0  # back to the normal view


def test_preflight_runs_the_suggestion_on_perturbed_scenes_and_clamps_the_scene_count(viewer):
    panel, c = viewer.policy_panel, viewer.controller
    panel.suggest()
    count = c.state.notice_count
    panel.scenes.value = 0
    r = panel.preflight()
    assert r is not None and r.scenes == 1 and c.state.notice_count == count + 1
    assert "clamped to 1" in c.state.notice and panel.scenes.value == 1
    panel.scenes.value = 6
    r = panel.preflight()
    assert r.scenes == 6 and 0.0 <= r.success_rate <= 1.0 and "predicted success" in panel.preflight_info.content
    scenes = viewer.policy.perturbed_scenes(panel.suggestion, viewer.policy.preflight_config)
    assert len(scenes["materials"]) == 64 and scenes["ring_centre_m"][0] == pytest.approx(c.state.ring.centre_m)
    assert (
        np.std(scenes["ring_centre_m"][1:, 0]) > 0.005
        and np.std([m.bend_stiffness_nm2 for m in scenes["materials"]]) > 0
    )
    panel.scenes.value = 64


def test_missing_or_corrupt_models_disable_only_their_folder_with_the_reason(tmp_path):
    corrupt = tmp_path / "flex_gnn.pt"
    corrupt.write_bytes(b"not a torch file")
    bad_zip = tmp_path / "policy.zip"
    bad_zip.write_bytes(b"PK\x03\x04 truncated")
    v = WorkbenchViewer(port=free_port(), policy_path=tmp_path / "absent.zip", flex_model_path=corrupt)
    try:
        assert "unavailable" in v.flex_panel.readout.content and "corrupt" in v.flex_panel.readout.content
        assert not v.flex_panel.plot.visible
        assert v.policy_panel.status.content.startswith(f"**{MISSING_PREFIX}")
        assert "absent.zip" in v.policy_panel.status.content
        for b in (v.policy_panel.suggest_button, v.policy_panel.preview_button, v.policy_panel.preflight_button):
            assert b.disabled
        v.panels.ring_angle.value = 70.0  # everything else still works
        assert math.isclose(math.degrees(v.state.ring.angle_rad), 70.0)
        v.controller.step()
    finally:
        v.stop()
    v = WorkbenchViewer(port=free_port(), policy_path=bad_zip)
    try:
        assert v.policy_panel.status.content.startswith(f"**{MISSING_PREFIX}cannot load policy")
        assert v.policy_panel.suggest_button.disabled and v.flexibility.error is None
    finally:
        v.stop()
