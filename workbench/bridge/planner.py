"""Planning: a primitive becomes Cartesian waypoints, joint waypoints, checks and a timed plan.

The primitive (issue 5; ``protocol.PrimitiveMessage``): pick the rope particle at ``grasp_m``
(on the table), lift it by ``lift_height_m``, carry it to the ``start`` gripper pose and move in a
straight line to the ``end`` pose, all in the simulator's frame (frames.py) with ``T_base_sim``
mapping it to the robot base. Its steps:

    open gripper, approach (current TCP -> above the grasp point), descend, grasp,
    lift, transfer (-> start pose), insert (start -> end pose)

Each Cartesian segment is cut into waypoints at most ``cartesian_step_m`` and
``angular_step_rad`` apart, solved by CLIK seeded from the previous waypoint (so the joint path
is continuous and stays on one IK branch), timed rest-to-rest within the joint limits
(timing.py) and checked: every 1 kHz sample against the joint limits and, for the TCP and the
hand's links, the workspace box (grown by ``hand_margin_m`` for the links); samples at most ``collision_step_rad`` of joint motion apart
against self-collision, the table and the ring. Nothing here moves the robot: the server
stores the plan and a backend runs it.

The cell is the bridge's, not a request's (issue 13): the simulator-to-base transform and the
table come from ``PlannerConfig``; a request may add the ring, never move the table. The
fingers are checked against the table too, so the grasp's TCP height is raised to where the
finger pads clear the table top (a particle lying on the table is then between the pads).

The hand then holds the rope that far below its TCP (``Plan.held_below_tcp_m``), so ``start``
and ``end``, which say where the held rope goes, are reached with the TCP that much above them
along the hand's approach axis: the rope, not the TCP, goes where the simulated primitive put it.

Every plan is bounded (protocol.py): its duration, and the time it takes to compute.

Must not import the server or the backends.
"""

from __future__ import annotations

import itertools
import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import pinocchio as pin

from .collision import CollisionChecker
from .frames import Ring, as_transform, default_T_base_sim, sim_pose_of_tcp, tcp_holding, tcp_in_sim
from .kinematics import Kinematics
from .protocol import (
    MAX_PLAN_DURATION_S,
    MAX_PLANNING_TIME_S,
    MAX_PREVIEW_SAMPLES,
    ErrorCode,
    PrimitiveMessage,
    ProtocolError,
    RingMessage,
)
from .timing import TimedSegment, TooLong, time_segment


@dataclass(frozen=True)
class PlannerConfig:
    """Planning parameters; the bridge's CLI exposes the workspace box and the speed scale."""

    workspace_min_m: tuple[float, float, float] = (0.15, -0.5, -0.02)
    """Lower corner of the box every TCP target must lie in, robot base frame [m]."""
    workspace_max_m: tuple[float, float, float] = (0.85, 0.5, 0.8)
    """Upper corner of that box, robot base frame [m]."""
    hand_margin_m: float = 0.1
    """The origins of link7, link8, the hand and the fingers must stay within the workspace box
    grown by this much on every side, at every sample; the TCP within the box itself [m]. (Half
    the hand's length: a TCP at a face of the box may turn its hand across the face.)"""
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
    """Target finger opening when grasping the rope [m]: the fingers close until they hold it
    (the grasp's check is ``GripperAction.holds_at_least_m``, from the primitive's diameter)."""
    grasp_force_n: float = 10.0
    gripper_speed_mps: float = 0.05
    gripper_dwell_s: float = 0.5
    """Time the preview reserves for each gripper action [s]."""
    T_base_sim: tuple[tuple[float, ...], ...] = tuple(map(tuple, default_T_base_sim()))
    """The cell's simulator-to-base transform (4x4, row-major): where the table and the task's
    frame are for this robot. A fact of the cell, configured on the bridge; a request may
    repeat it but never change it."""
    finger_table_clearance_m: float = 0.001
    """Gap kept between the finger pads and the table top when grasping [m]."""
    max_plan_duration_s: float = MAX_PLAN_DURATION_S
    max_planning_time_s: float = MAX_PLANNING_TIME_S


BOX_SCREEN_STRIDE = 16
"""Samples between the workspace check's forward kinematics where nothing is near a face."""


@dataclass(frozen=True)
class GripperAction:
    action: str
    """``open``, ``move`` or ``grasp``."""
    width_m: float
    speed_mps: float
    force_n: float = 0.0
    holds_at_least_m: float | None = None
    """A grasp holds the rope only if the fingers stop at least this far apart [m]
    (``grasp_hold_width``); None: no rope diameter was given, so nothing can be checked."""

    def to_dict(self) -> dict[str, Any]:
        out = {
            "action": self.action,
            "width_m": self.width_m,
            "speed_mps": self.speed_mps,
            "force_n": self.force_n,
        }
        if self.holds_at_least_m is not None:
            out["holds_at_least_m"] = self.holds_at_least_m
        return out


