"""The viewer's physics owner: one simulated rope, and every change to it validated first.

GUI callbacks and the real-time loop call in from different threads; one lock serialises them.
Each setter takes a value in GUI units, clamps out-of-range values and refuses non-numbers or
values the simulator rejects (leaving everything as it was), records a notice for the user either
way, and returns the value now in effect so the GUI can show it.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from collections.abc import Callable

import numpy as np

from sim.insertion import ring_metrics
from sim.materials import PRESETS, RopeMaterial
from sim.primitive import GRASP_PITCH_RAD, hand_rotation_rad
from sim.ring import Ring
from sim.rope_sim import BatchedRopeSim, SimulationDiverged, Timing, straight_rope
from workbench.app import params
from workbench.app.state import CUSTOM_PRESET, ViewerConfig, ViewerState

GRIPPER_CLEARANCE_M = 0.01
"""The gripper must stay this far outside the ring's solid, or the clamp fights the contact."""


@dataclasses.dataclass(frozen=True)
class Snapshot:
    """A consistent copy of what the scene draws after one frame."""

    positions_m: np.ndarray
    gripper_pose: np.ndarray
    ring: Ring
    ring_version: int
    rope_radius_m: float
    grasp_index: int
    frame: int


def hand_pitch_deg(pitch_rad: float) -> float:
    """The pitch slider's value: the hand's rotation from level with the head towards +x (clamp
    pitch ``GRASP_PITCH_RAD``, the task's grasp from above) [deg]; also the bridge's pitch."""
    return math.degrees(hand_rotation_rad(pitch_rad))


def tangent(pitch_rad: float) -> np.ndarray:
    """Direction of the held rope for a gripper pitch: (cos p, 0, -sin p), as in sim.trajectory."""
    return np.array([math.cos(pitch_rad), 0.0, -math.sin(pitch_rad)])


