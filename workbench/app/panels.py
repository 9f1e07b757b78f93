"""The GUI: a Status line and the Ring, Rope and Gripper folders, mirroring the controller's setters.

Callbacks are one line into the controller; afterwards every control is re-synchronised from the
state, so a clamped or refused value springs back to what is really simulated and a preset moves
the stiffness and density sliders with it.
"""

from __future__ import annotations

import math
import threading

from sim.materials import PRESETS
from workbench.app import params
from workbench.app.controller import RopeController, hand_pitch_deg
from workbench.app.scene_file import Scene, parse_scene, scene_json
from workbench.app.state import CUSTOM_PRESET

NOTICE_SECONDS = 8.0
"""How long a notice's pop-up stays; the Status folder keeps the last one."""

HELP_LINE = (
    "**DLO insertion workbench** · Policy: Suggest, Preview, Preflight · Robot: Plan, Arm, "
    "Run · Escape = STOP · legend and terms under About"
)

ABOUT = """**DLO insertion workbench**: a rope simulated live (Warp XPBD) beside a ring; estimate its
flexibility, let the SAC policy suggest a grasp and an insertion, preview it, and run it on the arm
(Li & Choi, *Learning for DLO Insertion Leveraging Flexibility Estimation from Visual Cues*).

**Legend**: orange rope (red bead: the held particle), blue ring. Policy: green sphere = the
particle the policy would pick, green / purple palms = start / end gripper poses, green line = the gripper's path,
dark grey line = the rope on the table as the policy saw it. Camera: cyan = the rope perceived in a
frame. Robot: the planned TCP path; while idle the arm is drawn holding the rope at the clamp
(its joints solved for that pose; a Plan starts from the joints the bridge reports).
Sweep: success against ring angle for this rope and policy. Runs: every Preview and robot run,
saved under `runs/workbench/` (the `.html` plays offline) and replayed here.

**Distance** (Preview, Preflight, the robot's verdict, Table II): how far the rope's head got past
the ring's far face [cm]; negative when it did not get through (then minus its distance to that
face). **Inserted**: the rope crossed both faces inside the hole.

Keys: Escape = STOP robot, from anywhere on the page."""