GRASP_EMPTY_WIDTH_M = 5e-4
"""Fingers that stop closer than this hold nothing (closed, empty fingers read about 0) [m]."""
GRASP_HOLD_FRACTION = 0.4
"""A held rope keeps the fingers at least this fraction of its diameter apart under the grasp's
force. Chosen low (a soft rope squeezed by 10 N), so that the check errs towards calling a held
rope a miss (a fault the operator sees) rather than a miss a success."""


def grasp_hold_width(rope_diameter_m: float | None) -> float | None:
    """The finger opening below which a grasp on a rope of ``rope_diameter_m`` missed [m]."""
    if rope_diameter_m is None:
        return None
    return max(GRASP_EMPTY_WIDTH_M, GRASP_HOLD_FRACTION * float(rope_diameter_m))


Step = TimedSegment | GripperAction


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
    held_below_tcp_m: float = 0.0
    """How far below the TCP, along its approach axis, the hand holds the rope it grasped [m]."""

    @property
    def segments(self) -> list[TimedSegment]:
        return [s for s in self.steps if isinstance(s, TimedSegment)]

    @property
    def duration_s(self) -> float:
        return sum(s.duration_s for s in self.segments)


Primitive = PrimitiveMessage
"""What ``plan_primitive`` plans: the ``plan`` request's primitive (``Primitive.from_message``
validates a JSON object into one)."""


def ring_from_message(msg: RingMessage | dict[str, Any] | None) -> Ring | None:
    """The collision geometry of a ``plan`` request's ring (a ``RingMessage`` or its JSON object)."""
    if msg is None:
        return None
    ring = msg if isinstance(msg, RingMessage) else RingMessage.from_message(msg)
    try:
        return Ring(np.array(ring.centre_m), ring.angle_rad, ring.inner_radius_m, ring.outer_radius_m, ring.depth_m)
    except ValueError as exc:
        raise ProtocolError(ErrorCode.INVALID_REQUEST, f"ring: {exc}") from None


