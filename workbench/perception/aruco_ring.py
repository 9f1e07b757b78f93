"""Ring pose (centre, insertion angle) from the ArUco markers of its mounting board.

Imports numpy and cv2 (``cv2.aruco``). The marker layout relative to the ring is documented in
``ARUCO_RING.md`` next to this file and defined by ``RingMarkerLayout``; the ring frame is
``sim.ring.Ring.world_from_ring``'s: z = the insertion direction a, x = the insertion plane's
normal (world +y), y = z x x, origin at the ring centre.

All detected layout markers are solved together (``cv2.solvePnP`` IPPE on their 4N coplanar
corners, refined by Levenberg-Marquardt), which is far more precise than one marker's pose.

Corner refinement: OpenCV's AprilTag refinement (edge-line fits), run only on the box around the
markers a fast unrefined pass found. The default sub-pixel
(``cornerSubPix``) refinement pulls blurred convex corners inwards, so the markers look smaller
and the ring farther away: +0.5 mm of depth bias at 1 px of blur on the tuning frames, growing
with blur. The AprilTag refinement returns corners with pixel (0, 0)'s *corner* at the origin
(measured: +0.5 px in u and v against OpenCV's pixel-centre convention), so 0.5 px is subtracted.
"""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np

from sim.ring import angle_of_direction
from workbench.perception.camera import Camera


@dataclasses.dataclass(frozen=True)
class RingMarkerLayout:
    """Markers on a flat board fixed to the ring (see ARUCO_RING.md for the drawing)."""

    dictionary: int = cv2.aruco.DICT_4X4_50
    """``cv2.aruco`` predefined dictionary."""
    marker_ids: tuple[int, int, int, int] = (0, 1, 2, 3)
    """Ids at ring-frame (z, y) = (-o, +o), (+o, +o), (+o, -o), (-o, -o), o = ``marker_offset_m``."""
    marker_side_m: float = 0.025
    """Side of each black marker square (its outer border) [m]."""
    marker_offset_m: float = 0.07
    """Distance of each marker centre from the ring axis along ring z and ring y [m]."""
    board_offset_m: float = 0.045
    """The board plane is ring x = +board_offset_m (behind the ring, seen from world -y) [m]."""
    board_side_m: float = 0.175
    """Side of the square white board, centred on the ring axis [m] (drawing only)."""

    def marker_centres_zy(self) -> dict[int, tuple[float, float]]:
        o = self.marker_offset_m
        return dict(zip(self.marker_ids, ((-o, o), (o, o), (o, -o), (-o, -o))))

    def corners_ring(self, marker_id: int) -> np.ndarray:
        """(4, 3) corners of marker ``marker_id`` in the ring frame [m], in OpenCV's order (top-left,
        top-right, bottom-right, bottom-left of the marker image as printed). The printed image's
        right is ring +z, its up is ring +y, and it faces ring -x (towards the camera)."""
        cz, cy = self.marker_centres_zy()[marker_id]
        h = self.marker_side_m / 2
        zy = np.array([(-h, h), (h, h), (h, -h), (-h, -h)]) + (cz, cy)
        return np.stack([np.full(4, self.board_offset_m), zy[:, 1], zy[:, 0]], axis=1)

    def board_image(self, px_per_m: float = 4000.0) -> np.ndarray:
        """Grey image (uint8) of the board as printed, seen from the front: column = ring z,
        row = -ring y, origin at the top-left corner of the board."""
        side = int(round(self.board_side_m * px_per_m))
        board = np.full((side, side), 255, np.uint8)
        dictionary = cv2.aruco.getPredefinedDictionary(self.dictionary)
        m = int(round(self.marker_side_m * px_per_m))
        for marker_id, (cz, cy) in self.marker_centres_zy().items():
            img = cv2.aruco.generateImageMarker(dictionary, marker_id, m)
            c0 = int(round((cz + self.board_side_m / 2) * px_per_m - m / 2))
            r0 = int(round((self.board_side_m / 2 - cy) * px_per_m - m / 2))
            board[r0 : r0 + m, c0 : c0 + m] = img
        return board


APRILTAG_CORNER_OFFSET_PX = 0.5
"""What AprilTag-refined corners are shifted by against the pixel-centre convention [px]."""