class RopeController:
    """Owns the ``BatchedRopeSim`` (one environment) and the ``ViewerState`` it produces."""

    def __init__(self, config: ViewerConfig = ViewerConfig()):
        self.config = config
        self._lock = threading.RLock()
        self._listeners: list[Callable[[str], None]] = []
        self.sim = BatchedRopeSim(1, config.num_particles, timing=Timing(substeps=config.substeps))
        material = PRESETS[config.preset]
        self.sim.set_material(material, config.segment_length_m)
        self.sim.set_ring(config.ring)
        self.sim.set_grasp(config.grasp_index, True)
        pose = np.asarray(config.gripper_pose, dtype=float)
        self.state = ViewerState(
            ring=config.ring,
            ring_version=0,
            material=material,
            preset=config.preset,
            gripper_target=pose.copy(),
            gripper_pose=pose.copy(),
            positions_m=np.zeros((config.num_particles, 3)),
            grasp_index=config.grasp_index,
        )
        self.step_seconds = 0.0
        """Wall time of the last frame's physics [s]."""
        self._preview: _Preview | None = None
        self._scene_lock: str | None = None
        """Why the scene may not change now (a robot motion runs), or None."""
        self._run_max_stretch: float | None = None
        """Largest stretch since ``lock_scene`` (the run being judged), None when none is."""
        self._restart_rope()

    # ---- notices -----------------------------------------------------------------------------
    def on_notice(self, listener: Callable[[str], None]) -> None:
        """Call ``listener(text)`` for every notice (from whichever thread raised it)."""
        self._listeners.append(listener)

    def _notify(self, text: str) -> None:
        self.state.notice = text
        self.state.notice_count += 1
        for listener in self._listeners:
            listener(text)

    def notify(self, text: str) -> None:
        """Show ``text`` to the user as a notice (the panels outside this class report through it)."""
        with self._lock:
            self._notify(text)

    def accept(self, rng: params.Range, value) -> float | None:
        """``value`` checked against ``rng``: clamped (with a notice), or None for a non-number."""
        with self._lock:
            return self._accept(rng, value)

    def _accept(self, rng: params.Range, value) -> float | None:
        accepted, notice = rng.check(value)
        if notice:
            self._notify(notice)
        return accepted

    # ---- scene lock and the run's verdict -----------------------------------------------------
    def lock_scene(self, reason: str) -> None:
        """Refuse ring, rope and gripper changes (with ``reason`` as the notice) until
        ``unlock_scene``; start recording the run that ``judge_run`` judges."""
        with self._lock:
            self._scene_lock = reason
            self._run_max_stretch = 1.0

    def unlock_scene(self) -> None:
        with self._lock:
            self._scene_lock = None

    def _locked(self) -> bool:
        if self._scene_lock is not None:
            self._notify(f"refused: {self._scene_lock}")
            return True
        return False

    def judge_run(self) -> dict | None:
        """Table II's verdict on the rope as it is now, with the largest stretch since the run
        began (``sim.insertion.insertion_metrics``); None if no run was recorded."""
        with self._lock:
            if self._run_max_stretch is None:
                return None
            s = self.state
            metrics = ring_metrics(s.positions_m, s.ring, self._run_max_stretch)
            self._run_max_stretch = None
            return metrics

    # ---- the whole scene ---------------------------------------------------------------------
    def set_scene(self, ring: Ring, material: RopeMaterial, preset: str, gripper_pose) -> bool:
        """Ring, rope and gripper at once (a loaded scene, or the default one), all or nothing:
        False, with a notice, if any part is refused. The gripper is put at its pose (no path
        from where it was: getting out of a scene is the point) and the rope hangs afresh."""
        with self._lock:
            if self._locked():
                return False
            if self._preview is not None:
                self._notify("refused: a preview is playing; wait for it to end")
                return False
            pose = np.asarray(gripper_pose, dtype=float)
            try:
                material.validated()
                ring.validated(rope_radius_m=material.radius_m)
                if np.min(ring.signed_distance(pose[None, :3])) < GRIPPER_CLEARANCE_M:
                    raise ValueError("the gripper would be inside the ring")
                self.sim.set_ring(ring)
            except ValueError as err:
                self._notify(f"refused: {err}; nothing changed")
                return False
            self.sim.set_material(material, self.config.segment_length_m)
            s = self.state
            s.ring, s.material, s.preset = ring, material, preset
            s.ring_version += 1
            s.gripper_target, s.gripper_pose = pose.copy(), pose.copy()
            self._restart_rope()
            return True

    def reset_scene(self) -> bool:
        """Back to the default scene (``ViewerConfig``)."""
        c = self.config
        return self.set_scene(c.ring, PRESETS[c.preset], c.preset, c.gripper_pose)

    # ---- ring --------------------------------------------------------------------------------
    def set_ring_angle_deg(self, value) -> float:
        with self._lock:
            v = self._accept(params.RING_ANGLE_DEG, value)
            if v is not None:
                self._try_ring(dataclasses.replace(self.state.ring, angle_rad=math.radians(v)))
            return math.degrees(self.state.ring.angle_rad)

    def set_ring_inner_radius_cm(self, value) -> float:
        with self._lock:
            v = self._accept(params.RING_INNER_RADIUS_CM, value)
            if v is not None:
                self._try_ring(dataclasses.replace(self.state.ring, inner_radius_m=v / 100.0))
            return self.state.ring.inner_radius_m * 100.0

    def set_ring_x_cm(self, value) -> float:
        return self._set_ring_coordinate(params.RING_X_CM, 0, value)

    def set_ring_z_cm(self, value) -> float:
        return self._set_ring_coordinate(params.RING_Z_CM, 2, value)

    def _set_ring_coordinate(self, rng: params.Range, axis: int, value) -> float:
        with self._lock:
            v = self._accept(rng, value)
            if v is not None:
                centre = list(self.state.ring.centre_m)
                centre[axis] = v / 100.0
                self._try_ring(dataclasses.replace(self.state.ring, centre_m=tuple(centre)))
            return self.state.ring.centre_m[axis] * 100.0

    def set_ring(self, ring: Ring) -> bool:
        """Replace the whole ring (SI units); False, with a notice, if it was refused."""
        with self._lock:
            return self._try_ring(ring)

    def _try_ring(self, ring: Ring) -> bool:
        if self._locked():
            return False
        gripper = [self.state.gripper_pose[:3], self.state.gripper_target[:3]]
        if np.min(ring.signed_distance(np.array(gripper))) < GRIPPER_CLEARANCE_M:
            self._notify("refused: that ring would overlap the gripper; move the gripper first")
            return False
        try:
            self.sim.set_ring(ring)
        except ValueError as err:
            self._notify(f"refused: {err}")
            self.sim.set_ring(self.state.ring)
            return False
        self.state.ring = ring
        self.state.ring_version += 1
        return True

    # ---- rope --------------------------------------------------------------------------------
    def set_preset(self, name: str) -> str:
        with self._lock:
            if name == CUSTOM_PRESET:
                return self.state.preset
            if name not in PRESETS:
                self._notify(f"refused: unknown rope preset {name!r}; choose one of {sorted(PRESETS)}")
            else:
                self._try_material(PRESETS[name], name)
            return self.state.preset

    def set_bend_stiffness_log10(self, value) -> float:
        with self._lock:
            v = self._accept(params.BEND_STIFFNESS_LOG10, value)
            if v is not None:
                self._try_material(dataclasses.replace(self.state.material, bend_stiffness_nm2=10.0**v), CUSTOM_PRESET)
            return math.log10(self.state.material.bend_stiffness_nm2)

    def set_linear_density_g_per_m(self, value) -> float:
        with self._lock:
            v = self._accept(params.LINEAR_DENSITY_G_PER_M, value)
            if v is not None:
                self._try_material(
                    dataclasses.replace(self.state.material, linear_density_kg_per_m=v / 1000.0), CUSTOM_PRESET
                )
            return self.state.material.linear_density_kg_per_m * 1000.0

    def set_material(self, material: RopeMaterial, preset: str = CUSTOM_PRESET) -> bool:
        """Replace the whole material (SI units); False, with a notice, if it was refused."""
        with self._lock:
            return self._try_material(material, preset)

    def _try_material(self, material: RopeMaterial, preset: str) -> bool:
        if self._locked():
            return False
        try:
            material.validated()
            self.state.ring.validated(rope_radius_m=material.radius_m)  # the hole must fit the rope
            self.sim.set_material(material, self.config.segment_length_m)
        except ValueError as err:
            self._notify(f"refused: {err}")
            return False
        self.state.material = material
        self.state.preset = preset
        return True

    # ---- gripper -----------------------------------------------------------------------------
    def set_gripper_height_cm(self, value) -> float:
        with self._lock:
            v = self._accept(params.GRIPPER_HEIGHT_CM, value)
            if v is not None:
                if self._locked():
                    return self.state.gripper_target[2] * 100.0
                target = self.state.gripper_target.copy()
                target[2] = v / 100.0
                path = np.linspace(self.state.gripper_pose[:3], target[:3], 32)
                if np.min(self.state.ring.signed_distance(path)) < GRIPPER_CLEARANCE_M:
                    self._notify("refused: the gripper would run into the ring; move the ring first")
                else:
                    self.state.gripper_target = target
            return self.state.gripper_target[2] * 100.0

    def set_gripper_pitch_deg(self, value) -> float:
        with self._lock:
            v = self._accept(params.GRIPPER_PITCH_DEG, value)
            if v is not None and not self._locked():
                self.state.gripper_target[3] = GRASP_PITCH_RAD + math.radians(v)
            return hand_pitch_deg(self.state.gripper_target[3])

    def follow_gripper(self, pose) -> None:
        """Drive the gripper towards ``pose`` (x, y, z, pitch; the arm's TCP) at the follow speed,
        or, with None, go back to the sliders' speed. The bridge has already checked the arm's path
        against the ring, so no clearance check here."""
        with self._lock:
            if pose is None:
                self.state.following = False
                return
            pose = np.asarray(pose, dtype=float)
            if pose.shape != (4,) or not np.all(np.isfinite(pose)):
                return
            self.state.gripper_target = pose.copy()
            self.state.following = True

    # ---- time --------------------------------------------------------------------------------
    def step(self) -> Snapshot:
        """Advance one frame (1/60 s) with the gripper moving towards its target; reset on divergence."""
        with self._lock:
            t0 = time.perf_counter()
            s = self.state
            dt = self.sim.timing.frame_dt_s
            start = s.gripper_pose.copy()
            preview = self._preview
            if preview is not None:
                end = preview.next_pose()
            else:
                end = start.copy()
                speed, turn = self.config.gripper_speed_m_per_s, self.config.gripper_turn_rate_rad_per_s
                if s.following:
                    speed, turn = self.config.follow_speed_m_per_s, self.config.follow_turn_rate_rad_per_s
                end[:3] = _approach(start[:3], s.gripper_target[:3], speed * dt)
                end[3:] = _approach(start[3:], s.gripper_target[3:], turn * dt)
            s.gripper_pose = end
            try:
                result = self.sim.simulate(np.stack([start, end]))
                s.positions_m = result.positions_m[0]
                if self._run_max_stretch is not None:
                    self._run_max_stretch = max(self._run_max_stretch, float(result.max_stretch_ratio[0]))
                if preview is not None:
                    if preview.frame <= preview.trajectory_frames:  # the linger is not the primitive's
                        preview.max_stretch = max(preview.max_stretch, float(result.max_stretch_ratio[0]))
                        preview.end_positions_m = s.positions_m.copy()
                    if preview.done:
                        self._end_preview(self._preview_outcome(preview))
            except SimulationDiverged:
                s.resets += 1
                self._notify(
                    f"the simulation diverged with {s.preset} (EI {s.material.bend_stiffness_nm2:.2g} "
                    "N m^2); the rope was reset to hang from the gripper"
                )
                if preview is not None:
                    self._end_preview("preview diverged")
                else:
                    self._restart_rope()
            s.frame += 1
            self.step_seconds = time.perf_counter() - t0
            return self.snapshot()

    def snapshot(self) -> Snapshot:
        with self._lock:
            s = self.state
            return Snapshot(
                s.positions_m.copy(),
                s.gripper_pose.copy(),
                s.ring,
                s.ring_version,
                s.material.radius_m,
                s.grasp_index,
                s.frame,
            )

    # ---- preview -----------------------------------------------------------------------------
    def play_preview(
        self, trajectory_m, grasp_index: int, rope_m, on_done: Callable[[str], None] | None = None
    ) -> bool:
        """Play a primitive in the live simulation: the rope is put on the table (``rope_m``, (n, 3)),
        particle ``grasp_index`` clamped, and the gripper follows ``trajectory_m`` ((F + 1, 4) poses
        at frame boundaries) one frame per frame, so in real time; then it lingers
        ``config.preview_linger_s`` and the rope hangs from the gripper again as before.
        ``on_done(text)`` gets the outcome (eq. (3)'s success test). False, with a notice, if refused."""
        with self._lock:
            poses = np.asarray(trajectory_m, dtype=float)
            rope = np.asarray(rope_m, dtype=float)
            n = self.config.num_particles
            if self._preview is not None:
                self._notify("refused: a preview is already playing")
                return False
            if self._locked():
                return False
            if (
                poses.ndim != 2
                or poses.shape[1] != 4
                or len(poses) < 2
                or rope.shape != (n, 3)
                or not 0 <= int(grasp_index) < n
                or not (np.all(np.isfinite(poses)) and np.all(np.isfinite(rope)))
            ):
                self._notify(
                    f"refused: a preview needs (F + 1, 4) poses, an ({n}, 3) rope and a particle in "
                    f"[0, {n - 1}]; got {poses.shape}, {rope.shape}, {grasp_index}"
                )
                return False
            linger = int(round(self.config.preview_linger_s / self.sim.timing.frame_dt_s))
            self._preview = _Preview(
                np.concatenate([poses, np.repeat(poses[-1:], linger, axis=0)]),
                len(poses) - 1,
                self.state.gripper_pose.copy(),
                on_done,
            )
            self.sim.set_grasp(int(grasp_index), True)
            self.sim.set_positions(rope)
            s = self.state
            s.grasp_index = int(grasp_index)
            s.gripper_pose = poses[0].copy()
            s.positions_m = rope.copy()
            s.previewing = True
            return True

    def _preview_outcome(self, preview: _Preview) -> str:
        s = self.state
        m = ring_metrics(preview.end_positions_m, s.ring, preview.max_stretch)
        return (
            f"preview: {'inserted' if m['success'] else 'not inserted'}, average distance {m['avg_distance_cm']:.1f} cm"
        )

    def _end_preview(self, outcome: str) -> None:
        """Back to the normal view: the configured particle held at the pose before the preview."""
        preview, self._preview = self._preview, None
        s = self.state
        s.previewing = False
        s.grasp_index = self.config.grasp_index
        s.gripper_pose = preview.return_pose
        self.sim.set_grasp(self.config.grasp_index, True)
        self._restart_rope()
        if preview.on_done is not None:
            preview.on_done(outcome)

    def _restart_rope(self) -> None:
        """A straight rope along the gripper's tangent, settled under extra drag so it starts hanging."""
        s = self.state
        cfg = self.config
        direction = tangent(s.gripper_pose[3])
        start = s.gripper_pose[:3] - cfg.grasp_index * cfg.segment_length_m * direction
        self.sim.set_positions(straight_rope(start, direction, cfg.num_particles, cfg.segment_length_m))
        calm = dataclasses.replace(s.material, damping_per_s=cfg.settle_damping_per_s)
        self.sim.set_material(calm, cfg.segment_length_m)
        frames = int(round(cfg.settle_s / self.sim.timing.frame_dt_s))
        try:
            s.positions_m = self.sim.simulate(np.repeat(s.gripper_pose[None], frames + 1, axis=0)).positions_m[0]
        except SimulationDiverged:
            # Even the calm settle blew up: show the straight rope and let the next frame try again.
            self.sim.set_positions(straight_rope(start, direction, cfg.num_particles, cfg.segment_length_m))
            s.positions_m = self.sim.positions()[0]
        finally:
            self.sim.set_material(s.material, cfg.segment_length_m)


@dataclasses.dataclass
class _Preview:
    """A primitive being played: its poses (the trajectory, then the linger), where the trajectory
    ends, and where the gripper returns afterwards."""

    poses: np.ndarray
    trajectory_frames: int
    return_pose: np.ndarray
    on_done: Callable[[str], None] | None
    frame: int = 0
    max_stretch: float = 1.0
    end_positions_m: np.ndarray | None = None

    def next_pose(self) -> np.ndarray:
        self.frame += 1
        return self.poses[min(self.frame, len(self.poses) - 1)].copy()

    @property
    def done(self) -> bool:
        return self.frame >= len(self.poses) - 1


def _approach(current: np.ndarray, target: np.ndarray, max_step: float) -> np.ndarray:
    """Move ``current`` towards ``target`` by at most ``max_step`` (Euclidean)."""
    delta = target - current
    dist = float(np.linalg.norm(delta))
    return target.copy() if dist <= max_step else current + delta * (max_step / dist)
