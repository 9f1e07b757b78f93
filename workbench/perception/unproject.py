"""Rays through rope pixels onto the gripper plane, and resampling the centre line every 1.2 cm.

Imports numpy, cv2 (through the camera) and sim.flexibility (eq. (1)'s plane frame); no torch.

The gripper plane is the vertical plane of the predefined grasp pose in which the held rope hangs
(the paper's "plane positioned at x = 0.35 m"; ``sim.statics`` uses the world x-z plane with the
grasp at ``(0, 0, 1)`` m). Plane coordinates are those of eq. (1) (``sim.flexibility``):
``x = (normal x up) . (p - origin)`` along the clamp, ``z = up . (p - origin)`` with world z up.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from sim.flexibility import UP, project_to_gripper_plane
from sim.materials import SEGMENT_LENGTH_M
from workbench.perception.camera import Camera, open_storage
from workbench.perception.errors import GripperPlaneBehindCamera, RopeTooShort

PARTICLE_SPACING_M = SEGMENT_LENGTH_M
"""Resampling interval along the rope [m]: the estimators' 1.2 cm segments."""


@dataclasses.dataclass(frozen=True)
class GripperPlane:
    """Grasp point and the normal of the vertical plane the held rope hangs in (world frame)."""

    origin_m: tuple[float, float, float] = (0.0, 0.0, 1.0)
    """Grasped point [m] (the clamp of ``sim.statics.HangSpec``)."""
    normal: tuple[float, float, float] = (0.0, 1.0, 0.0)
    """Horizontal unit normal of the plane; the long side of the rope hangs along normal x up."""

    def __post_init__(self):
        n = np.asarray(self.normal, dtype=float)
        if n.shape != (3,) or abs(n[2]) > 1e-6 or np.linalg.norm(n) < 1e-9:
            raise ValueError(f"gripper plane normal must be a horizontal 3-vector, got {self.normal!r}")
        object.__setattr__(self, "normal", tuple(float(v) for v in n / np.linalg.norm(n)))
        object.__setattr__(self, "origin_m", tuple(float(v) for v in self.origin_m))

    @property
    def x_axis(self) -> np.ndarray:
        """(3,) world direction of plane x (along the clamp, towards the long side of the rope)."""
        return np.cross(self.normal, UP)

    def to_plane(self, points_world_m) -> np.ndarray:
        """World points (n, 3) [m] -> plane [x, z] (n, 2) [m], origin at the grasp (eq. (1))."""
        return project_to_gripper_plane(
            np.asarray(points_world_m, float)[None], self.normal, np.asarray(self.origin_m)[None]
        )[0]

    def to_world(self, points_plane_m) -> np.ndarray:
        """Plane [x, z] (n, 2) [m] -> world points (n, 3) [m] on the plane."""
        q = np.asarray(points_plane_m, dtype=float)
        return np.asarray(self.origin_m) + q[:, :1] * self.x_axis + q[:, 1:2] * UP

    @classmethod
    def from_file(cls, path) -> GripperPlane:
        """Read optional ``gripper_origin_m`` / ``gripper_normal`` (1x3) from a FileStorage file;
        missing nodes keep the defaults."""
        fs = open_storage(path)
        try:
            values = {}
            for node_name, field in (("gripper_origin_m", "origin_m"), ("gripper_normal", "normal")):
                node = fs.getNode(node_name)
                if not (node.empty() or node.isNone()):
                    m = node.mat()
                    if m is None or m.size != 3:
                        raise ValueError(f"calibration file {path}: {node_name} must be a 1x3 matrix")
                    values[field] = tuple(m.ravel())
        finally:
            fs.release()
        return cls(**values)


def check_plane_in_front(camera: Camera, plane: GripperPlane) -> None:
    """Raise GripperPlaneBehindCamera unless the grasp point is in front of the camera."""
    z = camera.to_camera(np.asarray(plane.origin_m)[None])[0, 2]
    if z <= 0:
        raise GripperPlaneBehindCamera(
            f"the gripper plane's grasp point {plane.origin_m} m is {-z:.3f} m behind the camera; check the "
            "extrinsics: T_world_camera is the camera pose (camera -> world), cv2.solvePnP gives the inverse "
            "T_camera_world"
        )


def unproject_to_plane(camera: Camera, uv_px, plane: GripperPlane) -> np.ndarray:
    """Intersect the rays through pixels (n, 2) [px] with the gripper plane; world points (n, 3) [m].

    Raises GripperPlaneBehindCamera if a ray meets the plane behind the camera or runs parallel to it.
    """
    check_plane_in_front(camera, plane)
    d = camera.pixel_rays(uv_px)
    o = camera.position_m
    n = np.asarray(plane.normal)
    denom = d @ n
    with np.errstate(divide="ignore", invalid="ignore"):
        t = ((np.asarray(plane.origin_m) - o) @ n) / denom
    bad = ~(np.isfinite(t) & (t > 0)) | (np.abs(denom) < 1e-6)
    if bad.any():
        raise GripperPlaneBehindCamera(
            f"{int(bad.sum())} of {len(t)} rope pixels' rays meet the gripper plane (normal {plane.normal}) behind "
            "the camera or not at all; the camera must look at the plane's front: check the extrinsics and the "
            "gripper_normal in the calibration file"
        )
    return o + t[:, None] * d


def resample_polyline(points_m, spacing_m: float, count: int, tolerance_m: float = 0.0) -> np.ndarray:
    """Points every ``spacing_m`` of arc length from the polyline's start: (count, dim) [m].

    A polyline up to ``tolerance_m`` shorter than (count - 1) spacings is extended straight along
    its last segment; a shorter one raises RopeTooShort.
    """
    p = np.asarray(points_m, dtype=float)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    need = spacing_m * (count - 1)
    if need - tolerance_m <= s[-1] < need:
        last = (p[-1] - p[-2]) / max(s[-1] - s[-2], 1e-12)
        p = np.vstack([p, p[-1] + (need - s[-1]) * last])
        s = np.append(s, need)
    if s[-1] < need - 1e-9:
        raise RopeTooShort(
            f"the visible rope is {100 * s[-1]:.1f} cm long from the grasp but the estimator needs "
            f"{100 * need:.1f} cm ({count} particles at {100 * spacing_m:.1f} cm); make sure the whole "
            "rope is in view and not occluded"
        )
    targets = spacing_m * np.arange(count)
    return np.stack([np.interp(targets, s, p[:, k]) for k in range(p.shape[1])], axis=1)