@dataclasses.dataclass
class RingPose:
    """Ring pose in the world frame, as ``sim.ring.Ring`` takes it."""

    centre_m: np.ndarray
    """(3,) ring centre [m]."""
    angle_rad: float
    """Insertion direction below horizontal [rad] (``sim.ring`` convention), in (-pi, pi]."""
    T_world_ring: np.ndarray
    """(4, 4) full pose of the ring frame."""
    marker_ids: list[int]
    """Layout markers that were detected and used."""
    reprojection_px: float
    """RMS reprojection error of the used corners [px]."""

    def as_dict(self) -> dict:
        return {
            "centre_m": [round(float(v), 5) for v in self.centre_m],
            "angle_rad": round(self.angle_rad, 5),
            "angle_deg": round(math.degrees(self.angle_rad), 3),
            "marker_ids": self.marker_ids,
            "reprojection_px": round(self.reprojection_px, 3),
        }


def _detector(layout: RingMarkerLayout, refinement: int) -> cv2.aruco.ArucoDetector:
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = refinement
    # read the bits from 8 px per cell, ignoring 30 % of each cell's margin: decodes blurred
    # markers of about 5 px per cell that the defaults (4 px, 13 %) miss
    params.perspectiveRemovePixelPerCell = 8
    params.perspectiveRemoveIgnoredMarginPerCell = 0.3
    return cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(layout.dictionary), params)


def make_detector(layout: RingMarkerLayout) -> tuple[cv2.aruco.ArucoDetector, cv2.aruco.ArucoDetector]:
    """(coarse, fine) ArUco detectors: unrefined corners over the whole frame, then AprilTag
    refinement inside the markers' box only (it costs about 40x more per pixel)."""
    return (_detector(layout, cv2.aruco.CORNER_REFINE_NONE), _detector(layout, cv2.aruco.CORNER_REFINE_APRILTAG))


def _layout_corners(corners, ids, layout: RingMarkerLayout) -> dict[int, np.ndarray]:
    """{marker id: (4, 2) corners} of the layout's markers among the detections (first of each id)."""
    found = {}
    for c, marker_id in zip(corners, [] if ids is None else ids.ravel()):
        if int(marker_id) in layout.marker_ids and int(marker_id) not in found:
            found[int(marker_id)] = c.reshape(4, 2).astype(np.float64)
    return found


def estimate_ring_pose(
    image_bgr: np.ndarray, camera: Camera, layout: RingMarkerLayout = RingMarkerLayout(), detector: tuple | None = None
) -> RingPose | None:
    """The ring's pose from the layout's markers in the frame, or None if none of them is seen."""
    gray = cv2.cvtColor(image_bgr, cv2.COLOR_BGR2GRAY) if image_bgr.ndim == 3 else image_bgr
    coarse, fine = detector or make_detector(layout)
    found = _layout_corners(*coarse.detectMarkers(gray)[:2], layout)
    if not found:
        return None
    pts = np.concatenate(list(found.values()))
    side = float(np.mean([np.linalg.norm(c[0] - c[2]) for c in found.values()])) / np.sqrt(2)
    lo = np.maximum(np.floor(pts.min(axis=0) - side - 10), 0).astype(int)
    hi = np.minimum(np.ceil(pts.max(axis=0) + side + 10), [gray.shape[1], gray.shape[0]]).astype(int)
    refined = _layout_corners(*fine.detectMarkers(np.ascontiguousarray(gray[lo[1] : hi[1], lo[0] : hi[0]]))[:2], layout)
    # refined markers replace their coarse detections; a marker only the coarse pass found keeps it
    found.update({k: c + lo - APRILTAG_CORNER_OFFSET_PX for k, c in refined.items()})
    used = sorted(found)
    obj_pts = np.concatenate([layout.corners_ring(k) for k in used])
    img_pts = np.concatenate([found[k] for k in used])
    ok, rvec, tvec = cv2.solvePnP(obj_pts, img_pts, camera.K, camera.dist, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        return None
    rvec, tvec = cv2.solvePnPRefineLM(obj_pts, img_pts, camera.K, camera.dist, rvec, tvec)
    reproj, _ = cv2.projectPoints(obj_pts, rvec, tvec, camera.K, camera.dist)
    rms = float(np.sqrt(np.mean(np.sum((reproj.reshape(-1, 2) - img_pts) ** 2, axis=1))))
    T_camera_ring = np.eye(4)
    T_camera_ring[:3, :3], T_camera_ring[:3, 3] = cv2.Rodrigues(rvec)[0], tvec.ravel()
    T_world_ring = camera.T_world_camera @ T_camera_ring
    axis = T_world_ring[:3, 2]
    return RingPose(T_world_ring[:3, 3].copy(), angle_of_direction(axis), T_world_ring, used, rms)
