"""The ``sim`` backend: a kinematic arm that plays timed trajectories in real time.

There is no dynamics here: the arm is exactly where its trajectory says at the current wall
clock time, which is what the workbench needs to drive the simulated rope's clamp from the
arm's forward kinematics. A stop brakes every joint to rest under Franka's full acceleration
and jerk limits (not the plan's scaled ones), integrated at 1 kHz in real time, so a stop from
the plans' default speed takes well under 100 ms. The gripper opens and closes at its speed;
a grasp always succeeds (there is no object to feel).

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

    def arm_state(self) -> ArmState:
        with self._state_lock:
            return ArmState(self._q.copy(), self._dq.copy(), self._width, self.fault)

    def set_joints(self, q: np.ndarray, gripper_width_m: float | None = None) -> None:
        """Place the idle arm at ``q`` (shape (7,) [rad]), at rest, and the gripper at
        ``gripper_width_m`` if given. The server checks limits, collisions and the arm's mode."""
        if self.busy:
            raise RuntimeError("cannot set the joints while a motion runs")
        with self._state_lock:
            self._q = np.array(q, dtype=float)
            self._dq, self._ddq = np.zeros(7), np.zeros(7)
            if gripper_width_m is not None:
                self._width = float(np.clip(gripper_width_m, 0.0, GRIPPER_MAX_WIDTH_M))

    def _set(self, q: np.ndarray, dq: np.ndarray, ddq: np.ndarray) -> None:
        with self._state_lock:
            self._q, self._dq, self._ddq = q, dq, ddq

    def _halt(self) -> None:
        # The motion thread polls the stop flag every tick and brakes itself.
        pass

    def _run_segment(self, segment: TimedSegment, report: Callable[[float], None]) -> None:
        n = len(segment.q)
        t0 = time.monotonic()
        while True:
            if self._stop_requested.is_set():
                self._brake()
                raise MotionStopped()
            k = int((time.monotonic() - t0) / segment.dt)
            if k >= n - 1:
                self._set(segment.q[-1].copy(), np.zeros(7), np.zeros(7))
                report(1.0)
                return
            ddq = (segment.dq[k] - segment.dq[max(k - 1, 0)]) / segment.dt
            self._set(segment.q[k].copy(), segment.dq[k].copy(), ddq)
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
            self._set(q.copy(), v.copy(), a.copy())
            t_sim += TICK_S
            time.sleep(max(0.0, t_sim - time.monotonic()))
        self._set(q.copy(), np.zeros(7), np.zeros(7))

    def _run_gripper(self, action: GripperAction) -> None:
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
