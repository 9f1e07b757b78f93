"""Camera model and OpenCV FileStorage calibration files (workbench.perception.camera)."""

from __future__ import annotations

import pathlib

import numpy as np
import pytest

from workbench.perception.camera import CalibrationError, Camera, load_camera, look_at, save_camera
from workbench.perception.unproject import GripperPlane

STATIC = pathlib.Path(__file__).resolve().parents[1] / "static" / "perception"


def _camera() -> Camera:
    K = np.array([[900.0, 0, 630], [0, 905.0, 365], [0, 0, 1]])
    return Camera(K, np.array([-0.05, 0.02, 3e-4, -2e-4, 0.0]), 1280, 720, look_at((0.3, -0.7, 0.85), (0.25, 0.0, 0.8)))


def test_calibration_round_trips_through_yaml_and_json(tmp_path):
    cam = _camera()
    for name in ("cam.yml", "cam.json"):
        back = load_camera(save_camera(tmp_path / name, cam))
        np.testing.assert_allclose(back.K, cam.K)
        np.testing.assert_allclose(back.dist, cam.dist)
        np.testing.assert_allclose(back.T_world_camera, cam.T_world_camera, atol=1e-12)
        assert (back.width, back.height) == (1280, 720)


def test_shipped_calibration_loads_with_its_gripper_plane():
    cam = load_camera(STATIC / "camera.yml")
    plane = GripperPlane.from_file(STATIC / "camera.yml")
    assert (cam.width, cam.height) == (1280, 720)
    np.testing.assert_allclose(plane.origin_m, (0.0, 0.0, 1.0))
    assert cam.to_camera(np.array([plane.origin_m]))[0, 2] > 0.5  # the grasp is well in front


@pytest.mark.parametrize(
    "field", ["camera_matrix", "distortion_coefficients", "image_width", "image_height", "T_world_camera"]
)
def test_missing_field_is_named_in_the_error(tmp_path, field):
    text = save_camera(tmp_path / "full.yml", _camera()).read_text()
    lines, skip = [], False
    for line in text.splitlines():  # drop the field's node (its line and the indented ones after it)
        if line.startswith(f"{field}:"):
            skip = True
            continue
        if skip and line.startswith(" "):
            continue
        skip = False
        lines.append(line)
    broken = tmp_path / "broken.yml"
    broken.write_text("\n".join(lines) + "\n")
    with pytest.raises(CalibrationError, match=field):
        load_camera(broken)


def test_inverse_extrinsics_are_accepted_under_their_own_name(tmp_path):
    import cv2

    cam = _camera()
    fs = cv2.FileStorage(str(tmp_path / "inv.yml"), cv2.FILE_STORAGE_WRITE)
    for name, value in (
        ("image_width", 1280),
        ("image_height", 720),
        ("camera_matrix", cam.K),
        ("distortion_coefficients", cam.dist.reshape(1, -1)),
        ("T_camera_world", cam.T_camera_world),
    ):
        fs.write(name, value)
    fs.release()
    np.testing.assert_allclose(load_camera(tmp_path / "inv.yml").T_world_camera, cam.T_world_camera, atol=1e-9)


def test_bad_files_and_values_say_what_to_fix(tmp_path):
    with pytest.raises(CalibrationError, match="does not exist"):
        load_camera(tmp_path / "nope.yml")
    (tmp_path / "junk.yml").write_text("this is: [not, opencv\n")
    with pytest.raises(CalibrationError, match="junk.yml"):
        load_camera(tmp_path / "junk.yml")
    with pytest.raises(CalibrationError, match="rotation"):
        Camera(np.eye(3), np.zeros(5), 10, 10, np.diag([1.0, 1.0, -1.0, 1.0]))
    with pytest.raises(CalibrationError, match="calibration is for 1280 x 720"):
        _camera().check_image(np.zeros((480, 640, 3), np.uint8))


def test_pixel_rays_invert_projection_with_distortion():
    cam = _camera()
    points = np.array([[0.0, 0.0, 1.0], [0.4, 0.05, 0.7], [-0.1, -0.02, 0.95], [0.6, 0.1, 1.05]])
    rays = cam.pixel_rays(cam.project(points))
    to_points = points - cam.position_m
    to_points /= np.linalg.norm(to_points, axis=1, keepdims=True)
    np.testing.assert_allclose(rays, to_points, atol=1e-9)
