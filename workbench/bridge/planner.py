"""Planning: a primitive becomes Cartesian waypoints, joint waypoints, checks and a timed plan.

The primitive (issue 5): pick the rope particle at ``grasp`` (on the table), lift it by
``lift_height_m``, carry it to the ``start`` gripper pose and move in a straight line to the
``end`` pose, all in the simulator's frame (frames.py) with ``T_base_sim`` mapping it to the
robot base. Its steps:

    open gripper, approach (current TCP -> above the grasp point), descend, grasp,
    lift, transfer (-> start pose), insert (start -> end pose)

Each Cartesian segment is cut into waypoints at most ``cartesian_step_m`` and
``angular_step_rad`` apart, solved by CLIK seeded from the previous waypoint (so the joint path
is continuous and stays on one IK branch), checked against joint limits, the workspace box,
self-collision, the table and the ring, and timed rest-to-rest within the joint limits
(timing.py). Nothing here moves the robot: the server stores the plan and a backend runs it.

Must not import the server or the backends.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import Any, Union

import numpy as np
import pinocchio as pin

from .collision import CollisionChecker
from .frames import Ring, as_transform, sim_pose_of_tcp, tcp_in_sim
from .kinematics import Kinematics
from .protocol import ErrorCode, ProtocolError
from .timing import TimedSegment, time_segment


@dataclass(frozen=True)
class PlannerConfig:
    """Planning parameters; the bridge's CLI exposes the workspace box and the speed scale."""

    workspace_min_m: tuple[float, float, float] = (0.15, -0.5, -0.02)
    """Lower corner of the box every TCP target must lie in, robot base frame [m]."""
    workspace_max_m: tuple[float, float, float] = (0.85, 0.5, 0.8)
    """Upper corner of that box, robot base frame [m]."""
    speed_scale: float = 0.25
    """Default fraction of Franka's velocity, acceleration and jerk limits a plan may use."""
    cartesian_step_m: float = 0.01
    """Largest TCP translation between successive IK waypoints [m]."""
    angular_step_rad: float = 0.05
    """Largest TCP rotation between successive IK waypoints [rad]."""
    max_joint_step_rad: float = 0.2
    """Largest joint change between successive waypoints; more means an IK branch switch [rad]."""
    limit_margin_rad: float = 0.01
    """Joint positions are kept at least this far inside the position limits [rad]."""
    collision_step_rad: float = 0.02
    """The timed trajectory is collision-checked wherever some joint moved this much [rad]."""
    stale_tolerance_rad: float = 0.02
    """A plan may start executing only if the arm is this close to its first configuration."""
    dt: float = 0.001
    """Sample period of timed trajectories [s] (the backends' 1 kHz)."""
    grasp_width_m: float = 0.0
    """Target finger opening when grasping the rope [m]; epsilons accept any rope diameter."""
    grasp_force_n: float = 10.0
    gripper_speed_mps: float = 0.05
    gripper_dwell_s: float = 0.5
    """Time the preview reserves for each gripper action [s]."""


@dataclass(frozen=True)
class GripperAction:
    action: str
    """``open``, ``move`` or ``grasp``."""
    width_m: float
    speed_mps: float
    force_n: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        return {
            "action": self.action,
            "width_m": self.width_m,
            "speed_mps": self.speed_mps,
            "force_n": self.force_n,
        }


Step = Union[TimedSegment, GripperAction]


@dataclass
class Plan:
    """A checked, timed plan: segments and gripper actions to run in order."""

    id: str
    kind: str
    """``primitive`` or ``joints``."""
    steps: list[Step]
    q_start: np.ndarray
    q_end: np.ndarray
    baseMsim: pin.SE3
    planning_time_s: float = 0.0

    @property
    def segments(self) -> list[TimedSegment]:
        return [s for s in self.steps if isinstance(s, TimedSegment)]

    @property
    def duration_s(self) -> float:
        return sum(s.duration_s for s in self.segments)


