"""The ``sim`` backend: a kinematic arm that plays timed trajectories in real time.

There is no dynamics here: the arm is exactly where its trajectory says at the current wall
clock time, which is what the workbench needs to drive the simulated rope's clamp from the
arm's forward kinematics. A stop brakes every joint to rest under Franka's full acceleration
and jerk limits (not the plan's scaled ones), integrated at 1 kHz in real time, so a stop from
the plans' default speed takes well under 100 ms. The gripper opens and closes at its speed;
a grasp always succeeds (there is no object to feel).

Each state carries the time it belongs to on the arm's timeline (``ArmState.t_s``), and a motion's
consecutive segments follow one another on that timeline: a segment that the thread reaches a few
ms late starts where its predecessor ended, not when the thread woke (``CHAIN_S``). So what the
arm did is the plan, sample for sample, however loaded the machine; before this, a trial's rope
replayed pauses and publish lags that came from the load.

``set_joints`` places the idle arm at a configuration at once (the server checks it first): a
simulated arm can start where the workbench draws it holding the rope, which a real one cannot.

Must not import the server or zmq.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import numpy as np

from ..kinematics import READY_Q, JointLimits
from ..planner import GripperAction
from ..timing import TimedSegment
from .base import ArmState, Backend, MotionStopped

TICK_S = 0.001
"""Integration and playback period [s]."""

GRIPPER_MAX_WIDTH_M = 0.08

CHAIN_S = 0.05
"""A segment reached at most this late after its predecessor's end [s] continues the arm's timeline
(catching up, as the playback does within a segment); later than that, the arm has rested meanwhile
and the segment starts from now."""


class SimBackend(Backend):
    name = "sim"

    def __init__(
        self,
        limits: JointLimits,
        robot_model: str = "panda",
        q_initial: np.ndarray = READY_Q,
        gripper_width_m: float = GRIPPER_MAX_WIDTH_M,
    ):
        super().__init__(robot_model)
        self.limits = limits
        self._state_lock = threading.Lock()
        self._q = np.array(q_initial, dtype=float)
        self._dq = np.zeros(7)
        self._ddq = np.zeros(7)
        self._width = float(gripper_width_m)
        self._t_s: float | None = None
        self._chain: tuple[int, float] | None = None
        """(motion id, monotonic time at which its last segment ended on the arm's timeline)."""
        self._epoch_offset_s = time.time() - time.monotonic()
        """``time.time() - time.monotonic()``, read once per motion: two clock reads per sample
        would stamp a sample preempted between them milliseconds early."""

    def arm_state(self) -> ArmState:
        with self._state_lock:
            # a motion's sample: its time on the arm's timeline; otherwise the arm rests where it
            # is, now (after a motion too: the last sample's time would read as a stale state)
            moving = self.busy and self._t_s is not None
            t_s = self._t_s if moving else time.time()
            return ArmState(self._q.copy(), self._dq.copy(), self._width, self.fault, t_s)

    def set_joints(self, q: np.ndarray, gripper_width_m: float | None = None) -> None:
        """Place the idle arm at ``q`` (shape (7,) [rad]), at rest, and the gripper at
        ``gripper_width_m`` if given. The server checks limits, collisions and the arm's mode."""
        if self.busy:
            raise RuntimeError("cannot set the joints while a motion runs")
        with self._state_lock:
            self._q = np.array(q, dtype=float)
            self._dq, self._ddq = np.zeros(7), np.zeros(7)
            self._t_s = None
            if gripper_width_m is not None:
                self._width = float(np.clip(gripper_width_m, 0.0, GRIPPER_MAX_WIDTH_M))

    def _set(self, q: np.ndarray, dq: np.ndarray, ddq: np.ndarray, t_monotonic: float | None) -> None:
        """The arm's state, and the monotonic time it belongs to (None: at rest, valid from now on)."""
        with self._state_lock:
            self._q, self._dq, self._ddq = q, dq, ddq
            self._t_s = None if t_monotonic is None else t_monotonic + self._epoch_offset_s

    def _segment_start(self) -> float:
        """Where the next segment starts on the arm's timeline (monotonic [s])."""
        now = time.monotonic()
        motion = self._status.id
        if self._chain is not None and self._chain[0] == motion and now - self._chain[1] <= CHAIN_S:
            return self._chain[1]
        self._epoch_offset_s = time.time() - time.monotonic()  # the arm's timeline starts again
        return now

    def _halt(self) -> None:
        # The motion thread polls the stop flag every tick and brakes itself.
        pass

    def _run_segment(self, segment: TimedSegment, report: Callable[[float], None]) -> None:
        n = len(segment.q)
        t0 = self._segment_start()
        while True:
            if self._stop_requested.is_set():
                self._chain = None
                self._brake()
                raise MotionStopped()
            k = int((time.monotonic() - t0) / segment.dt)
            if k >= n - 1:
                end = t0 + (n - 1) * segment.dt
                self._set(segment.q[-1].copy(), np.zeros(7), np.zeros(7), end)
                self._chain = (self._status.id, end)
                report(1.0)
                return
            ddq = (segment.dq[k] - segment.dq[max(k - 1, 0)]) / segment.dt
            self._set(segment.q[k].copy(), segment.dq[k].copy(), ddq, t0 + k * segment.dt)
            report(k / (n - 1))
            time.sleep(TICK_S)

    def _brake(self) -> None:
        """Jerk-limited stop of every joint from the current velocity and acceleration.

        Each joint's deceleration follows a_des = -sign(v) min(a_max, sqrt(2 j_max |v|)),
        approached at most at j_max, so the acceleration is back to zero as the velocity is.
        """
        with self._state_lock:
            q, v, a = self._q.copy(), self._dq.copy(), self._ddq.copy()
        A, J = self.limits.a_max, self.limits.j_max
        t_sim = time.monotonic()
        while np.any(np.abs(v) > 1e-4) or np.any(np.abs(a) > 1e-2):
            a_des = -np.sign(v) * np.minimum(A, np.sqrt(2.0 * J * np.abs(v)))
            a = a + np.clip(a_des - a, -J * TICK_S, J * TICK_S)
            v_new = v + a * TICK_S
            crossed = np.sign(v_new) != np.sign(v)
            v_new[crossed] = 0.0
            a[crossed] = 0.0
            q = q + 0.5 * (v + v_new) * TICK_S
            v = v_new
            t_sim += TICK_S
            time.sleep(max(0.0, t_sim - time.monotonic()))  # the state of t_sim, at t_sim
            self._set(q.copy(), v.copy(), a.copy(), t_sim)
        self._set(q.copy(), np.zeros(7), np.zeros(7), None)

    def _run_gripper(self, action: GripperAction) -> None:
        self._chain = None  # the arm rests while the fingers move
        with self._state_lock:
            self._t_s = None
        target = GRIPPER_MAX_WIDTH_M if action.action == "open" else action.width_m
        target = float(np.clip(target, 0.0, GRIPPER_MAX_WIDTH_M))
        last = time.monotonic()
        while True:
            if self._stop_requested.is_set():
                raise MotionStopped()
            now = time.monotonic()
            with self._state_lock:
                step = action.speed_mps * (now - last)
                reached = abs(target - self._width) <= step
                self._width = target if reached else self._width + step * np.sign(target - self._width)
            last = now
            if reached:
                return
            time.sleep(TICK_S)
