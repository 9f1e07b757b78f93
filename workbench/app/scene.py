"""The 3D scene: rope (tube + particles), ring, table and gripper, updated in place every frame;
the policy's suggestion (``SuggestionMarkers``) and the rope and ring seen by the camera (``ImageRope``).

Handles are created once and their properties assigned afterwards (``handle.points = ...``), so a
frame sends a few small property updates instead of re-adding nodes. The ring mesh comes from
``Ring.mesh()``, the same geometry the simulator collides with.
"""

from __future__ import annotations

import math

import numpy as np

from sim.ring import Ring
from workbench.app.controller import Snapshot

ROPE_COLOR = (235, 120, 20)
PARTICLE_COLOR = (120, 50, 0)
HELD_PARTICLE_COLOR = (200, 20, 20)
RING_COLOR = (40, 90, 210)
TABLE_COLOR = (205, 190, 165)
GRIPPER_COLOR = (90, 90, 100)
MIN_DRAWN_DIAMETER_M = 0.006
"""Thin ropes (silk is 2 mm) are drawn at least this thick so they stay visible."""
TABLE_SIZE_M = (0.9, 0.5, 0.02)
TABLE_CENTRE_X_M = 0.05
ROBOT_TABLE_MARGIN_M = 0.15
"""With the arm drawn the table also reaches this far around its base, which the bridge's default
T_base_sim puts beside the insertion plane (sim (x, y) = (-0.1, 0.5)): the arm is mounted on the same
table top, z = 0."""
PARTICLE_SIZE_RATIO = 1.0
"""Particle marker size relative to the tube: as wide, so the tube shows between the beads."""
SUGGESTED_PARTICLE_COLOR = (20, 200, 60)
SUGGESTION_COLOR = (20, 170, 60)
SUGGESTION_END_COLOR = (150, 40, 200)
OBSERVED_ROPE_COLOR = (70, 70, 80)
SUGGESTION_MARKER_RADIUS_M = 0.008
IMAGE_ROPE_COLOR = (20, 185, 200)
"""The rope and ring found in a camera frame (Camera panel): cyan, unlike every simulated colour."""
IMAGE_PARTICLE_COLOR = (0, 90, 110)
IMAGE_RING_OPACITY = 0.45
IMAGE_ROPE_DIAMETER_M = 0.006


def pitch_quaternion(pitch_rad: float) -> tuple[float, float, float, float]:
    """wxyz of the drawn hand for a clamp pitch: +x onto the held line (cos p, 0, -sin p), palm
    (+z) on the upper side. A parallel gripper holds the line either way; the hand above it is
    the one the bridge plans (R_y(p) for cos p >= 0, as the live view's pitches; R_y(p) R_x(pi)
    for the task's, which are around ``sim.primitive.GRASP_PITCH_RAD`` = pi)."""
    c, s = math.cos(pitch_rad / 2), math.sin(pitch_rad / 2)
    if math.cos(pitch_rad) >= 0.0:
        return (c, 0.0, s, 0.0)
    return (0.0, c, 0.0, -s)  # (c, 0, s, 0) * (0, 1, 0, 0)


def robot_table_extent() -> tuple[np.ndarray, np.ndarray]:
    """Corners (x, y) of the table drawn with the arm: the task's table and the arm's base, placed by
    the bridge's default ``T_base_sim`` (``RobotLink`` and ``ArmScene`` use the same), plus a margin."""
    from workbench.bridge.frames import default_T_base_sim

    base_xy = np.linalg.inv(default_T_base_sim())[:2, 3]
    half = np.array(TABLE_SIZE_M[:2]) / 2
    task_lo, task_hi = np.array([TABLE_CENTRE_X_M, 0.0]) - half, np.array([TABLE_CENTRE_X_M, 0.0]) + half
    m = ROBOT_TABLE_MARGIN_M
    return np.minimum(task_lo, base_xy - m), np.maximum(task_hi, base_xy + m)


