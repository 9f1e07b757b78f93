"""One trial of ``workbench.trial`` from the page, GUI-free: the Trial action (issue 18).

``PageTrial`` runs a trial of the page's scene (its rope preset, its ring: ``sample_scene`` for the
rest, with the page's ring in place of a drawn one, so the arm goes to the ring on the page) on the
workbench's own bridge (``RobotLink``'s process), on a thread of its own (``worker.Job``), stage by
stage, as ``workbench.trial.run.run_trial`` composes them: ``perceive_scene`` (the rendered
estimation frame and the perceived rope over it, f and the ring pose beside the truth), ``decide``
(the page's policy on what was perceived), the arm brought to its ready pose, ``plan_and_execute``
(the bridge plans and runs the primitive while the page's rope follows the arm's TCP, as in a Run),
``clamp_trajectory`` and ``rope_outcome`` (the trial's true rope driven by the executed trajectory,
judged as Table II judges). Each stage's refusal (``TrialRefused``) ends the trial as a failure
named by its stage.

Composed here rather than by calling ``run_trial`` because the page shows each stage as it
finishes (``run_trial`` returns only at the end), keeps the page's own safety rules (the Arm tick
of the browser that presses Trial; STOP at any time, which ``home_arm``'s automatic recovery would
undo: the ready pose is reached here with a plain ``home``, refused while e-stopped), and keeps the
motion's heartbeat with a second client beside the waiting one, as Run does.

Imports the trial package, the bridge's client, the policy and perception (through the trial
package); no viser.
"""

from __future__ import annotations

import collections
import dataclasses
import math
import threading
import time
from collections.abc import Callable

import numpy as np

from workbench.app.robot import RobotLink, ring_obstacle
from workbench.app.worker import Job, failure_text
from workbench.bridge_messages import rope_diameter_m

MAX_LISTED = 6
"""Trials the page lists (the latest first)."""
PROGRESS = {"perception": 0.05, "policy": 0.2, "home": 0.25, "execution": 0.35, "rope": 0.9, "done": 1.0}
"""Where each stage starts on the page's progress bar (execution runs from 0.35 to 0.9 with the
bridge's motion progress)."""


@dataclasses.dataclass
class PageTrialView:
    """What the page shows of the running or last trial; replaced, never mutated by the page."""

    number: int
    dlo: str
    angle_deg: float
    stage: str = "perception"
    """The stage running now, or ``done``."""
    progress: float = 0.0
    frame_rgb: np.ndarray | None = None
    """The rendered estimation frame with the perceived rope (green) and ring axis (red) over it."""
    perceived: dict = dataclasses.field(default_factory=dict)
    true_f_per_m: float | None = None
    action: list | None = None
    success: bool | None = None
    failed_stage: str | None = None
    reason: str = ""
    avg_distance_cm: float | None = None
    seconds: float = 0.0

    @property
    def finished(self) -> bool:
        return self.stage == "done"

    def outcome(self) -> str:
        if not self.finished:
            return f"running: {self.stage}"
        if self.success:
            return f"inserted, average distance {self.avg_distance_cm:.1f} cm"
        return f"failed at {self.failed_stage}: {self.reason}"


