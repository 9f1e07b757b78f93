"""The viewer: one viser server, the rope controller, its scene and panels, and the real-time loop."""

from __future__ import annotations

import gc
import pathlib
import time
from typing import Callable

import numpy as np
import viser

from sim.primitive import PrimitiveConfig
from workbench.app.camera import IMAGE_ANCHOR_OFFSET_M, CameraMonitor
from workbench.app.camera_panel import CameraPanel
from workbench.app.controller import RopeController, Snapshot
from workbench.app.flexibility import FlexibilityMonitor
from workbench.app.flexibility_panel import FlexibilityPanel
from workbench.app.loop import RealTimeLoop
from workbench.app.page_script import add_page_script
from workbench.app.panels import ControlPanels
from workbench.app.policy import PolicyAdvisor
from workbench.app.policy_panel import PolicyPanel
from workbench.app.robot import BridgeOptions, RobotLink
from workbench.app.scene import ImageRope, RopeScene, SuggestionMarkers
from workbench.app.state import ViewerConfig, ViewerState

FRAME_RATE_HZ = 60.0
STATS_PERIOD_S = 0.5
ROBOT_PANEL_PERIOD_S = 0.1
VERDICT_DELAY_S = PrimitiveConfig().phase_durations_s[-1]
"""The insertion is judged this long after the arm's motion ends: the primitive's hold phase, as
Table II judges."""
READY_Q = (0.0, -0.7853981633974483, 0.0, -2.356194490192345, 0.0, 1.5707963267948966, 0.7853981633974483)
"""The bridge's ready pose, drawn until the bridge reports the arm's joints."""
CAMERA_POSITION_M = (0.26, -0.46, 0.32)
CAMERA_LOOK_AT_M = (0.12, 0.0, 0.25)
"""Looking at the insertion plane (x-z) from -y, slightly above; the look-at point sits right of the
scene so the GUI panel (top right) does not cover the rope."""
ROBOT_CAMERA_POSITION_M = (0.05, -0.95, 0.5)
ROBOT_CAMERA_LOOK_AT_M = (-0.1, 0.0, 0.3)
"""With the arm: further back and left, so the arm on its pedestal, the rope and the ring all show."""


