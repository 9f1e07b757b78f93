"""The viewer: one viser server, the rope controller, its scene and panels, and the real-time loop."""

from __future__ import annotations

import gc
import pathlib
import time
from collections.abc import Callable

import numpy as np
import viser

from sim.primitive import PrimitiveConfig, layout_config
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
from workbench.app.runs import DEFAULT_RUNS_DIR, MAX_FRAMES, Replay, RunRecorder, save_run, stem_for
from workbench.app.runs_panel import RunsPanel
from workbench.app.scene import ImageRope, RopeScene, SuggestionMarkers
from workbench.app.scene_file import scene_json
from workbench.app.state import ViewerConfig, ViewerState
from workbench.app.sweep_panel import SweepPanel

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
    ``models.insertion_policy.DEFAULT_POLICY_PATH``, or the paper layout's, ``layout``); a missing or corrupt file disables that folder
    with the reason and nothing else. The Camera folder perceives camera frames (default: the
    shipped ``static/perception``) off the render loop and can feed the image's f to the policy.

    Every Preview and robot run is recorded (``runs``) and saved under ``runs_dir`` (default
    ``runs/workbench``) when it ends; the Runs folder replays them. While the arm is idle it is drawn
    holding the rope at the clamp (``arm.ArmHolder``), the floating clamp hidden.
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 8080,
        config: ViewerConfig = ViewerConfig(),
        verbose: bool = False,
        robot: BridgeOptions | None = None,
        start_bridge: bool = True,
        policy_path=None,
        flex_model_path=None,
        runs_dir=None,
        upload_dir=None,
        layout: str = "arm",
    ):
        layout_config(layout)  # an unknown layout is refused before anything starts
        self.layout = layout
        self.controller = RopeController(config)
        self.runs_dir = pathlib.Path(runs_dir) if runs_dir is not None else DEFAULT_RUNS_DIR
        self._upload_dir = upload_dir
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
            from workbench.app.arm import ArmHolder, ArmScene
            from workbench.app.robot_panel import RobotPanel

            self.robot = RobotLink(robot)
            self.arm = ArmScene(self.server, self.robot.T_base_sim, ready_q=READY_Q)
            self.holder = ArmHolder(self.robot.T_base_sim)
            self.robot_panel = RobotPanel(
                self.server,
                self.robot,
                self.controller,
                suggestion=lambda: self.policy_panel.planned_suggestion(),
                layout=self.layout,
            )
        self.panels = ControlPanels(
            self.server,
            self.controller,
            policy_name=lambda: pathlib.Path(self.policy.path).name if self.policy.available else None,
        )
        self.flexibility = FlexibilityMonitor(self._flex_model_path)
        self.flex_panel = FlexibilityPanel(self.server, self.flexibility)
        self.markers = SuggestionMarkers(self.server.scene)
        self.policy = PolicyAdvisor(self._policy_path, layout=self.layout)
        self.policy_panel = PolicyPanel(self.server, self.policy, self.controller, self.flexibility, self.markers)
        anchor = np.asarray(self.controller.config.gripper_pose[:3]) + IMAGE_ANCHOR_OFFSET_M
        self.camera = CameraMonitor(anchor)
        self.camera_panel = CameraPanel(
            self.server, self.camera, ImageRope(self.server.scene), self.policy_panel, upload_dir=self._upload_dir
        )
        self.sweep_panel = SweepPanel(self.server, self.policy, self.controller, self.policy_panel)
        self.trial = None
        self.trial_panel = None
        if self.robot is not None:
            from workbench.app.trial import PageTrial
            from workbench.app.trial_panel import TrialPanel

            self.trial = PageTrial(self.robot, self.policy)
            self.trial_panel = TrialPanel(self.server, self.trial, self.controller, self.robot_panel)
        self.runs_panel = RunsPanel(self.server, self.runs_dir, self.replay)
        self._recorder: RunRecorder | None = None
        self._replay: Replay | None = None
        self.saved_runs: list[str] = []
        """Stems of the runs this viewer saved, oldest first."""
        self.holding = False
        """True while the arm is drawn holding the rope at the clamp (idle, IK solved)."""
        self._requested_material = None
        self._frame_listeners: list[Callable[[Snapshot, float], None]] = []
        self._verdict_due: float | None = None
        if self.robot is not None:
            self.robot.on_notice(self.panels.show_notice)
            self.robot.on_motion_start(
                lambda: self.controller.lock_scene(
                    "a robot motion is running: the scene stays as it was planned until it ends (or STOP)"
                )
            )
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
        replay = self._replay
        if replay is not None and robot is not None and robot.motion_active:
            self._end_replay("replay stopped: a robot motion started")
            replay = None
        if replay is not None:
            self._draw_replay(replay)
        else:
            self._record_transitions()
            snapshot = self.controller.step()
            with self.server.atomic():
                self.scene.suggested_index = self.markers.grasp_index
                self.scene.update(snapshot)
                self.markers.update(snapshot)
                if robot is not None:
                    self._draw_robot(snapshot)
            now = time.perf_counter()
            if self._recorder is not None:
                self._recorder.add(now, snapshot, self.arm.configuration if self.arm is not None else None)
            for listener in self._frame_listeners:
                listener(snapshot, now)
        now = time.perf_counter()
        if self._verdict_due is not None and now >= self._verdict_due:
            self._verdict_due = None
            self._judge()
        if robot is not None and now - self._last_robot_panel >= ROBOT_PANEL_PERIOD_S:
            self._last_robot_panel = now
            self.robot_panel.refresh()
            self.trial_panel.refresh()
        if now - self._last_stats >= STATS_PERIOD_S:
            self._last_stats = now
            self.panels.show_stats(
                self.loop.measured_rate_hz, 1e3 * self.controller.step_seconds, self.controller.state.resets
            )
            self.flex_panel.refresh()
            self.policy_panel.refresh()

    # ---- runs: record, save, replay ------------------------------------------------------------
    def _record_transitions(self) -> None:
        """Start recording when a Preview or a robot motion begins; a Preview's recording ends
        with it (a robot run's when it is judged, ``_judge``)."""
        rec = self._recorder
        previewing = self.controller.state.previewing
        moving = self.robot is not None and self.robot.motion_active
        if rec is None and (previewing or moving):
            self._recorder = RunRecorder(
                "robot" if moving else "preview", self._run_meta(moving), self.server.get_scene_serializer()
            )
        elif rec is not None and rec.kind == "preview" and not previewing:
            self._finish_run(verdict=self.policy_panel.preview_outcome or "preview ended")
        elif rec is not None and rec.frames >= MAX_FRAMES:
            self._finish_run(verdict=f"recording cut after {MAX_FRAMES} frames")

    def _run_meta(self, robot_run: bool) -> dict:
        import json

        meta = {
            "scene": json.loads(scene_json(self.panels.current_scene())),
            "rope_radius_m": self.controller.state.material.radius_m,
        }
        s = self.policy_panel.suggestion
        suggestion = (
            None
            if s is None
            else {
                "source": "policy suggestion",
                "action": s.action.round(5).tolist(),
                "grasp_index": s.grasp_index,
                "start_pose": s.start_pose.round(5).tolist(),
                "end_pose": s.end_pose.round(5).tolist(),
                "flexibility_per_m": s.flexibility_per_m,
            }
        )
        if robot_run and self.robot.trial_active:
            meta["primitive"] = {"source": "trial (workbench.trial: perception, policy, plan, execution, rope)"}
        elif robot_run:
            link = self.robot
            meta["primitive"] = {
                "source": link.plan_source,
                "plan_id": link.plan.plan_id if link.plan else None,
                "message": link.plan_primitive,
                **({"suggestion": suggestion} if suggestion else {}),
            }
        else:
            meta["primitive"] = suggestion or {"source": "none"}
        r = self.policy_panel.preflight_result
        if r is not None and (
            not robot_run or (not self.robot.trial_active and self.robot.plan_source == "policy suggestion")
        ):
            meta["preflight"] = {
                "success_rate": r.success_rate,
                "mean_distance_cm": r.mean_distance_cm,
                "scenes": r.scenes,
                "diverged": r.diverged,
                "nominal_success": r.nominal_success,
                "per_scene": r.per_scene,
            }
        return meta

    def _finish_run(self, **meta) -> None:
        """End the recording and save it on a worker thread (serializing meshes takes a moment)."""
        import threading

        rec, self._recorder = self._recorder, None
        if rec is None:
            return
        if rec.frames < 2:
            rec.cancel()
            return
        run, recording = rec.finish(**meta)
        stem = stem_for(rec.kind)

        def save() -> None:
            try:
                save_run(run, recording, self.runs_dir, stem)
            except OSError as err:
                self.controller.notify(f"the run could not be saved in {self.runs_dir}: {err}")
                return
            self.saved_runs.append(stem)
            self.runs_panel.refresh(select=stem)

        threading.Thread(target=save, name="workbench-save-run", daemon=True).start()

    def replay(self, run) -> bool:
        """Play ``run`` (a ``runs.Run``) in the scene instead of the live simulation, which waits;
        False, with a notice, while a Preview, a robot motion or another replay runs."""
        if self._replay is not None or self._recorder is not None or self.controller.state.previewing:
            self.controller.notify("replay refused: wait for the Preview, the run or the replay to end")
            return False
        if self.robot is not None and self.robot.motion_active:
            self.controller.notify("replay refused: a robot motion is running")
            return False
        if run.rope_m.shape[1] != self.controller.config.num_particles:
            self.controller.notify(
                f"replay refused: {run.name} has {run.rope_m.shape[1]} particles, this page "
                f"{self.controller.config.num_particles}"
            )
            return False
        self._replay = Replay(run, time.perf_counter())
        self.controller.notify(f"replaying {run.name}: {run.meta.get('verdict')}")
        return True

    @property
    def replaying(self) -> bool:
        return self._replay is not None

    def _draw_replay(self, replay: Replay) -> None:
        i = replay.frame_at(time.perf_counter())
        if i is None:
            self._end_replay(f"replay of {replay.run.name} ended")
            return
        run = replay.run
        ring = run.ring_at(i)
        # negative versions: the scene redraws the ring whenever the recorded one changes, and the
        # live ring (versions >= 0) again afterwards
        version = -1 - int(np.count_nonzero(np.any(np.diff(run.ring[: i + 1], axis=0) != 0, axis=1)))
        snapshot = Snapshot(
            run.rope_m[i],
            run.gripper[i],
            ring,
            version,
            float(run.meta.get("rope_radius_m", self.controller.state.material.radius_m)),
            int(run.grasp_index[i]),
            i,
        )
        with self.server.atomic():
            self.scene.update(snapshot)
            self.scene.set_clamp_visible(len(run.arm_q) == 0 or run.meta.get("kind") == "preview")
            if self.arm is not None and len(run.arm_q):
                self.arm.set_joints(run.arm_q[i], 0.08)

    def _end_replay(self, text: str) -> None:
        self._replay = None
        self.controller.notify(text)

    def _motion_ended(self) -> None:
        """The arm's motion ended (any way): unlock the scene, and judge the insertion once the
        rope has hung as long as the primitive's hold (``VERDICT_DELAY_S``). A trial judged its own
        rope (``workbench.app.trial``): its outcome is the verdict."""
        self.controller.unlock_scene()
        self.panels.sync()  # the gripper sliders show where the arm left it
        if self.robot.trial_active:
            self.robot.verdict = self.robot.result
            self.controller.judge_run()  # ends the page's judging of this motion
            if self._recorder is not None and self._recorder.kind == "robot":
                self._finish_run(verdict=self.robot.result, motion=self.robot.result)
            return
        self._verdict_due = time.perf_counter() + VERDICT_DELAY_S

    def _judge(self) -> None:
        metrics = self.controller.judge_run()
        if metrics is not None and self.robot.backend != "sim":
            # the page's rope follows only the sim backend's arm (RobotLink.follow_pose): after a real
            # arm's motion it is where it was, and its verdict would say nothing about this run
            self.robot.verdict = "not judged: the page's simulated rope does not follow a real arm; judge the real rope"
            self.controller.notify(f"robot run: {self.robot.verdict}")
            if self._recorder is not None and self._recorder.kind == "robot":
                self._finish_run(verdict=self.robot.verdict, motion=self.robot.result)
            return
        if metrics is None:
            if self._recorder is not None and self._recorder.kind == "robot":
                self._finish_run(verdict="not judged", motion=self.robot.result)
            return
        inserted = "inserted" if metrics["success"] else "not inserted"
        self.robot.verdict = (
            f"{inserted}, average distance {metrics['avg_distance_cm']:.1f} cm (Table II's test on the simulated rope)"
        )
        self.controller.notify(f"robot run: {self.robot.verdict}")
        if self._recorder is not None and self._recorder.kind == "robot":
            self._finish_run(
                verdict=self.robot.verdict,
                motion=self.robot.result,
                metrics={
                    k: (bool(v) if isinstance(v, (bool, np.bool_)) else float(v))
                    for k, v in metrics.items()
                    if isinstance(v, (bool, int, float, np.generic))
                },
            )

    def _draw_robot(self, snapshot: Snapshot) -> None:
        """The arm at the bridge's joints while it moves (or a Preview plays the clamp's primitive);
        idle with the simulated arm, holding the rope at the clamp (``ArmHolder``), where the clamp
        pose has a solution, and the bridge's simulated arm placed there too (``place_arm``), so the
        arm drawn is the arm the bridge plans from and the first Run does not jump. A real arm
        (franka backend) is always drawn at its reported joints."""
        state = self.robot.state
        c = self.controller.state
        moving = (
            self.robot.motion_active or c.following or c.previewing or (state is not None and state.mode == "moving")
        )
        q = None
        if not moving and self.robot.backend in ("sim", None) and self.layout == "arm":
            # a real arm is drawn where it is; the paper layout's rope hangs from its picker
            if state is not None and state.mode == "idle" and _holds(state.tcp_sim, snapshot.gripper_pose):
                q = self.holder.adopt(snapshot.gripper_pose, state.q)  # the bridge's arm already holds it
            else:
                q = self.holder.joints_for(snapshot.gripper_pose, state.q if state is not None else READY_Q)
                if q is not None and state is not None and state.mode == "idle":
                    self.robot.place_arm(q, 2.0 * snapshot.rope_radius_m)
        self.holding = q is not None
        if q is not None:
            self.arm.set_joints(q, 2.0 * snapshot.rope_radius_m)
        elif state is not None:
            self.arm.set_joints(state.q, state.gripper_width_m)
        self.scene.set_clamp_visible(not self.holding)
        plan = self.robot.plan
        self.arm.show_plan(self.server, None if plan is None else plan.tcp_sim, self.robot.plan_version)

    def start(self) -> WorkbenchViewer:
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

    def __enter__(self) -> WorkbenchViewer:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


HOLD_TOLERANCE_M = 1e-3
HOLD_TOLERANCE_RAD = 2e-3


def _holds(tcp_sim, clamp_pose) -> bool:
    """Whether the bridge's TCP (simulator frame) is at the clamp pose: its arm holds the rope."""
    from workbench.app.robot import task_pose

    tcp = task_pose(tcp_sim)
    return (
        float(np.max(np.abs(tcp[:3] - np.asarray(clamp_pose[:3])))) < HOLD_TOLERANCE_M
        and abs(float(tcp[3] - clamp_pose[3])) < HOLD_TOLERANCE_RAD
    )