class RopeScene:
    """Owns the scene handles; ``update(snapshot)`` moves them to the latest frame."""

    def __init__(self, scene, snapshot: Snapshot, with_robot: bool = False):
        scene.set_up_direction("+z")
        size, centre_x = TABLE_SIZE_M, TABLE_CENTRE_X_M
        centre_y = 0.0
        if with_robot:
            lo, hi = robot_table_extent()
            size = (hi[0] - lo[0], hi[1] - lo[1], TABLE_SIZE_M[2])
            centre_x, centre_y = (hi + lo) / 2
        # No shadows on the table: under SwiftShader they render as streaks of shadow acne.
        scene.add_box(
            "/table",
            color=TABLE_COLOR,
            dimensions=size,
            receive_shadow=False,
            position=(centre_x, centre_y, -size[2] / 2),
        )
        scene.add_grid(
            "/table/grid",
            width=size[0],
            height=size[1],
            cell_size=0.05,
            section_size=0.25,
            shadow_opacity=0.0,
            position=(0.0, 0.0, TABLE_SIZE_M[2] / 2 + 1e-3),
        )
        ring_mesh = snapshot.ring.mesh()
        self._ring = scene.add_mesh_simple(
            "/ring",
            vertices=ring_mesh.vertices.astype(np.float32),
            faces=ring_mesh.faces.astype(np.uint32),
            color=RING_COLOR,
        )
        self._ring_version = snapshot.ring_version
        p = snapshot.positions_m.astype(np.float32)
        self._tube = scene.add_spline_catmull_rom(
            "/rope/tube", points=p, color=ROPE_COLOR, thickness=self._diameter(snapshot), segments=4 * len(p)
        )
        self._particles = scene.add_point_cloud(
            "/rope/particles",
            points=p,
            colors=self._colors(snapshot),
            point_size=PARTICLE_SIZE_RATIO * self._diameter(snapshot),
            point_shape="circle",
        )
        self._gripper = scene.add_frame(
            "/gripper",
            show_axes=False,
            position=tuple(snapshot.gripper_pose[:3]),
            wxyz=pitch_quaternion(snapshot.gripper_pose[3]),
        )
        # A parallel-jaw clamp: a palm above the rope and two fingers either side of it (y).
        scene.add_box("/gripper/palm", color=GRIPPER_COLOR, dimensions=(0.03, 0.05, 0.012), position=(0.0, 0.0, 0.028))
        for side in (-1, 1):
            scene.add_box(
                f"/gripper/finger_{'left' if side > 0 else 'right'}",
                color=GRIPPER_COLOR,
                dimensions=(0.02, 0.006, 0.03),
                position=(0.0, side * 0.012, 0.008),
            )
        self._radius = snapshot.rope_radius_m
        self._colour_key = (snapshot.grasp_index, None)
        self.suggested_index: int | None = None
        """A particle drawn in the suggestion's colour (the policy's grasp), or None."""

    def set_clamp_visible(self, visible: bool) -> None:
        """Show or hide the drawn clamp (hidden while the arm's hand holds the rope)."""
        if self._gripper.visible != visible:
            self._gripper.visible = visible

    @property
    def clamp_visible(self) -> bool:
        return bool(self._gripper.visible)

    @staticmethod
    def _diameter(snapshot: Snapshot) -> float:
        return max(2.0 * snapshot.rope_radius_m, MIN_DRAWN_DIAMETER_M)

    @staticmethod
    def _colors(snapshot: Snapshot, suggested_index: int | None = None) -> np.ndarray:
        colors = np.tile(np.array(PARTICLE_COLOR, dtype=np.uint8), (len(snapshot.positions_m), 1))
        if suggested_index is not None:
            colors[suggested_index] = SUGGESTED_PARTICLE_COLOR
        colors[snapshot.grasp_index] = HELD_PARTICLE_COLOR
        return colors

    def update(self, snapshot: Snapshot) -> None:
        """Move every handle to ``snapshot``; call inside ``server.atomic()`` so a frame lands at once."""
        p = snapshot.positions_m.astype(np.float32)
        self._tube.points = p
        self._particles.points = p
        key = (snapshot.grasp_index, self.suggested_index)
        if key != self._colour_key:
            self._colour_key = key
            self._particles.colors = self._colors(snapshot, self.suggested_index)
        self._gripper.position = tuple(snapshot.gripper_pose[:3])
        self._gripper.wxyz = pitch_quaternion(snapshot.gripper_pose[3])
        if snapshot.rope_radius_m != self._radius:
            self._radius = snapshot.rope_radius_m
            self._tube.thickness = self._diameter(snapshot)
            self._particles.point_size = PARTICLE_SIZE_RATIO * self._diameter(snapshot)
        if snapshot.ring_version != self._ring_version:
            self._ring_version = snapshot.ring_version
            mesh = snapshot.ring.mesh()
            self._ring.vertices = mesh.vertices.astype(np.float32)
            self._ring.faces = mesh.faces.astype(np.uint32)


