"""Each stage on its own: segmentation, centre line, unprojection and resampling, ArUco ring pose."""

from __future__ import annotations

import math
import pathlib

import cv2
import numpy as np
import pytest

from workbench.perception.aruco_ring import RingMarkerLayout, estimate_ring_pose
from workbench.perception.camera import Camera, look_at
from workbench.perception.centreline import centre_line, regions
from workbench.perception.errors import GripperPlaneBehindCamera, RopeTooShort
from workbench.perception.pipeline import load_frames
from workbench.perception.segment import SegmentConfig, segment_rope
from workbench.perception.unproject import GripperPlane, resample_polyline, unproject_to_plane

STATIC = pathlib.Path(__file__).resolve().parents[1] / "static" / "perception"


@pytest.fixture(scope="module")
def frames():
    return load_frames(STATIC)


def _rope_pixels(frame) -> np.ndarray:
    """Projected true centre line of the rope's long side, densely sampled [px]."""
    p = np.asarray(frame.truth["particles_world_m"])[frame.truth["grasp_index"] + 2 :]
    dense = np.concatenate([np.linspace(a, b, 6, endpoint=False) for a, b in zip(p[:-1], p[1:])])
    return frame.camera.project(dense)


@pytest.mark.parametrize("method", ["color", "background"])
def test_segmentation_covers_the_rope_and_little_else(frames, method):
    for frame in frames:
        mask = segment_rope(frame.image_bgr, SegmentConfig(method=method), frame.background_bgr)
        uv = np.rint(_rope_pixels(frame)).astype(int)
        assert mask[uv[:, 1], uv[:, 0]].mean() > 0.97, frame.path.name  # the centre line is rope
        # the mask is about as large as the rope's silhouette: no ring, board, gripper or wall
        radius_px = frame.truth["appearance"]["rope_radius_m"] * frame.camera.K[0, 0] / 0.68
        silhouette = 2 * radius_px * 0.47 * frame.camera.K[0, 0] / 0.68  # 47 cm of rope (tail included)
        assert 0.5 * silhouette < (mask > 0).sum() < 1.6 * silhouette, frame.path.name


def test_a_blurred_difference_finds_a_rope_barely_lighter_than_the_wall():
    """The trial cell's grey wire rope: 17 grey levels above a grey wall, sensor noise 5 levels per
    frame. Unblurred, a threshold above the noise misses most of it; blurred by 1 px, a threshold of
    10 takes the rope and no wall."""
    rng = np.random.default_rng(0)
    wall = np.full((120, 160, 3), 88.0)
    rope = wall.copy()
    cv2.line(rope, (10, 60), (150, 40), (105, 105, 105), 3)
    rope = cv2.GaussianBlur(rope, (0, 0), 0.8)  # the lens
    frame, empty = ((x + rng.normal(0.0, 5.0, x.shape)).clip(0, 255).astype(np.uint8) for x in (rope, wall))
    on = np.zeros((120, 160), np.uint8)
    cv2.line(on, (10, 60), (150, 40), 255, 1)
    near = cv2.dilate(cv2.line(np.zeros((120, 160), np.uint8), (10, 60), (150, 40), 255, 3), np.ones((9, 9), np.uint8))
    plain = segment_rope(
        frame, SegmentConfig(method="background", difference_threshold=20, open_px=0, close_px=0), empty
    )
    blurred = segment_rope(
        frame,
        SegmentConfig(method="background", difference_threshold=10, difference_blur_px=1.0, open_px=0, close_px=0),
        empty,
    )
    assert (plain[on > 0] > 0).mean() < 0.7  # 0.61 with this noise
    assert (blurred[on > 0] > 0).mean() > 0.9
    stray_plain, stray_blurred = ((m[near == 0] > 0).sum() for m in (plain, blurred))
    assert stray_blurred <= 5 and stray_plain > 20 * max(stray_blurred, 1)  # wall pixels taken for rope
    with pytest.raises(ValueError, match="difference_blur_px"):
        SegmentConfig(method="background", difference_blur_px=-1.0)


def test_segmentation_rejects_bad_settings():
    image = np.zeros((8, 8, 3), np.uint8)
    with pytest.raises(ValueError, match="method"):
        SegmentConfig(method="sam")
    with pytest.raises(ValueError, match="saturation_range"):
        SegmentConfig(saturation_range=(200, 100))
    with pytest.raises(ValueError, match="background frame"):
        segment_rope(image, SegmentConfig(method="background"))
    with pytest.raises(ValueError, match="BGR uint8"):
        segment_rope(image[..., 0])
    # a hue range that excludes the rope's colour finds nothing: the setting is really used
    red = np.zeros((20, 20, 3), np.uint8)
    red[..., 2] = 200
    assert segment_rope(red, SegmentConfig(open_px=0)).all()
    assert not segment_rope(red, SegmentConfig(hue_range=(40, 80), open_px=0)).any()
    assert segment_rope(red, SegmentConfig(hue_range=(170, 10), open_px=0)).all()  # wraps through red


def _drawn_arc(radius_px=6):
    """A mask of a thick quarter circle (centre (100, 100), radius 300 px) and its true centre line."""
    phi = np.linspace(0, np.pi / 2, 400)
    line = np.stack([100 + 300 * np.sin(phi), 100 + 300 * (1 - np.cos(phi))], axis=1)
    mask = np.zeros((520, 520), np.uint8)
    cv2.polylines(mask, [np.rint(line * 16).astype(np.int32)], False, 255, 2 * radius_px + 1, cv2.LINE_8, shift=4)
    return mask, line