class PageTrial:
    """The page's trials on ``link``'s bridge with ``advisor``'s policy (``start``; ``view``, ``trials``)."""

    def __init__(self, link: RobotLink, advisor, on_change: Callable[[], None] | None = None):
        self._link = link
        self._advisor = advisor
        self._on_change = on_change
        self._lock = threading.Lock()
        """Held by ``start``: two presses cannot both pass its checks and start the job."""
        self._job = Job("workbench-trial")
        self._env = None
        self._held: dict = {}
        self.view: PageTrialView | None = None
        self.trials: collections.deque[PageTrialView] = collections.deque(maxlen=MAX_LISTED)
        """Finished trials, the latest first."""
        self.count = 0

    @property
    def running(self) -> bool:
        """From ``start`` until the trial is listed and its outcome handed to the link."""
        return self._job.running

    def start(self, dlo: str, ring, client_id: int | None = None) -> bool:
        """Run one trial of ``dlo`` (a ``sim.materials.PRESETS`` name of the paper's DLOs) with the
        page's ``ring`` on a thread; False, with the link's notice saying why, if refused here."""
        from sim.materials import PRESETS

        link = self._link
        with self._lock:
            if self.running:
                link._notify("Trial refused: a trial is already running")
                return False
            if not self._advisor.available:
                link._notify(f"Trial refused: {self._advisor.error}")
                return False
            if dlo not in PRESETS:
                link._notify(
                    f"Trial refused: the rope is {dlo!r}; a trial needs one of the rope presets "
                    f"({', '.join(PRESETS)}): choose one in Rope"
                )
                return False
            if not link.begin_trial(client_id):
                return False
            self.count += 1
            view = self.view = PageTrialView(self.count, dlo, round(math.degrees(ring.angle_rad), 1))
            t0, stops = time.perf_counter(), link.stops
            self._job.start(
                lambda: self._stages(view, dlo, ring, stops),
                failed=lambda err: self._failed(view, err),
                ended=lambda: self._ended(view, t0),
            )  # not running (checked above, under the lock)
        self._changed()
        return True

    def _changed(self) -> None:
        if self._on_change is not None:
            self._on_change()

    def _stage(self, view: PageTrialView, stage: str, stops: int) -> None:
        """Enter ``stage``; a STOP pressed since the trial began ends it here (no motion starts)."""
        from workbench.trial.run import TrialRefused

        if self._link.stops != stops:
            raise TrialRefused("execution", "STOP was pressed: the trial ended before the arm moved on")
        view.stage, view.progress = stage, PROGRESS[stage]
        self._changed()

    @staticmethod
    def _failed(view: PageTrialView, err: Exception) -> None:
        """A stage's refusal ends the trial as a failure of that stage; anything else (a bug, a
        library error) as a failure of the stage it raised in, named in words: the page stays usable."""
        from workbench.trial.run import TrialRefused

        if isinstance(err, TrialRefused):
            view.success, view.failed_stage, view.reason = False, err.stage, err.reason
        else:
            view.success, view.failed_stage, view.reason = False, view.stage, failure_text(err)

    def _ended(self, view: PageTrialView, t0: float) -> None:
        """However it ended: listed, and its outcome handed to the link (the arm's motion is over)."""
        view.seconds = time.perf_counter() - t0
        view.stage, view.progress = "done", 1.0
        self.trials.appendleft(view)
        self._link.end_trial(f"trial {view.number}: {view.outcome()}")
        self._changed()

    def _stages(self, view: PageTrialView, dlo: str, ring, stops: int) -> None:
        import cv2

        from models.insertion_policy import true_flexibility
        from sim.env import DLOInsertionEnv, TaskConfig
        from workbench.perception.render import settle_ropes
        from workbench.trial.cell import observed_table_rope, sample_scene
        from workbench.trial.run import (
            TrialRefused,
            clamp_trajectory,
            decide,
            perceive_scene,
            plan_and_execute,
            rope_outcome,
        )

        self._stage(view, "perception", stops)
        scene = dataclasses.replace(sample_scene(dlo, view.angle_deg, view.number), ring=ring)
        view.true_f_per_m = float(true_flexibility([scene.material])[0])
        if dlo not in self._held:
            self._held[dlo] = settle_ropes([scene.material])[0]

        def keep(bgr):
            view.frame_rgb = _small_rgb(cv2, bgr)
            self._changed()

        perceived, frame = perceive_scene(scene, self._held[dlo], keep_frame=keep)
        view.frame_rgb = _small_rgb(cv2, frame)
        seen = perceived["ring"]
        view.perceived = {
            "flexibility_per_m": perceived["flexibility_per_m"],
            "ring_centre_m": list(seen.centre_m),
            "ring_angle_deg": math.degrees(seen.angle_rad),
            "true_ring_centre_m": list(scene.ring.centre_m),
            "true_ring_angle_deg": view.angle_deg,
        }
        self._stage(view, "policy", stops)
        if self._env is None:
            self._env = DLOInsertionEnv(1, TaskConfig(flexibility="none"))
        env = self._env
        env.set_scenes(scene.env_scene())
        table = observed_table_rope(env._start[0], scene.seed)
        config = self._advisor.primitive
        try:
            action, grasp, start, end = decide(self._advisor.model, perceived, table, config, env.timing.frame_dt_s)
        except ValueError as exc:
            raise TrialRefused("policy", str(exc)) from exc
        view.action = [round(float(a), 4) for a in action]
        self._stage(view, "home", stops)
        endpoint, state_endpoint = self._link.endpoints()
        if endpoint is None:
            raise TrialRefused("execution", "the robot bridge is disconnected; press Restart bridge")
        from workbench.bridge.client import BridgeClient, BridgeError

        with BridgeClient(endpoint) as client, BridgeClient(endpoint) as beat, beat.keepalive(period_s=0.02):
            try:
                final = client.wait_motion(client.home(), timeout_s=30.0)
            except (BridgeError, TimeoutError) as exc:
                raise TrialRefused("execution", f"could not bring the arm to its ready pose: {exc}") from exc
            if final.motion["state"] != "succeeded":
                raise TrialRefused(
                    "execution", f"homing {final.motion['state']}: {final.motion.get('error') or 'STOP'}"
                )
            self._stage(view, "execution", stops)
            recording, _ = plan_and_execute(
                endpoint,
                state_endpoint,
                table[grasp],
                start,
                end,
                config.lift_height_m,
                ring_obstacle(seen),
                rope_diameter_m=rope_diameter_m(scene.material),
            )
        self._stage(view, "rope", stops)
        clamp, _ = clamp_trajectory(recording, env._start[0][grasp], env.timing.frame_dt_s)
        metrics = rope_outcome(env, scene, grasp, clamp)
        view.success, view.avg_distance_cm = bool(metrics["success"]), float(metrics["avg_distance_cm"])
        if not view.success:
            view.failed_stage, view.reason = "insertion", "the rope did not come out of the ring's floor"

    def execution_progress(self) -> float:
        """The progress bar while the arm executes: the bridge's motion progress within the stage."""
        view = self.view
        if view is None or view.stage != "execution":
            return view.progress if view is not None else 0.0
        state = self._link.state
        p = float(state.motion["progress"]) if state is not None and state.mode == "moving" else 0.0
        return PROGRESS["execution"] + p * (PROGRESS["rope"] - PROGRESS["execution"])


def _small_rgb(cv2, bgr: np.ndarray, width_px: int = 480) -> np.ndarray:
    h, w = bgr.shape[:2]
    if w > width_px:
        bgr = cv2.resize(bgr, (width_px, round(h * width_px / w)), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(bgr[:, :, ::-1])
