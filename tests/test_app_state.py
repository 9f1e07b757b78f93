"""The viewer's controller and panels without a browser: GUI changes reach the simulator, bad
values are clamped or refused with a notice, and a diverged simulation is reset."""

from __future__ import annotations

import math
import socket

import numpy as np
import pytest

from sim.materials import PRESETS, RopeMaterial
from workbench.app import RopeController, WorkbenchViewer
from workbench.app.state import CUSTOM_PRESET


@pytest.fixture(scope="module")
def viewer():
    """A real viser server on a free loopback port, not stepping (tests call step() themselves)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    v = WorkbenchViewer(port=port)
    yield v
    v.stop()


def simulated_ring(controller: RopeController) -> dict:
    h = controller.sim.parameters()  # the arrays the kernel reads, uploaded on every change
    return {"axis": h["ring_axis"][0].copy(), "centre": h["ring_centre"][0].copy(), "inner": float(h["ring_inner"][0])}


def simulated_bend_compliance(controller: RopeController) -> float:
    return float(controller.sim.parameters()["bend_compliance"][0])


def test_default_scene_holds_particle_10_beside_the_ring():
    c = RopeController()
    assert c.state.ring.centre_m == (0.20, 0.0, 0.30)
    assert math.isclose(c.state.ring.angle_rad, 0.0)
    assert math.isclose(c.state.ring.inner_radius_m, 0.015)
    snap = c.step()
    assert np.allclose(snap.positions_m[10], (0.0, 0.0, 0.45), atol=1e-4)
    assert snap.positions_m[-1, 2] < 0.45 - 0.2  # settled at start: the tail already hangs down
    assert np.all(c.state.ring.signed_distance(snap.positions_m) > -1e-3)


def test_ring_sliders_move_the_simulated_ring(viewer):
    p, c = viewer.panels, viewer.controller
    p.ring_angle.value = 60.0
    assert np.allclose(
        simulated_ring(c)["axis"], (math.sin(math.radians(60)), 0, -math.cos(math.radians(60))), atol=1e-6
    )
    p.ring_radius.value = 2.0
    assert math.isclose(simulated_ring(c)["inner"], 0.02, rel_tol=1e-6)
    p.ring_x.value = 25.0
    p.ring_z.value = 12.0
    assert np.allclose(simulated_ring(c)["centre"], (0.25, 0.0, 0.12), atol=1e-6)
    assert viewer.state.ring_version >= 4


def test_rope_controls_change_the_simulated_material(viewer):
    p, c = viewer.panels, viewer.controller
    p.preset.value = "silk"
    assert c.state.material == PRESETS["silk"]
    assert math.isclose(p.stiffness.value, -7.0, abs_tol=1e-3)  # the slider follows the preset
    p.stiffness.value = -3.0
    assert math.isclose(c.state.material.bend_stiffness_nm2, 1e-3, rel_tol=1e-6)
    assert math.isclose(simulated_bend_compliance(c), 0.012 / 1e-3, rel_tol=1e-5)
    assert p.preset.value == CUSTOM_PRESET
    p.density.value = 25.0
    assert math.isclose(c.state.material.linear_density_kg_per_m, 0.025)


def test_gripper_moves_towards_its_new_height_without_jumping(viewer):
    p, c = viewer.panels, viewer.controller
    z0 = c.state.gripper_pose[2]
    p.height.value = z0 * 100 + 10.0
    c.step()
    step = c.state.gripper_pose[2] - z0
    assert 0 < step <= c.config.gripper_speed_m_per_s / 60 + 1e-9
    for _ in range(60):
        c.step()
    assert math.isclose(c.state.gripper_pose[2], z0 + 0.10, abs_tol=1e-9)
    p.pitch.value = 30.0  # the hand's rotation from level, head towards the ring (clamp pitch pi)
    assert math.isclose(c.state.gripper_target[3], math.pi + math.radians(30))


@pytest.mark.parametrize(
    "handle, bad", [("ring_angle", float("nan")), ("stiffness", float("inf")), ("ring_radius", "abc")]
)
def test_non_numbers_are_refused_with_a_notice_and_change_nothing(viewer, handle, bad):
    c = viewer.controller
    ring, material, count = c.state.ring, c.state.material, c.state.notice_count
    setter = {
        "ring_angle": c.set_ring_angle_deg,
        "stiffness": c.set_bend_stiffness_log10,
        "ring_radius": c.set_ring_inner_radius_cm,
    }[handle]
    setter(bad)
    assert c.state.ring == ring and c.state.material == material
    assert c.state.notice_count == count + 1 and "nothing changed" in c.state.notice
    assert "nothing changed" in viewer.panels.notice.content  # shown in the Status folder


def test_out_of_range_slider_values_are_clamped_with_a_notice(viewer):
    p, c = viewer.panels, viewer.controller
    p.ring_angle.value = 200.0
    assert math.isclose(c.state.ring.angle_rad, math.radians(135))
    assert p.ring_angle.value == 135.0  # the slider springs back to what is simulated
    assert "clamped to 135" in c.state.notice
    p.ring_radius.value = 0.2
    assert math.isclose(c.state.ring.inner_radius_m, 0.01)
    assert "clamped" in p.notice.content


def test_a_ring_over_the_gripper_is_refused_and_changes_nothing(viewer):
    p, c = viewer.panels, viewer.controller
    p.ring_angle.value = 0.0  # hole facing up
    p.ring_z.value = 15.0
    gx, _, gz = c.state.gripper_target[:3]
    p.ring_x.value = gx * 100 + 3.0  # the wall (1-4 cm from the axis) is now below the clamp
    before = c.state.ring
    p.ring_z.value = gz * 100  # ... and would come up around it
    assert c.state.ring == before and p.ring_z.value == 15.0
    assert "refused" in c.state.notice and "gripper" in c.state.notice
    assert np.allclose(simulated_ring(c)["centre"], np.array(before.centre_m), atol=1e-6)


def test_a_material_the_simulator_rejects_is_refused(viewer):
    c = viewer.controller
    before = c.state.material
    assert not c.set_material(RopeMaterial(bend_stiffness_nm2=-1.0, linear_density_kg_per_m=0.01))
    assert c.state.material == before
    assert "bend_stiffness_nm2" in c.state.notice


def test_divergence_resets_the_rope_and_says_so():
    c = RopeController()
    heard = []
    c.on_notice(heard.append)
    blown_up = c.state.positions_m.copy()
    blown_up[20:] += 200.0  # far outside the simulator's 100 m box
    c.sim.set_positions(blown_up)
    snap = c.step()
    assert c.state.resets == 1
    assert heard and "diverged" in heard[-1] and "reset" in heard[-1]
    assert np.all(np.isfinite(snap.positions_m)) and np.abs(snap.positions_m).max() < 1.0
    assert np.allclose(snap.positions_m[10], c.state.gripper_pose[:3], atol=1e-4)
    c.step()
    assert c.state.resets == 1


def test_preset_jumps_with_the_rope_in_the_ring_do_not_diverge():
    c = RopeController()
    for name in ("wire_rope", "silk", "wire_rope", "thick_nylon", "silk", "rubber_rope"):
        c.set_preset(name)
        for _ in range(60):
            c.step()
    assert c.state.resets == 0


def test_the_loop_keeps_real_time(viewer):
    import time

    viewer.start()
    try:
        time.sleep(1.5)
        frame0, t0 = viewer.state.frame, time.perf_counter()
        time.sleep(1.0)
        rate = (viewer.state.frame - frame0) / (time.perf_counter() - t0)
    finally:
        viewer.loop.stop()
    assert 50 <= rate <= 65
    assert viewer.loop.error is None