def test_centre_line_follows_a_drawn_rope_from_the_chosen_end():
    mask, truth = _drawn_arc()
    region = regions(mask, 100)[0]
    line = centre_line(region, start_uv=(95, 100))
    # the drawn line has round caps: the centre line starts at the mask's edge, on the tangent
    extended = np.vstack([np.stack([np.linspace(92, 100, 17), np.full(17, 100.0)], axis=1), truth])
    gap = np.min(np.linalg.norm(line.points_uv[:, None] - extended[None], axis=2), axis=1)
    assert gap.mean() < 0.35 and gap.max() < 1.0  # sub-pixel on a rasterised (8-connected) drawing
    assert line.points_uv[0, 0] < truth[0, 0] - 3  # starts at the chosen end's edge...
    assert np.linalg.norm(line.points_uv[-1] - truth[-1]) < 3.0  # ...ends at the far one, cap removed
    length = np.linalg.norm(np.diff(line.points_uv, axis=0), axis=1).sum()
    assert abs(length - 300 * np.pi / 2) < 0.01 * 300 * np.pi / 2  # smoothing removes the jitter's excess
    assert line.fork_fraction == 0.0
    reverse = centre_line(region, start_uv=(400, 400))
    assert np.linalg.norm(reverse.points_uv[0] - truth[-1]) < 3.0


def test_centre_line_reports_a_fork_where_two_ropes_touch():
    mask, truth = _drawn_arc()
    cv2.line(mask, (250, 60), (250, 500), 255, 13)  # a second rope crossing the first
    line = centre_line(regions(mask, 100)[0], start_uv=(95, 100))
    assert line.fork_fraction > 0.12


def test_regions_drop_small_clutter_and_flag_the_border():
    mask = np.zeros((100, 100), np.uint8)
    mask[10:13, 10:13] = 255
    mask[40:60, 0:30] = 255
    found = regions(mask, 20)
    assert len(found) == 1 and found[0].area_px == 600 and found[0].touches_border


def test_unprojection_lands_projected_points_back_on_the_plane(frames):
    camera, plane = frames[0].camera, GripperPlane()
    truth = np.asarray(frames[0].truth["particles_world_m"])
    back = unproject_to_plane(camera, camera.project(truth), plane)
    np.testing.assert_allclose(back, truth, atol=1e-6)
    np.testing.assert_allclose(plane.to_world(plane.to_plane(truth)), truth, atol=1e-12)


def test_plane_behind_the_camera_is_an_error(frames):
    cam = frames[0].camera
    eye = cam.position_m
    away = Camera(cam.K, cam.dist, cam.width, cam.height, look_at(eye, eye + (eye - (0.27, 0.0, 0.84))))
    with pytest.raises(GripperPlaneBehindCamera, match="behind the camera"):
        unproject_to_plane(away, [[640.0, 360.0]], GripperPlane())
    # grasp in front, but a ray that runs away from the plane (above the horizon of a tilted camera)
    tilted = Camera(cam.K, cam.dist, cam.width, cam.height, look_at((0.0, -0.3, 1.0), (0.0, 0.0, 1.25)))
    with pytest.raises(GripperPlaneBehindCamera):
        unproject_to_plane(tilted, [[640.0, 0.0], [640.0, 360.0]], GripperPlane(normal=(1.0, 0.0, 0.0)))


def test_resampling_is_every_1_2_cm_of_arc_and_refuses_short_ropes():
    phi = np.linspace(0, 1.5, 500)
    arc = 0.3 * np.stack([np.sin(phi), -1 + np.cos(phi)], axis=1)  # 45 cm of circle
    p = resample_polyline(arc, 0.012, 31)
    np.testing.assert_allclose(np.linalg.norm(np.diff(p, axis=0), axis=1), 0.012, rtol=2e-3)
    np.testing.assert_allclose(p[0], 0.0)
    with pytest.raises(RopeTooShort, match="36.0 cm"):
        resample_polyline(arc[:300], 0.012, 31)
    end = resample_polyline(arc[:-2], 0.012, 38, tolerance_m=0.002)  # 44.4 cm of a 44.9 cm line: extended
    assert end.shape == (38, 2)


def test_marker_layout_matches_its_drawing():
    layout = RingMarkerLayout()
    for marker_id in layout.marker_ids:
        c = layout.corners_ring(marker_id)
        sides = np.linalg.norm(np.diff(np.vstack([c, c[:1]]), axis=0), axis=1)
        np.testing.assert_allclose(sides, layout.marker_side_m)
        np.testing.assert_allclose(c[:, 0], layout.board_offset_m)
        np.testing.assert_allclose(np.abs(c.mean(axis=0)[1:]), layout.marker_offset_m)
    image = layout.board_image(2000.0)
    found = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(layout.dictionary)).detectMarkers(
        cv2.copyMakeBorder(image, 40, 40, 40, 40, cv2.BORDER_CONSTANT, value=255)
    )[1]
    assert sorted(found.ravel().tolist()) == [0, 1, 2, 3]


def test_ring_pose_from_markers_on_the_shipped_frames(frames):
    for frame in frames:
        pose = estimate_ring_pose(frame.image_bgr, frame.camera)
        ring = frame.truth["ring"]
        assert pose is not None and len(pose.marker_ids) >= 3, frame.path.name
        assert np.linalg.norm(pose.centre_m - ring["centre_m"]) < 0.002, frame.path.name
        angle = (pose.angle_rad - ring["angle_rad"] + math.pi) % (2 * math.pi) - math.pi
        assert abs(math.degrees(angle)) < 1.0, frame.path.name


def test_no_markers_gives_no_ring_pose(frames):
    blank = np.full_like(frames[0].image_bgr, 128)
    assert estimate_ring_pose(blank, frames[0].camera) is None