class Planner:
    def __init__(self, kin: Kinematics, config: PlannerConfig = PlannerConfig()):
        self.kin = kin
        self.config = config
        self.baseMsim = as_transform(np.array(config.T_base_sim))
        """The cell's simulator-to-base transform (the table is its z = 0 plane)."""
        self._ids = itertools.count(1)
        self._checkers: dict[bytes, CollisionChecker] = {}
        prefix = kin.spec.link_prefix
        self._box_frames = [
            kin.model.getFrameId(prefix + n) for n in ("link7", "link8", "hand", "leftfinger", "rightfinger")
        ] + [kin.tcp_id]
        self._box_frame_names = [kin.model.frames[f].name for f in self._box_frames]
        self._box_reach_m = kin.reach_bounds_m(self._box_frames)
        margin = np.full((len(self._box_frames), 1), config.hand_margin_m)
        margin[-1] = 0.0  # the TCP (last) in the box itself
        self._box_lo = np.array(config.workspace_min_m) - margin
        self._box_hi = np.array(config.workspace_max_m) + margin
        self.grasp_tcp_min_z_m = self._checker(None).finger_depth_below_tcp_m + config.finger_table_clearance_m
        """Lowest TCP height above the table top for a grasp from above: the finger pads reach
        this much below the TCP [m]."""

    # --- public entry points ------------------------------------------------------------

    def plan_primitive(
        self,
        primitive: Primitive,
        q_current: np.ndarray,
        ring: Ring | None = None,
        speed_scale: float | None = None,
    ) -> Plan:
        cfg = self.config
        budget = _Budget(cfg.max_plan_duration_s, cfg.max_planning_time_s)
        self._check_cell(primitive.T_base_sim)
        baseMsim = self.baseMsim
        gx, gy, gz = primitive.grasp_m
        if gz < 0.0:
            raise ProtocolError(
                ErrorCode.COLLISION,
                f"grasp: the point {np.round(primitive.grasp_m, 4).tolist()} m (simulator frame) is "
                f"{-100 * gz:.1f} cm below the table top; a rope on the table lies above z = 0",
                {"segment": "grasp", "pairs": [["grasp point", "table"]]},
            )
        grasp_z = max(gz, self.grasp_tcp_min_z_m)
        held = grasp_z - gz  # the pads close that far above the point: the rope hangs below the TCP
        lift = primitive.lift_height_m
        targets_sim = {
            "above grasp": (gx, gy, gz + lift, 0.0),
            "grasp": (gx, gy, grasp_z, 0.0),
            "start": tcp_holding(primitive.start.as_tuple(), held),
            "end": tcp_holding(primitive.end.as_tuple(), held),
        }
        targets = {k: baseMsim * tcp_in_sim(p) for k, p in targets_sim.items()}
        for label, oM in targets.items():
            self._check_workspace(label, oM.translation)

        q0 = self._check_current(q_current)
        open_gripper = GripperAction("open", 0.08, cfg.gripper_speed_mps)
        grasp = GripperAction(
            "grasp",
            cfg.grasp_width_m,
            cfg.gripper_speed_mps,
            cfg.grasp_force_n,
            holds_at_least_m=grasp_hold_width(primitive.rope_diameter_m),
        )
        cartesian = [
            ("approach", targets["above grasp"]),
            ("descend", targets["grasp"]),
            ("lift", targets["above grasp"]),
            ("transfer", targets["start"]),
            ("insert", targets["end"]),
        ]
        steps: list[Step] = [open_gripper]
        q, oM = q0, self.kin.fk(q0)
        checker = self._checker(ring)
        limits = self.kin.limits.scaled(self._speed(speed_scale))
        for name, oMtarget in cartesian:
            qs = self._cartesian_waypoints(name, q, oM, oMtarget, budget)
            segment = self._time(name, qs, limits, budget)
            self._check_segment(segment, checker, budget)
            steps.append(segment)
            if name == "descend":
                steps.append(grasp)
            q, oM = qs[-1], oMtarget
        return Plan(self._next_id(), "primitive", steps, q0, q, baseMsim, held_below_tcp_m=held)

    def plan_joints(
        self,
        q_target: np.ndarray,
        q_current: np.ndarray,
        speed_scale: float | None = None,
        ring: Ring | None = None,
    ) -> Plan:
        q_target = np.asarray(q_target, dtype=float)
        budget = _Budget(self.config.max_plan_duration_s, self.config.max_planning_time_s)
        if not self.kin.within_limits(q_target, self.config.limit_margin_rad):
            raise ProtocolError(
                ErrorCode.OUT_OF_LIMITS,
                f"joint target {np.round(q_target, 4).tolist()} is outside the joint limits "
                f"(less {self.config.limit_margin_rad} rad): "
                f"q_min {self.kin.limits.q_min.tolist()}, q_max {self.kin.limits.q_max.tolist()}",
                {"segment": "joint target"},
            )
        q0 = self._check_current(q_current)
        self._check_workspace("joint target", self.kin.fk(q_target).translation)
        limits = self.kin.limits.scaled(self._speed(speed_scale))
        segment = self._time("joints", np.vstack([q0, q_target]), limits, budget)
        self._check_segment(segment, self._checker(ring), budget)
        return Plan(self._next_id(), "joints", [segment], q0, q_target.copy(), self.baseMsim)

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
                {"segment": label, "link": "tcp"},
            )

    def _check_cell(self, T_base_sim) -> None:
        """A request may repeat the cell's transform; a different one would move the table."""
        if T_base_sim is None:
            return
        try:
            requested = as_transform(T_base_sim)
        except ValueError as exc:
            raise ProtocolError(ErrorCode.INVALID_REQUEST, f"primitive: {exc}") from None
        gap = float(np.max(np.abs(requested.homogeneous - self.baseMsim.homogeneous)))
        if gap > 1e-9:
            raise ProtocolError(
                ErrorCode.INVALID_REQUEST,
                f"primitive.T_base_sim differs from this cell's by up to {gap:.3g}; the table and "
                "the mounting are the cell's, configured on the bridge "
                f"({np.round(self.baseMsim.homogeneous, 4).tolist()}); omit the field or send "
                "that one",
            )

    def _checker(self, ring: Ring | None) -> CollisionChecker:
        key = b"" if ring is None else repr(ring).encode()
        checker = self._checkers.get(key)
        if checker is None:
            if len(self._checkers) >= 8:
                self._checkers.pop(next(iter(self._checkers)))
            checker = self._checkers[key] = CollisionChecker(self.kin, self.baseMsim, ring)
        return checker

    def _time(self, name: str, qs: np.ndarray, limits, budget: _Budget) -> TimedSegment:
        try:
            segment = time_segment(name, qs, limits, self.config.dt, budget.duration_left_s)
        except TooLong as exc:
            raise ProtocolError(
                ErrorCode.PLAN_TOO_LONG,
                f"{name}: the plan would last over {self.config.max_plan_duration_s:.0f} s "
                f"(this segment alone {exc.duration_s:.1f} s at this speed_scale); the bound is "
                f"{self.config.max_plan_duration_s:.0f} s: raise speed_scale or split the motion",
            ) from None
        budget.spend(segment.duration_s)
        return segment

    def _cartesian_waypoints(
        self,
        name: str,
        q_start: np.ndarray,
        oMstart: pin.SE3,
        oMend: pin.SE3,
        budget: _Budget,
    ) -> np.ndarray:
        cfg = self.config
        delta = pin.log6(oMstart.actInv(oMend))  # body twist carrying start onto end
        distance = float(np.linalg.norm(oMend.translation - oMstart.translation))
        angle = float(np.linalg.norm(delta.angular))
        n = max(1, math.ceil(distance / cfg.cartesian_step_m), math.ceil(angle / cfg.angular_step_rad))
        qs = [q_start]
        q = q_start
        dp = oMend.translation - oMstart.translation
        for i in range(1, n + 1):
            budget.check_time(name)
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
                    {"segment": name, "reason": "no_ik", "waypoint": i},
                )
            jump = float(np.max(np.abs(result.q - q)))
            if jump > cfg.max_joint_step_rad:
                raise ProtocolError(
                    ErrorCode.UNREACHABLE,
                    f"{name}: the joint path jumps {jump:.2f} rad between waypoints {i - 1} and "
                    f"{i} (IK branch switch near a singularity or joint limit)",
                    {"segment": name, "reason": "branch_switch", "waypoint": i},
                )
            q = result.q
            qs.append(q)
        return np.array(qs)

    def _check_segment(self, segment: TimedSegment, checker: CollisionChecker, budget: _Budget) -> None:
        lim = self.kin.limits
        q = segment.q
        if np.any(q < lim.q_min) or np.any(q > lim.q_max):
            i, j = np.argwhere((q < lim.q_min) | (q > lim.q_max))[0]
            raise ProtocolError(
                ErrorCode.OUT_OF_LIMITS,
                f"{segment.name}: joint {j + 1} reaches {q[i, j]:.4f} rad at t = "
                f"{i * segment.dt:.3f} s, outside [{lim.q_min[j]}, {lim.q_max[j]}]",
                {"segment": segment.name, "joint": int(j) + 1, "t_s": round(float(i * segment.dt), 4)},
            )
        self._check_path_in_workspace(segment)
        budget.check_time(segment.name)
        samples = self._collision_samples(q)
        hit = None
        for chunk in np.array_split(samples, max(1, len(samples) // 64)):
            budget.check_time(segment.name)
            hit = checker.first_collision(q[chunk])
            if hit is not None:
                hit = (int(np.searchsorted(samples, chunk[hit[0]])), hit[1])
                break
        if hit is not None:
            k, contacts = hit
            i = int(samples[k])
            pose = sim_pose_of_tcp(checker.baseMsim.inverse() * self.kin.fk(q[i]))
            x, y, z, rotation = (round(v, 3) + 0.0 for v in pose)  # + 0.0: no "-0.000"
            where = (
                f" at t = {i * segment.dt:.2f} of {segment.duration_s:.2f} s, TCP at "
                f"[{x:.3f}, {y:.3f}, {z:.3f}] m, hand rotation {math.degrees(rotation):.0f} deg "
                "(simulator frame)"
            )
            ring = checker.ring
            if ring is not None and any("ring" in (c.first, c.second) for c in contacts):
                d = np.array([x, y, z]) - ring.centre_m
                s = float(d @ ring.axis)
                where += (
                    f", {100 * s:+.1f} cm along the ring axis from its centre (the ring is "
                    f"{100 * ring.depth_m:.0f} cm deep, {100 * ring.outer_radius_m:.0f} cm in radius)"
                )
            raise ProtocolError(
                ErrorCode.COLLISION,
                f"{segment.name}: collision between {', '.join(map(str, contacts))}{where}",
                {
                    "segment": segment.name,
                    "pairs": [[c.first, c.second] for c in contacts],
                    "t_s": round(float(i * segment.dt), 4),
                },
            )

    def _check_path_in_workspace(self, segment: TimedSegment) -> None:
        """Every sample's TCP and hand-link origins inside the box, not only the targets'.

        Exact for every sample, computed cheaply: forward kinematics at every
        ``BOX_SCREEN_STRIDE``-th sample, and at every sample of a stretch only where the
        points of its first sample are nearer the box's faces than the joints' travel over the
        stretch could move them (``Kinematics.reach_bounds_m``)."""
        lo, hi = self._box_lo, self._box_hi  # (F, 3): per checked frame
        q = segment.q
        n = len(q)
        coarse = np.unique(np.concatenate([np.arange(0, n, BOX_SCREEN_STRIDE), [n - 1]]))
        p = self.kin.frame_positions(q[coarse], self._box_frames)  # (C, F, 3)
        margin = np.minimum(p - lo, hi - p).min(axis=(1, 2))  # < 0: outside
        travel = np.concatenate([np.zeros((1, q.shape[1])), np.cumsum(np.abs(np.diff(q, axis=0)), axis=0)])
        moved = (travel[coarse[1:]] - travel[coarse[:-1]]) @ self._box_reach_m  # bound [m]
        doubtful = np.flatnonzero(margin[:-1] <= moved)
        if margin[-1] <= 0.0:
            doubtful = np.append(doubtful, len(coarse) - 1)
        if len(doubtful) == 0:
            return
        idx = np.unique(
            np.concatenate([np.arange(coarse[k], coarse[min(k + 1, len(coarse) - 1)] + 1) for k in doubtful])
        )
        p = self.kin.frame_positions(q[idx], self._box_frames)
        outside = np.any((p < lo) | (p > hi), axis=2)
        if not outside.any():
            return
        row, k = np.argwhere(outside)[0]
        i = idx[row]
        box = (
            "the workspace box"
            if k == len(self._box_frames) - 1
            else (f"the workspace box grown by {self.config.hand_margin_m} m")
        )
        raise ProtocolError(
            ErrorCode.OUT_OF_WORKSPACE,
            f"{segment.name}: {self._box_frame_names[k]} leaves {box} at t = "
            f"{i * segment.dt:.3f} of {segment.duration_s:.3f} s, at "
            f"{np.round(p[row, k], 4).tolist()} m (robot base frame); that box is "
            f"{np.round(lo[k], 4).tolist()} .. {np.round(hi[k], 4).tolist()} m",
            {"segment": segment.name, "link": self._box_frame_names[k], "t_s": round(float(i * segment.dt), 4)},
        )

    def _collision_samples(self, q: np.ndarray) -> np.ndarray:
        """Indices of samples spaced by at most ``collision_step_rad`` of joint motion."""
        step = np.max(np.abs(np.diff(q, axis=0)), axis=1) if len(q) > 1 else np.zeros(0)
        travelled = np.concatenate([[0.0], np.cumsum(step)])
        marks = np.floor(travelled / self.config.collision_step_rad)
        idx = np.flatnonzero(np.diff(marks, prepend=-1.0) > 0)
        return np.unique(np.concatenate([idx, [len(q) - 1]]))


class _Budget:
    """What is left of one plan's bounds: motion duration and computing time."""

    def __init__(self, max_duration_s: float, max_planning_time_s: float):
        self.duration_left_s = max_duration_s
        self.max_planning_time_s = max_planning_time_s
        self.deadline = time.monotonic() + max_planning_time_s

    def spend(self, duration_s: float) -> None:
        self.duration_left_s -= duration_s

    def check_time(self, where: str) -> None:
        if time.monotonic() > self.deadline:
            raise ProtocolError(
                ErrorCode.PLANNING_TIMEOUT,
                f"{where}: planning took over {self.max_planning_time_s:.1f} s, the bound per "
                "plan; plan shorter motions",
            )


def preview_samples(plan: Plan, sample_dt: float) -> int:
    """How many trajectory samples ``preview`` gives the plan at ``sample_dt`` (bounded by
    MAX_PREVIEW_SAMPLES before it is computed)."""
    n = 0
    for step in plan.steps:
        if isinstance(step, GripperAction):
            n += 2
        else:
            stride = max(1, round(sample_dt / step.dt))
            n += (len(step.q) - 1) // stride + 2
    return n


def check_preview_size(plan: Plan, sample_dt: float, bound: int = MAX_PREVIEW_SAMPLES) -> None:
    n = preview_samples(plan, sample_dt)
    if n > bound:
        raise ProtocolError(
            ErrorCode.TOO_MANY_SAMPLES,
            f"the preview of this {plan.duration_s:.1f} s plan at sample_dt {sample_dt:g} s "
            f"would hold {n} samples; the bound is {bound}: raise sample_dt",
        )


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
        steps.append({"type": "segment", "name": step.name, "t_start_s": t0, "duration_s": step.duration_s})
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
        "held_below_tcp_m": plan.held_below_tcp_m,
        "steps": steps,
        "trajectory": {"t": t.tolist(), "q": q.tolist(), "tcp_sim": tcp_sim},
    }