class WorkbenchViewer:
    """Serve the live rope on ``http://host:port``; ``start()`` begins stepping, ``stop()`` ends everything.

    Binds loopback by default; viser's share-URL feature is never used and its button is hidden.

    With ``robot`` (bridge options) the viewer also owns a bridge process (``RobotLink``), draws the
    arm from its URDF, and adds the STOP button and the Robot folder; ``start_bridge=False`` (the
    CLI's ``--no-bridge``) leaves it disconnected until "Restart bridge" is pressed. With the sim
    backend the gripper, and so the rope's clamp, follows the arm's TCP while a motion runs.

    The Flexibility and Policy folders load their models (``flex_model_path``: the GNN checkpoint,
    default the shipped one; ``policy_path``: the SAC checkpoint, default
    ``models.insertion_policy.DEFAULT_POLICY_PATH``); a missing or corrupt file disables that folder
    with the reason and nothing else. The Camera folder perceives camera frames (default: the
    shipped ``static/perception``) off the render loop and can feed the image's f to the policy.
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 8080, config: ViewerConfig = ViewerConfig(),
                 verbose: bool = False, robot: BridgeOptions | None = None, start_bridge: bool = True,
                 policy_path=None, flex_model_path=None):
        self.controller = RopeController(config)
        self._policy_path, self._flex_model_path = policy_path, flex_model_path
        self.server = viser.ViserServer(host=host, port=port, verbose=verbose)
        self.server.gui.configure_theme(show_share_button=False, control_width="medium")
        add_page_script(self.server.gui)
        self.server.initial_camera.position = CAMERA_POSITION_M if robot is None else ROBOT_CAMERA_POSITION_M
        self.server.initial_camera.look_at = CAMERA_LOOK_AT_M if robot is None else ROBOT_CAMERA_LOOK_AT_M
        try:
            self._build(robot, start_bridge)
        except BaseException:  # Ctrl-C while loading the arm: do not leave the server running
            self.server.stop()
            raise

    def _build(self, robot: BridgeOptions | None, start_bridge: bool) -> None:
        self.scene = RopeScene(self.server.scene, self.controller.snapshot(), with_robot=robot is not None)
        self.robot: RobotLink | None = None
        self.arm = None
        self.robot_panel = None
        self._start_bridge = start_bridge
        if robot is not None:
            from workbench.app.arm import ArmScene
            from workbench.app.robot_panel import RobotPanel

            self.robot = RobotLink(robot)
            self.arm = ArmScene(self.server, self.robot.T_base_sim, ready_q=READY_Q)
            self.robot_panel = RobotPanel(self.server, self.robot, self.controller,
                                          suggestion=lambda: self.policy_panel.planned_suggestion())
        self.panels = ControlPanels(self.server, self.controller, policy_name=lambda: (
            pathlib.Path(self.policy.path).name if self.policy.available else None))
        self.flexibility = FlexibilityMonitor(self._flex_model_path)
        self.flex_panel = FlexibilityPanel(self.server, self.flexibility)
        self.markers = SuggestionMarkers(self.server.scene)
        self.policy = PolicyAdvisor(self._policy_path)
        self.policy_panel = PolicyPanel(self.server, self.policy, self.controller, self.flexibility, self.markers)
        anchor = np.asarray(self.controller.config.gripper_pose[:3]) + IMAGE_ANCHOR_OFFSET_M
        self.camera = CameraMonitor(anchor)
        self.camera_panel = CameraPanel(self.server, self.camera, ImageRope(self.server.scene), self.policy_panel)
        self._requested_material = None
        self._frame_listeners: list[Callable[[Snapshot, float], None]] = []
        self._verdict_due: float | None = None
        if self.robot is not None:
            self.robot.on_notice(self.panels.show_notice)
            self.robot.on_motion_start(lambda: self.controller.lock_scene(
                "a robot motion is running: the scene stays as it was planned until it ends (or STOP)"))
            self.robot.on_motion_end(self._motion_ended)
        self.loop = RealTimeLoop(self._frame, FRAME_RATE_HZ)
        self._last_stats = 0.0
        self._last_robot_panel = 0.0

    @property
    def state(self) -> ViewerState:
        return self.controller.state

    @property
    def port(self) -> int:
        return self.server.get_port()

    @property
    def url(self) -> str:
        return f"http://{self.server.get_host()}:{self.port}"

    def on_frame(self, listener: Callable[[Snapshot, float], None]) -> None:
        """Call ``listener(snapshot, t)`` after each frame's scene update was handed to viser
        (``t`` from ``time.perf_counter()``); the benchmark measures with it."""
        self._frame_listeners.append(listener)

    def _frame(self) -> None:
        robot = self.robot
        if robot is not None:
            self.controller.follow_gripper(robot.follow_pose)
        material = self.controller.state.material
        if material is not self._requested_material:  # a slider, a preset or the API changed it
            self._requested_material = material
            self.flexibility.request(material)
        snapshot = self.controller.step()
        with self.server.atomic():
            self.scene.suggested_index = self.markers.grasp_index
            self.scene.update(snapshot)
            self.markers.update(snapshot)
            if robot is not None:
                self._draw_robot()
        now = time.perf_counter()
        for listener in self._frame_listeners:
            listener(snapshot, now)
        if self._verdict_due is not None and now >= self._verdict_due:
            self._verdict_due = None
            self._judge()
        if robot is not None and now - self._last_robot_panel >= ROBOT_PANEL_PERIOD_S:
            self._last_robot_panel = now
            self.robot_panel.refresh()
        if now - self._last_stats >= STATS_PERIOD_S:
            self._last_stats = now
            self.panels.show_stats(self.loop.measured_rate_hz, 1e3 * self.controller.step_seconds,
                                   self.controller.state.resets)
            self.flex_panel.refresh()
            self.policy_panel.refresh()

    def _motion_ended(self) -> None:
        """The arm's motion ended (any way): unlock the scene, and judge the insertion once the
        rope has hung as long as the primitive's hold (``VERDICT_DELAY_S``)."""
        self.controller.unlock_scene()
        self.panels.sync()  # the gripper sliders show where the arm left it
        self._verdict_due = time.perf_counter() + VERDICT_DELAY_S

    def _judge(self) -> None:
        metrics = self.controller.judge_run()
        if metrics is None:
            return
        inserted = "inserted" if metrics["success"] else "not inserted"
        self.robot.verdict = (f"{inserted}, average distance {metrics['avg_distance_cm']:.1f} cm "
                              "(Table II's test on the simulated rope)")
        self.controller.notify(f"robot run: {self.robot.verdict}")

    def _draw_robot(self) -> None:
        state = self.robot.state
        if state is not None:
            self.arm.set_joints(state.q, state.gripper_width_m)
        plan = self.robot.plan
        self.arm.show_plan(self.server, None if plan is None else plan.tcp_sim, self.robot.plan_version)

    def start(self) -> "WorkbenchViewer":
        """Start the bridge (if asked; it takes a second or two) and the real-time loop."""
        if self.robot is not None and self._start_bridge:
            self.robot.start()
        # Move everything built so far (warp, viser, the arm's meshes: ~10^5 objects) out of the
        # collector's reach: a full collection of them paused every thread for ~0.1 s, longer than
        # the bridge's heartbeat timeout, so motions were stopped as "heartbeat_lost".
        gc.collect()
        gc.freeze()
        self.flexibility.start()
        self.camera.start()
        self.loop.start()
        return self

    def stop(self) -> None:
        self.loop.stop()
        self.flexibility.stop()
        self.camera.stop()
        if self.robot is not None:
            self.robot.close()
        self.server.stop()

    def __enter__(self) -> "WorkbenchViewer":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