@dataclass(frozen=True)
class Primitive:
    grasp: np.ndarray
    """Rope particle to pick, simulator frame, shape (3,) [m]."""
    lift_height_m: float
    start: tuple[float, float, float, float]
    """Gripper pose (x, y, z, pitch) where the insertion starts, simulator frame [m, rad]."""
    end: tuple[float, float, float, float]
    T_base_sim: np.ndarray
    """Simulator-to-base transform, shape (4, 4)."""

    @classmethod
    def from_message(cls, msg: dict[str, Any]) -> "Primitive":
        T = msg.get("T_base_sim")
        return cls(
            grasp=np.array(msg["grasp"], dtype=float),
            lift_height_m=float(msg["lift_height_m"]),
            start=tuple(msg["start"]),
            end=tuple(msg["end"]),
            T_base_sim=np.array(T, dtype=float) if T is not None else None,
        )


def ring_from_message(msg: dict[str, Any] | None) -> Ring | None:
    if msg is None:
        return None
    kwargs = {
        "center": np.array(msg["center"], dtype=float),
        "axis_angle_rad": msg["axis_angle_rad"],
        "inner_radius_m": msg["inner_radius_m"],
    }
    for k in ("outer_radius_m", "depth_m"):
        if k in msg:
            kwargs[k] = msg[k]
    try:
        return Ring(**kwargs)
    except ValueError as exc:
        raise ProtocolError(ErrorCode.INVALID_REQUEST, f"ring: {exc}") from None


