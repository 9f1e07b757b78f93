"""The ``franka`` backend: a real Franka arm (or franky-sim) through franky.

Each timed segment is sent as one franky ``JointWaypointMotion`` whose waypoints are the plan's
samples every ``WAYPOINT_PERIOD_S`` with their planned velocities and ``minimum_time``, so
franky's own retiming (within Franka's limits) follows the plan's path and pace; the last
waypoint is at rest. The gripper is driven with franky's ``Gripper`` (move, grasp). A
ControlException (a reflex), a lost connection or a failed grasp latches a fault that
``recover`` clears with franky's automatic error recovery. A plan's grasp has failed also when
the fingers closed below the opening a held rope keeps them at (``holds_at_least_m``, from the
primitive's rope diameter): franky's own check accepts any opening there.

franky is imported lazily so that the rest of the bridge works without it.

Must not import the server or zmq.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

import numpy as np

from ..planner import GripperAction
from ..timing import TimedSegment
from .base import ArmState, Backend, BackendFault, MotionStopped

log = logging.getLogger(__name__)

WAYPOINT_PERIOD_S = 0.1
"""Spacing of the waypoints handed to franky [s]."""

PLANNER_RETRIES = 2
"""Re-sends of a segment after franky's motion planner (ruckig) failed in it: the first from the
arm's current state with the planned velocities, the last rest-to-rest through the remaining
waypoints (ruckig's most robust case). Ruckig's synchronisation occasionally fails on inputs
near a numerical edge (its error -111, seen once in CI on franky-sim); the arm has then
stopped on the planned path, so following the rest of that path is safe."""

SETTLE_TOLERANCE_RAD = 1e-3
SETTLE_TIMEOUT_S = 1.0
SETTLE_FAULT_RAD = 0.01
"""An arm still this far from a segment's end when the settle wait ends did not do the segment
(held off its path below the reflexes' thresholds): a fault. Between the two tolerances the
segment counts as done (franky-sim's PD arm rests 1.7-1.8e-3 rad short; the next plan's start
is checked against 0.02 rad, ``PlannerConfig.stale_tolerance_rad``)."""
STATE_PERIOD_S = 0.005

BRAKE_LATENCY_S = 0.005
"""Travel at the commanded speed added to each joint's braking distance: the time between
reading the commanded state and franky's control loop taking the braking motion over [s]."""

DEFAULT_TORQUE_THRESHOLDS_NM = (20.0, 20.0, 18.0, 18.0, 16.0, 14.0, 12.0)
DEFAULT_FORCE_THRESHOLDS_N = (20.0, 20.0, 20.0, 25.0, 25.0, 25.0)


def braking_distance(v: np.ndarray, a: np.ndarray, a_max: np.ndarray, j_max: np.ndarray) -> np.ndarray:
    """Per joint, the signed distance covered braking from velocity ``v`` and acceleration
    ``a`` to rest (zero velocity and acceleration) in the shortest time with |acceleration| <=
    ``a_max`` and |jerk| <= ``j_max``: jerk towards the peak deceleration, hold it, jerk back
    to zero as the velocity reaches zero (the peak is lower when the speed is small)."""
    v, a = np.asarray(v, dtype=float), np.asarray(a, dtype=float)
    sign = np.where(v < 0, -1.0, 1.0)
    v, a = v * sign, a * sign  # brake a forward motion
    # Reaching zero velocity and acceleration needs v + (a^2 - 2 a1^2) / (2 j) + a1 t2 = 0 at
    # peak deceleration a1 held for t2 >= 0; a1 is a_max unless v is too small for it.
    a1 = -np.minimum(a_max, np.sqrt(j_max * v + 0.5 * a * a))
    a1 = np.minimum(a1, np.minimum(a, 0.0))  # already braking harder: keep that deceleration
    t1 = (a - a1) / j_max
    t3 = -a1 / j_max
    v_at_peak = v + (a * a - 2.0 * a1 * a1) / (2.0 * j_max)
    t2 = np.where(a1 < 0, np.maximum(v_at_peak, 0.0) / np.maximum(-a1, 1e-12), 0.0)
    p = np.zeros_like(v)
    for jerk, t in ((-j_max, t1), (0.0, t2), (j_max, t3)):
        p = p + v * t + a * t * t / 2.0 + jerk * t**3 / 6.0
        v = v + a * t + jerk * t * t / 2.0
        a = a + jerk * t
    return sign * p


class _PlannerFailure(Exception):
    """franky's motion planner (ruckig) failed inside a running motion."""


def _import_franky():
    try:
        import franky
    except ImportError:
        raise RuntimeError("the franka backend needs franky: pip install franky-control") from None
    return franky


class FrankaBackend(Backend):
    name = "franka"

    def __init__(
        self,
        robot_ip: str,
        robot_model: str = "panda",
        realtime: bool = True,
        torque_thresholds_nm: tuple[float, ...] = DEFAULT_TORQUE_THRESHOLDS_NM,
        force_thresholds_n: tuple[float, ...] = DEFAULT_FORCE_THRESHOLDS_N,
        gripper: bool = True,
        verify_grasp: bool = True,
    ):
        super().__init__(robot_model)
        self.verify_grasp = verify_grasp
        """Check every grasp against its rope's diameter (``GripperAction.holds_at_least_m``) and
        refuse a grasp that has none. False only for franky-sim, whose hand has no rope to hold."""
        if not verify_grasp:
            log.warning("the grasp check is off: a grasp that closes on nothing counts as held (franky-sim only)")
        franky = self._franky = _import_franky()
        config = franky.RealtimeConfig.Enforce if realtime else franky.RealtimeConfig.Ignore
        self.robot = franky.Robot(robot_ip, realtime_config=config)
        self.robot.recover_from_errors()
        self.robot.set_collision_behavior(list(torque_thresholds_nm), list(force_thresholds_n))
        self.gripper = franky.Gripper(robot_ip) if gripper else None
        self._state_lock = threading.Lock()
        self._q = np.array(self.robot.current_joint_positions, dtype=float)
        self._dq = np.zeros(7)
        self._t_s: float | None = None
        self._width = float(self.gripper.width) if self.gripper is not None else 0.0
        self._a_max = np.array(self.robot.joint_acceleration_limit.get(), dtype=float)
        self._j_max = np.array(self.robot.joint_jerk_limit.get(), dtype=float)
        self.planner_retries = 0
        """Segments re-sent after a planner failure since start (PLANNER_RETRIES)."""
        self._closed = threading.Event()
        self._poller = threading.Thread(target=self._poll, name="franka-state", daemon=True)
        self._poller.start()

    # --- state --------------------------------------------------------------------------

    def _poll(self) -> None:
        while not self._closed.is_set():
            try:
                js = self.robot.current_joint_state
                read_s = time.time()  # ArmState.t_s: the robot's state as read, not as published
                q, dq = np.array(js.position, dtype=float), np.array(js.velocity, dtype=float)
                with self._state_lock:
                    self._q, self._dq, self._t_s = q, dq, read_s
            except Exception as exc:  # franky raises its own exception types
                self._fault = f"lost the robot's state: {type(exc).__name__}: {exc}"
            time.sleep(STATE_PERIOD_S)

    def arm_state(self) -> ArmState:
        with self._state_lock:
            return ArmState(self._q.copy(), self._dq.copy(), self._width, self.fault, self._t_s)

    def close(self) -> None:
        super().close()
        self._closed.set()
        self._poller.join(timeout=1.0)

    # --- motions ------------------------------------------------------------------------

    def _halt(self) -> None:
        # Brake on the spot: one joint waypoint, at rest, where each joint comes to rest when
        # it decelerates at once within Franka's acceleration and jerk limits (franky's ruckig
        # plans the way there from the commanded state, within those limits). franky's own
        # JointStopMotion is a relative zero target, resolved against the position commanded
        # when the stop began: the arm overshoots, reverses and comes back, at rest about 0.14 s
        # after the stop at 0.7 rad/s against 0.05 s braking (tests/franky_sim_stop_ceiling.py).
        # robot.stop() would cut the motion generator off at speed; it is the fallback if
        # franky refuses the braking motion.
        try:
            self.robot.move(self._braking_motion(), asynchronous=True)
        except Exception:
            try:
                self.robot.stop()
            except Exception as exc:
                self._fault = f"stop failed: {type(exc).__name__}: {exc}"
        if self.gripper is not None:
            try:
                self.gripper.stop_async()
            except Exception:
                pass  # a gripper that is not moving may refuse a stop; the arm is what matters

    def _braking_motion(self):
        """A waypoint motion to where the arm comes to rest braking at once from its commanded
        state (what franky plans from) within Franka's limits."""
        franky = self._franky
        state = self.robot.state
        q, dq, ddq = (np.array(v, dtype=float) for v in (state.q_d, state.dq_d, state.ddq_d))
        factor = self.robot.relative_dynamics_factor
        distance = braking_distance(dq, ddq, self._a_max * factor.acceleration, self._j_max * factor.jerk)
        # The motion takes over a control cycle or two after this state was read; a target
        # that little further keeps braking from overshooting (and reversing) for it.
        target = q + distance + BRAKE_LATENCY_S * dq
        if not np.all(np.isfinite(target)):
            raise ValueError(f"no braking target from the commanded state {q}, {dq}, {ddq}")
        return franky.JointWaypointMotion(
            [franky.JointWaypoint(franky.JointState(target.tolist()))],
            relative_dynamics_factor=1.0,
        )

    def _motion(self, segment: TimedSegment, first: int = 0, at_rest: bool = False):
        """The segment's samples after index ``first`` as a franky waypoint motion; with
        ``at_rest`` every waypoint is a stop (no planned velocities)."""
        franky = self._franky
        stride = max(1, round(WAYPOINT_PERIOD_S / segment.dt))
        last = len(segment.q) - 1
        idx = list(range(first + stride, last, stride)) + [last]
        waypoints, prev = [], first
        for i in idx:
            velocity = None if (at_rest or i == last) else segment.dq[i].tolist()
            state = (
                franky.JointState(segment.q[i].tolist())
                if velocity is None
                else franky.JointState(segment.q[i].tolist(), velocity)
            )
            ms = int(round((i - prev) * segment.dt * 1000))
            waypoints.append(franky.JointWaypoint(state, minimum_time=franky.Duration(ms)))
            prev = i
        return franky.JointWaypointMotion(waypoints)

    def _run_segment(self, segment: TimedSegment, report: Callable[[float], None]) -> None:
        if len(segment.q) < 2:
            return
        first, t0 = 0, time.monotonic()
        for attempt in range(PLANNER_RETRIES + 1):
            if self._stop_requested.is_set():  # a STOP during a retry's recovery: send nothing more
                raise MotionStopped()
            motion = self._motion(segment, first, at_rest=attempt == PLANNER_RETRIES and attempt > 0)
            try:
                self.robot.move(motion, asynchronous=True)
            except Exception as exc:
                raise BackendFault(f"franky refused the motion: {type(exc).__name__}: {exc}") from None
            try:
                self._follow(segment, report, t0)
                break
            except _PlannerFailure as failure:
                if attempt == PLANNER_RETRIES:
                    raise BackendFault(
                        f"franky's motion planner failed {attempt + 1} times in segment {segment.name!r}: {failure}"
                    ) from None
                self.planner_retries += 1
                log.warning(
                    "franky's planner failed in %r (%s); re-sending the rest of the segment from where the arm stopped",
                    segment.name,
                    failure,
                )
                first = self._resume_index(segment, first)
        self._settle(segment)
        report(1.0)

    def _follow(self, segment: TimedSegment, report: Callable[[float], None], t0: float) -> None:
        """Wait for the running motion; progress by time against the plan's duration."""
        while True:
            try:
                running = self.robot.join_motion(timeout=0.005) is False
            except Exception as exc:
                if self._stop_requested.is_set():
                    raise MotionStopped() from None
                if "Motion planner failed" in str(exc):
                    raise _PlannerFailure(f"{type(exc).__name__}: {exc}") from None
                raise BackendFault(f"{type(exc).__name__}: {exc}") from None
            if self._stop_requested.is_set():
                self._halt()
                self._join_quietly()
                raise MotionStopped()
            report(min(1.0, (time.monotonic() - t0) / max(segment.duration_s, 1e-3)))
            if not running:
                return

    def _resume_index(self, segment: TimedSegment, first: int) -> int:
        """After a planner failure: clear franky's error, let the arm come to rest and return
        the index of the planned sample nearest to where it stopped (not before ``first``)."""
        try:
            self.robot.recover_from_errors()
        except Exception as exc:
            raise BackendFault(f"recovery after a planner failure: {type(exc).__name__}: {exc}") from None
        deadline = time.monotonic() + SETTLE_TIMEOUT_S
        while time.monotonic() < deadline:
            with self._state_lock:
                speed = float(np.max(np.abs(self._dq)))
            if speed < 0.01:
                break
            time.sleep(STATE_PERIOD_S)
        with self._state_lock:
            q = self._q.copy()
        distance = np.max(np.abs(segment.q[first:] - q), axis=1)
        return first + int(np.argmin(distance))

    def _join_quietly(self) -> None:
        try:
            self.robot.join_motion(timeout=1.0)
        except Exception:
            pass  # franky reports the preemption we asked for as a ControlException

    def _settle(self, segment: TimedSegment) -> None:
        """Wait until the arm has come to rest at the segment's end (the controller lags). An arm
        that does not get there (held off its path below the reflexes' thresholds) has not done
        the segment: a fault, not a success; a STOP meanwhile stops the motion."""
        deadline = time.monotonic() + SETTLE_TIMEOUT_S
        while True:
            if self._stop_requested.is_set():
                raise MotionStopped()
            with self._state_lock:
                error = float(np.max(np.abs(self._q - segment.q[-1])))
            if error < SETTLE_TOLERANCE_RAD:
                return
            if time.monotonic() >= deadline:
                if error < SETTLE_FAULT_RAD:
                    return
                raise BackendFault(
                    f"the arm did not reach the end of segment {segment.name!r}: {error:.4f} rad from it "
                    f"{SETTLE_TIMEOUT_S:.0f} s after its motion ended"
                )
            time.sleep(STATE_PERIOD_S)

    def execute(self, steps, plan_id: str | None = None) -> int:
        """As ``Backend.execute``; a plan (``plan_id``: not the ``gripper`` command's own grasp, which
        names its width) is refused before anything moves when its grasp cannot be checked."""
        if (
            self.verify_grasp
            and plan_id is not None
            and any(isinstance(s, GripperAction) and s.action == "grasp" and s.holds_at_least_m is None for s in steps)
        ):
            raise BackendFault(
                "this plan's grasp cannot be checked on the real arm: plan the primitive with the "
                "rope's rope_diameter_m (PROTOCOL.md, plan), so that a grasp that misses is a fault"
            )
        return super().execute(steps, plan_id)

    def _run_gripper(self, action: GripperAction) -> None:
        if self.gripper is None:
            raise BackendFault("this bridge was started without a gripper")
        width = self.gripper.max_width if action.action == "open" else action.width_m
        try:
            if action.action == "grasp":
                future = self.gripper.grasp_async(
                    width,
                    action.speed_mps,
                    action.force_n,
                    epsilon_inner=0.005,
                    epsilon_outer=0.08,
                )
            else:
                future = self.gripper.move_async(width, action.speed_mps)
            while not future.wait(0.01):
                if self._stop_requested.is_set():
                    raise MotionStopped()
            ok = future.get()
            self._width = float(self.gripper.width)
        except MotionStopped:
            raise
        except Exception as exc:
            raise BackendFault(f"gripper {action.action}: {type(exc).__name__}: {exc}") from None
        if not ok:
            raise BackendFault(
                f"gripper {action.action} to {width:.4f} m did not succeed (width now {self._width:.4f} m)"
            )
        if self.verify_grasp and action.action == "grasp" and self._width < action.holds_at_least_m:
            raise BackendFault(
                f"the grasp missed the rope: the fingers closed to {1000 * self._width:.1f} mm, and a held "
                f"rope keeps them at least {1000 * action.holds_at_least_m:.1f} mm apart"
            )

    def _recover(self) -> None:
        try:
            ok = self.robot.recover_from_errors()
        except Exception as exc:
            raise BackendFault(f"recovery failed: {type(exc).__name__}: {exc}") from None
        if not ok:
            raise BackendFault("franky's automatic error recovery did not succeed")
