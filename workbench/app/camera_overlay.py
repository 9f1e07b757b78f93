"""The Camera folder's picture: the frame itself, with the perceived rope and the ring's markers
drawn over it (OpenCV), and the ring angle in the paper's theta.

Colours are the scene's: the perceived rope in the cyan of ``scene.IMAGE_ROPE_COLOR``, the grasp
point as its dark bead, the ArUco markers the ring layout uses outlined in blue with their ids, and
the ring's insertion direction at its ``paper_theta_rad`` as a red arrow from its centre. Imports cv2, numpy and the perception
package's camera and marker layout; no viser.
"""

from __future__ import annotations

import math

import numpy as np

MAX_WIDTH_PX = 480
"""The picture is downscaled to this width: every browser gets it at each new frame."""
ROPE_BGR = (200, 185, 20)
GRASP_BGR = (110, 90, 0)
MARKER_BGR = (210, 90, 40)
ARROW_BGR = (40, 40, 230)
ARROW_M = 0.06
"""Length of the drawn insertion direction [m]."""


def paper_theta_rad(angle_rad: float) -> float:
    """The ring angle theta as the Ring slider gives it (``sim.ring``): a ring is the same solid
    whichever way its axis points, so theta and theta +- pi are one ring; the representative in
    [-45, 135) degrees is the one the slider's range [0, 135] degrees belongs to. A camera finds
    the markers' axis, which may point either way (173.1 degrees is the ring at -6.9 degrees)."""
    return (float(angle_rad) + math.pi / 4) % math.pi - math.pi / 4


def overlay(image_bgr: np.ndarray, perception=None, camera=None, error: str | None = None) -> np.ndarray:
    """An RGB copy of ``image_bgr`` (at most ``MAX_WIDTH_PX`` wide) with ``perception``'s centre
    line, grasp point and the ring's markers drawn on it, or ``error`` written over it."""
    import cv2

    from workbench.perception.aruco_ring import RingMarkerLayout, make_detector

    img = np.ascontiguousarray(image_bgr.copy())
    thick = max(2, round(img.shape[1] / 320))
    if perception is not None:
        line = np.asarray(perception.centre_line_px, dtype=np.float64)
        if len(line) >= 2:
            cv2.polylines(img, [np.round(line).astype(np.int32)], False, ROPE_BGR, thick, cv2.LINE_AA)
            cv2.circle(img, tuple(int(v) for v in np.round(line[0])), 3 * thick, GRASP_BGR, -1, cv2.LINE_AA)
        gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        layout = RingMarkerLayout()
        corners, ids = make_detector(layout)[0].detectMarkers(gray)[:2]
        if ids is not None:
            keep = [i for i, m in enumerate(ids.ravel()) if int(m) in layout.marker_ids]
            if keep:
                cv2.aruco.drawDetectedMarkers(img, [corners[i] for i in keep], ids[keep], MARKER_BGR)
        ring = perception.ring_pose
        if ring is not None and camera is not None:
            centre = np.asarray(ring.centre_m, dtype=float)
            axis = np.asarray(ring.T_world_ring, dtype=float)[:3, 2]
            if abs(paper_theta_rad(ring.angle_rad) - ring.angle_rad) > 1.0:  # theta's way along the axis
                axis = -axis
            tip = centre + ARROW_M * axis
            px = np.asarray(camera.project(np.stack([centre, tip])), dtype=float).reshape(-1, 2)
            if np.all(np.isfinite(px)):
                a, b = (tuple(int(v) for v in np.round(p)) for p in px)
                cv2.arrowedLine(img, a, b, ARROW_BGR, thick, cv2.LINE_AA, tipLength=0.25)
    scale = min(1.0, MAX_WIDTH_PX / img.shape[1])
    if scale < 1.0:
        img = cv2.resize(img, (round(img.shape[1] * scale), round(img.shape[0] * scale)), interpolation=cv2.INTER_AREA)
    if error:
        cv2.rectangle(img, (0, 0), (img.shape[1], 26), (30, 30, 30), -1)
        cv2.putText(img, error[:70], (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (80, 80, 255), 1, cv2.LINE_AA)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