class Planner:
    def __init__(self, kin: Kinematics, config: PlannerConfig = PlannerConfig()):
        self.kin = kin
        self.config = config
        self._ids = itertools.count(1)
        self._checkers: dict[bytes, CollisionChecker] = {}

    # --- public entry points ------------------------------------------------------------

    def plan_primitive(
        self,
        primitive: Primitive,
        q_current: np.ndarray,
        ring: Ring | None = None,
        speed_scale: float | None = None,
    ) -> Plan:
        cfg = self.config
        try:
            baseMsim = as_transform(primitive.T_base_sim)
        except ValueError as exc:
            raise ProtocolError(ErrorCode.INVALID_REQUEST, f"primitive: {exc}") from None
        gx, gy, gz = primitive.grasp
        lift = primitive.lift_height_m
        targets_sim = {
            "above grasp": (gx, gy, gz + lift, 0.0),
            "grasp": (gx, gy, gz, 0.0),
            "start": primitive.start,
            "end": primitive.end,
        }
        targets = {k: baseMsim * tcp_in_sim(p) for k, p in targets_sim.items()}
        for label, oM in targets.items():
            self._check_workspace(label, oM.translation)

        q0 = self._check_current(q_current)
        open_gripper = GripperAction("open", 0.08, cfg.gripper_speed_mps)
        grasp = GripperAction("grasp", cfg.grasp_width_m, cfg.gripper_speed_mps, cfg.grasp_force_n)
        cartesian = [
            ("approach", targets["above grasp"]),
            ("descend", targets["grasp"]),
            ("lift", targets["above grasp"]),
            ("transfer", targets["start"]),
            ("insert", targets["end"]),
        ]
        steps: list[Step] = [open_gripper]
        q, oM = q0, self.kin.fk(q0)
        checker = self._checker(baseMsim, ring)
        limits = self.kin.limits.scaled(self._speed(speed_scale))
        for name, oMtarget in cartesian:
            qs = self._cartesian_waypoints(name, q, oM, oMtarget)
            segment = time_segment(name, qs, limits, cfg.dt)
            self._check_segment(segment, checker)
            steps.append(segment)
            if name == "descend":
                steps.append(grasp)
            q, oM = qs[-1], oMtarget
        return Plan(self._next_id(), "primitive", steps, q0, q, baseMsim)

    def plan_joints(
        self,
        q_target: np.ndarray,
        q_current: np.ndarray,
        speed_scale: float | None = None,
        baseMsim: pin.SE3 | None = None,
        ring: Ring | None = None,
    ) -> Plan:
        q_target = np.asarray(q_target, dtype=float)
        if not self.kin.within_limits(q_target, self.config.limit_margin_rad):
            raise ProtocolError(
                ErrorCode.OUT_OF_LIMITS,
                f"joint target {np.round(q_target, 4).tolist()} is outside the joint limits "
                f"(less {self.config.limit_margin_rad} rad): "
                f"q_min {self.kin.limits.q_min.tolist()}, q_max {self.kin.limits.q_max.tolist()}",
            )
        q0 = self._check_current(q_current)
        baseMsim = baseMsim if baseMsim is not None else as_transform(None)
        self._check_workspace("joint target", self.kin.fk(q_target).translation)
        limits = self.kin.limits.scaled(self._speed(speed_scale))
        segment = time_segment("joints", np.vstack([q0, q_target]), limits, self.config.dt)
        self._check_segment(segment, self._checker(baseMsim, ring))
        return Plan(self._next_id(), "joints", [segment], q0, q_target.copy(), baseMsim)

    # --- steps --------------------------------------------------------------------------

    def _next_id(self) -> str:
        return f"p{next(self._ids)}"

    def _speed(self, speed_scale: float | None) -> float:
        return self.config.speed_scale if speed_scale is None else float(speed_scale)

    def _check_current(self, q_current: np.ndarray) -> np.ndarray:
        q = np.asarray(q_current, dtype=float)
        if not self.kin.within_limits(q, -1e-3):
            raise ProtocolError(
                ErrorCode.OUT_OF_LIMITS,
                f"the arm's current configuration {np.round(q, 4).tolist()} is outside its "
                "joint limits; move it back by hand (guiding mode) before planning",
            )
        return np.clip(q, self.kin.limits.q_min, self.kin.limits.q_max)

    def _check_workspace(self, label: str, p_base: np.ndarray) -> None:
        lo, hi = np.array(self.config.workspace_min_m), np.array(self.config.workspace_max_m)
        if np.any(p_base < lo) or np.any(p_base > hi):
            raise ProtocolError(
                ErrorCode.OUT_OF_WORKSPACE,
                f"{label} TCP position {np.round(p_base, 4).tolist()} m (robot base frame) is "
                f"outside the workspace box {lo.tolist()} .. {hi.tolist()} m",
            )

    def _checker(self, baseMsim: pin.SE3, ring: Ring | None) -> CollisionChecker:
        key = baseMsim.homogeneous.tobytes() + (
            b"" if ring is None else repr(ring).encode()
        )
        checker = self._checkers.get(key)
        if checker is None:
            if len(self._checkers) >= 8:
                self._checkers.pop(next(iter(self._checkers)))
            checker = self._checkers[key] = CollisionChecker(self.kin, baseMsim, ring)
        return checker

    def _cartesian_waypoints(
        self, name: str, q_start: np.ndarray, oMstart: pin.SE3, oMend: pin.SE3
    ) -> np.ndarray:
        cfg = self.config
        delta = pin.log6(oMstart.actInv(oMend))  # body twist carrying start onto end
        distance = float(np.linalg.norm(oMend.translation - oMstart.translation))
        angle = float(np.linalg.norm(delta.angular))
        n = max(
            1, math.ceil(distance / cfg.cartesian_step_m), math.ceil(angle / cfg.angular_step_rad)
        )
        qs = [q_start]
        q = q_start
        dp = oMend.translation - oMstart.translation
        for i in range(1, n + 1):
            s = i / n
            # Straight line for the position, geodesic for the orientation.
            R = oMstart.rotation @ pin.exp3(s * delta.angular)
            oMdes = pin.SE3(R, oMstart.translation + s * dp)
            result = self.kin.ik(oMdes, q, limit_margin=cfg.limit_margin_rad)
            if not result.success:
                raise ProtocolError(
                    ErrorCode.UNREACHABLE,
                    f"{name}: no IK solution for the TCP at "
                    f"{np.round(oMdes.translation, 4).tolist()} m (base frame), waypoint {i}/{n}; "
                    f"best error {result.position_error_m * 1000:.1f} mm, "
                    f"{math.degrees(result.rotation_error_rad):.2f} deg",
                )
            jump = float(np.max(np.abs(result.q - q)))
            if jump > cfg.max_joint_step_rad:
                raise ProtocolError(
                    ErrorCode.UNREACHABLE,
                    f"{name}: the joint path jumps {jump:.2f} rad between waypoints {i - 1} and "
                    f"{i} (IK branch switch near a singularity or joint limit)",
                )
            q = result.q
            qs.append(q)
        return np.array(qs)

    def _check_segment(self, segment: TimedSegment, checker: CollisionChecker) -> None:
        lim = self.kin.limits
        q = segment.q
        if np.any(q < lim.q_min) or np.any(q > lim.q_max):
            i, j = np.argwhere((q < lim.q_min) | (q > lim.q_max))[0]
            raise ProtocolError(
                ErrorCode.OUT_OF_LIMITS,
                f"{segment.name}: joint {j + 1} reaches {q[i, j]:.4f} rad at t = "
                f"{i * segment.dt:.3f} s, outside [{lim.q_min[j]}, {lim.q_max[j]}]",
            )
        samples = self._collision_samples(q)
        hit = checker.first_collision(q[samples])
        if hit is not None:
            k, contacts = hit
            i = int(samples[k])
            pose = sim_pose_of_tcp(checker.baseMsim.inverse() * self.kin.fk(q[i]))
            x, y, z, pitch = (round(v, 3) + 0.0 for v in pose)  # + 0.0: no "-0.000"
            where = (
                f" at t = {i * segment.dt:.2f} of {segment.duration_s:.2f} s, TCP at "
                f"[{x:.3f}, {y:.3f}, {z:.3f}] m, pitch {math.degrees(pitch):.0f} deg (simulator frame)"
            )
            ring = checker.ring
            if ring is not None and any("ring" in (c.first, c.second) for c in contacts):
                d = np.array([x, y, z]) - ring.center
                s = float(d @ ring.axis)
                where += (
                    f", {100 * s:+.1f} cm along the ring axis from its centre (the ring is "
                    f"{100 * ring.depth_m:.0f} cm deep, {100 * ring.outer_radius_m:.0f} cm in radius)"
                )
            raise ProtocolError(
                ErrorCode.COLLISION,
                f"{segment.name}: collision between {', '.join(map(str, contacts))}{where}",
            )

    def _collision_samples(self, q: np.ndarray) -> np.ndarray:
        """Indices of samples spaced by at most ``collision_step_rad`` of joint motion."""
        step = np.max(np.abs(np.diff(q, axis=0)), axis=1) if len(q) > 1 else np.zeros(0)
        travelled = np.concatenate([[0.0], np.cumsum(step)])
        marks = np.floor(travelled / self.config.collision_step_rad)
        idx = np.flatnonzero(np.diff(marks, prepend=-1.0) > 0)
        return np.unique(np.concatenate([idx, [len(q) - 1]]))