class SuggestionMarkers:
    """The policy's suggestion in the scene, under ``/policy``: a sphere on the suggested grasp
    particle of the live rope, the start and end gripper poses (axes and a ghost palm), the gripper
    path, and the rope on the table that the policy observed."""

    def __init__(self, scene):
        self._scene = scene
        self._handles: list = []
        self.grasp_index: int | None = None
        self.marker = None

    def show(self, suggestion) -> None:
        """Draw ``suggestion`` (a ``workbench.app.policy.Suggestion``), replacing the last one; None clears."""
        for handle in self._handles:
            handle.remove()
        self._handles, self.marker, self.grasp_index = [], None, None
        if suggestion is None:
            return
        scene = self._scene
        self.grasp_index = suggestion.grasp_index
        self.marker = scene.add_icosphere(
            "/policy/grasp", radius=SUGGESTION_MARKER_RADIUS_M, color=SUGGESTED_PARTICLE_COLOR, opacity=0.6
        )
        self._handles.append(self.marker)
        for name, pose, colour in (
            ("start", suggestion.start_pose, SUGGESTION_COLOR),
            ("end", suggestion.end_pose, SUGGESTION_END_COLOR),
        ):
            frame = scene.add_frame(
                f"/policy/{name}",
                axes_length=0.04,
                axes_radius=0.002,
                position=tuple(pose[:3]),
                wxyz=pitch_quaternion(pose[3]),
            )
            scene.add_box(
                f"/policy/{name}/palm",
                color=colour,
                dimensions=(0.03, 0.05, 0.012),
                position=(0.0, 0.0, 0.028),
                opacity=0.5,
            )  # removed with its frame
            self._handles.append(frame)
        path = np.asarray(suggestion.trajectory, dtype=np.float32)[:, :3]
        self._handles.append(
            scene.add_line_segments(
                "/policy/path", np.stack([path[:-1], path[1:]], axis=1), SUGGESTION_COLOR, thickness=0.002
            )
        )
        self._handles.append(
            scene.add_spline_catmull_rom(
                "/policy/observed_rope",
                points=np.asarray(suggestion.rope_m, dtype=np.float32),
                color=OBSERVED_ROPE_COLOR,
                thickness=0.006,
            )
        )

    def update(self, snapshot: Snapshot) -> None:
        """Keep the grasp marker on its particle of the live rope."""
        if self.marker is not None:
            self.marker.position = tuple(snapshot.positions_m[self.grasp_index])


class ImageRope:
    """What the Camera panel perceived, under ``/camera`` in the viewer's world: the particles
    (p_10..p_40) as a tube and beads hanging from a small marker at the image's grasp point, and
    the ring the markers gave as a translucent mesh. Hidden until a frame was perceived, and again
    after a failed one."""

    def __init__(self, scene):
        dummy = np.zeros((2, 3), dtype=np.float32)
        dummy[1, 0] = 0.01
        self.tube = scene.add_spline_catmull_rom(
            "/camera/rope",
            points=dummy,
            color=IMAGE_ROPE_COLOR,
            thickness=IMAGE_ROPE_DIAMETER_M,
            segments=4 * 31,
            visible=False,
        )
        self.particles = scene.add_point_cloud(
            "/camera/particles",
            points=dummy,
            colors=IMAGE_PARTICLE_COLOR,
            point_size=IMAGE_ROPE_DIAMETER_M,
            point_shape="circle",
            precision="float32",
            visible=False,
        )  # sub-mm, as perceived
        self.grasp = scene.add_icosphere("/camera/grasp", radius=0.006, color=IMAGE_PARTICLE_COLOR, visible=False)
        mesh = Ring().mesh(sections=32)
        self.ring = scene.add_mesh_simple(
            "/camera/ring",
            vertices=mesh.vertices.astype(np.float32),
            faces=mesh.faces.astype(np.uint32),
            color=IMAGE_ROPE_COLOR,
            opacity=IMAGE_RING_OPACITY,
            visible=False,
        )

    def show(self, reading) -> None:
        """Draw ``reading`` (a ``workbench.app.camera.Reading``); a failed one hides everything."""
        ok = reading is not None and reading.ok
        if ok:
            p = reading.particles_scene_m.astype(np.float32)
            self.tube.points = p
            self.particles.points = p
            self.grasp.position = tuple(float(v) for v in reading.grasp_scene_m)
            if reading.ring_scene is not None:
                mesh = reading.ring_scene.mesh(sections=32)
                self.ring.vertices = mesh.vertices.astype(np.float32)
                self.ring.faces = mesh.faces.astype(np.uint32)
        for handle in (self.tube, self.particles, self.grasp):
            handle.visible = ok
        self.ring.visible = ok and reading.ring_scene is not None