class ControlPanels:
    """Builds the folders on ``server.gui`` and keeps them in step with ``controller.state``."""

    def __init__(self, server, controller: RopeController, policy_name=lambda: None):
        """``policy_name()``: the policy file the page runs, written into saved scenes."""
        self._server = server
        self._controller = controller
        self._local = threading.local()  # marks writes-back, so they do not re-enter the controller
        gui = server.gui
        c = controller
        self.help = gui.add_markdown(HELP_LINE)
        with gui.add_folder("About", expand_by_default=False):
            self.about = gui.add_markdown(ABOUT)
        with gui.add_folder("Status"):
            self.notice = gui.add_markdown("No notices.")
            self.stats = gui.add_markdown("starting...")
        with gui.add_folder("Ring"):
            self.ring_angle = self._slider(gui, params.RING_ANGLE_DEG, c.set_ring_angle_deg)
            self.ring_radius = self._slider(gui, params.RING_INNER_RADIUS_CM, c.set_ring_inner_radius_cm)
            self.ring_x = self._slider(gui, params.RING_X_CM, c.set_ring_x_cm)
            self.ring_z = self._slider(gui, params.RING_Z_CM, c.set_ring_z_cm)
        with gui.add_folder("Rope"):
            self.preset = gui.add_dropdown("material", (*PRESETS, CUSTOM_PRESET), initial_value=c.state.preset)
            self.preset.on_update(lambda _: self._apply(lambda: c.set_preset(self.preset.value)))
            self.stiffness = self._slider(gui, params.BEND_STIFFNESS_LOG10, c.set_bend_stiffness_log10)
            self.density = self._slider(gui, params.LINEAR_DENSITY_G_PER_M, c.set_linear_density_g_per_m)
        with gui.add_folder("Gripper"):
            self.height = self._slider(gui, params.GRIPPER_HEIGHT_CM, c.set_gripper_height_cm)
            self.pitch = self._slider(gui, params.GRIPPER_PITCH_DEG, c.set_gripper_pitch_deg)
        self._policy_name = policy_name
        with gui.add_folder("Scene"):
            self.reset = gui.add_button("Reset scene", hint="the default ring, rope and gripper")
            self.reset.on_click(lambda _: self._apply(c.reset_scene))
            self.save = gui.add_button("Save scene", hint="download ring, rope, gripper and policy as JSON")
            self.save.on_click(lambda event: self._save(event.client))
            self.load = gui.add_upload_button(
                "Load scene", mime_type="application/json", hint="a JSON saved by Save scene"
            )
            self.load.on_upload(lambda _: self.load_scene(self.load.value.content))
        self.sync()
        controller.on_notice(self.show_notice)

    def current_scene(self) -> Scene:
        s = self._controller.state
        return Scene(s.ring, s.material, s.preset, tuple(float(v) for v in s.gripper_target), self._policy_name())

    def _save(self, client) -> None:
        if client is not None:
            client.send_file_download("scene.json", scene_json(self.current_scene()), save_immediately=True)

    def load_scene(self, data: bytes) -> bool:
        """Apply a saved scene; False, with a notice naming what is wrong, if it is refused."""
        c = self._controller
        try:
            scene = parse_scene(data, c.state.ring)
        except ValueError as err:
            c.notify(f"refused: {err}; nothing changed")
            return False
        ok = self._apply(lambda: c.set_scene(scene.ring, scene.material, scene.preset, scene.gripper_pose))
        if ok and scene.policy is not None and scene.policy != self._policy_name():
            c.notify(f"scene loaded; it was saved with policy {scene.policy}, this page runs {self._policy_name()}")
        return bool(ok)

    def _slider(self, gui, rng: params.Range, setter):
        handle = gui.add_slider(
            f"{rng.label.split()[-1]} [{rng.unit}]",
            rng.low,
            rng.high,
            rng.step,
            rng.low,
            hint=f"{rng.label} in {rng.unit}, {rng.low:g} to {rng.high:g}",
        )
        handle.on_update(lambda _: self._apply(lambda: setter(handle.value)))
        return handle

    def _apply(self, change):
        """Run ``change()`` (a controller setter) and re-synchronise the controls; its result."""
        if getattr(self._local, "syncing", False):
            return None
        result = change()
        self.sync()
        return result

    def sync(self) -> None:
        """Show the state's values in every control (without calling back into the controller)."""
        s = self._controller.state
        values = [
            (self.ring_angle, params.RING_ANGLE_DEG, math.degrees(s.ring.angle_rad)),
            (self.ring_radius, params.RING_INNER_RADIUS_CM, s.ring.inner_radius_m * 100.0),
            (self.ring_x, params.RING_X_CM, s.ring.centre_m[0] * 100.0),
            (self.ring_z, params.RING_Z_CM, s.ring.centre_m[2] * 100.0),
            (self.stiffness, params.BEND_STIFFNESS_LOG10, math.log10(s.material.bend_stiffness_nm2)),
            (self.density, params.LINEAR_DENSITY_G_PER_M, s.material.linear_density_kg_per_m * 1000.0),
            (self.height, params.GRIPPER_HEIGHT_CM, s.gripper_target[2] * 100.0),
            (self.pitch, params.GRIPPER_PITCH_DEG, hand_pitch_deg(s.gripper_target[3])),
        ]
        self._local.syncing = True
        try:
            for handle, rng, value in values:
                if abs(handle.value - value) > 0.01 * rng.step:  # a preset's log10 EI is off the step grid
                    handle.value = round(value, 3)
            if self.preset.value != s.preset:
                self.preset.value = s.preset
        finally:
            self._local.syncing = False

    def show_notice(self, text: str) -> None:
        """Keep the notice in the Status folder and pop it up in every open browser."""
        self.notice.content = f"**Notice:** {text}"
        for client in self._server.get_clients().values():
            client.add_notification("Workbench", text, auto_close_seconds=NOTICE_SECONDS, color="yellow")

    def show_stats(self, rate_hz: float, physics_ms: float, resets: int) -> None:
        self.stats.content = (
            f"simulation {rate_hz:.0f} frames/s (real time is 60), physics {physics_ms:.2f} ms/frame, resets {resets}"
        )