def preview(plan: Plan, kin: Kinematics, sample_dt: float, dwell_s: float) -> dict[str, Any]:
    """The plan as plain data for the ``plan`` reply: steps and a subsampled trajectory.

    Gripper actions appear in the preview as ``dwell_s`` of standing still.
    """
    t_all, q_all, steps = [], [], []
    t0 = 0.0
    q_last = plan.q_start
    for step in plan.steps:
        if isinstance(step, GripperAction):
            steps.append({"type": "gripper", "t_start_s": t0, **step.to_dict()})
            t_all.append(np.array([t0, t0 + dwell_s]))
            q_all.append(np.vstack([q_last, q_last]))
            t0 += dwell_s
            continue
        stride = max(1, round(sample_dt / step.dt))
        idx = np.unique(np.concatenate([np.arange(0, len(step.q), stride), [len(step.q) - 1]]))
        t_all.append(t0 + idx * step.dt)
        q_all.append(step.q[idx])
        steps.append(
            {"type": "segment", "name": step.name, "t_start_s": t0, "duration_s": step.duration_s}
        )
        t0 += step.duration_s
        q_last = step.q[-1]
    t = np.concatenate(t_all) if t_all else np.zeros(1)
    q = np.vstack(q_all) if q_all else plan.q_start[None]
    simMbase = plan.baseMsim.inverse()
    tcp_sim = [list(sim_pose_of_tcp(simMbase * kin.fk(qi))) for qi in q]
    return {
        "plan_id": plan.id,
        "kind": plan.kind,
        "duration_s": t0,
        "motion_duration_s": plan.duration_s,
        "q_start": plan.q_start.tolist(),
        "q_end": plan.q_end.tolist(),
        "steps": steps,
        "trajectory": {"t": t.tolist(), "q": q.tolist(), "tcp_sim": tcp_sim},
    }
