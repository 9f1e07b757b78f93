"""The Camera folder without a browser: Load perceives a shipped frame off the render loop and draws
its rope and ring beside the simulated ones in the viewer's world, another frame can be chosen,
every failure (missing file, undecodable image, bad calibration, and the pipeline's NoRopeFound,
SeveralRopes, RopeLeavesFrame, GripperPlaneBehindCamera) shows its message and hides the drawing
while the rest keeps working, and "use image f for policy" makes Suggest use the image's f."""

from __future__ import annotations

import json
import math
import pathlib
import shutil

import cv2
import numpy as np
import pytest
from browser import free_port
from test_app_models import untrained_policy

from workbench.app import WorkbenchViewer
from workbench.app.camera import DEFAULT_FRAMES_DIR, IMAGE_ANCHOR_OFFSET_M, scene_from_image
from workbench.app.scene import IMAGE_ROPE_COLOR, ROPE_COLOR
from workbench.perception.camera import Camera, load_camera, look_at, save_camera
from workbench.perception.unproject import GripperPlane

SHIPPED_NAMES = tuple(f"frame_{k:03d}.jpg" for k in range(6))


@pytest.fixture(scope="module")
def viewer(tmp_path_factory):
    """Not stepping (tests call controller.step()); the flexibility and camera workers run."""
    policy = untrained_policy(tmp_path_factory.mktemp("policy") / "untrained_sac.zip")
    v = WorkbenchViewer(port=free_port(), policy_path=policy)
    v.flexibility.start()
    v.camera.start()
    yield v
    v.stop()


def press(button) -> None:
    button.value = True  # runs the click callbacks, as a browser click does


def load(viewer, path, calibration: str = ""):
    panel = viewer.camera_panel
    panel.path.value, panel.calibration.value = str(path), calibration
    press(panel.load_button)
    assert viewer.camera.wait_idle(timeout_s=20), "the camera worker did not answer"
    return viewer.camera.latest


def truth(name: str) -> dict:
    return json.loads((DEFAULT_FRAMES_DIR / name).with_suffix(".json").read_text())


def test_load_perceives_the_first_shipped_frame_and_draws_it_beside_the_simulated_rope(viewer):
    panel, drawing = viewer.camera_panel, viewer.camera_panel._drawing
    assert pathlib.Path(panel.path.value).resolve() == DEFAULT_FRAMES_DIR  # the default needs no typing
    reading = load(viewer, panel.path.value)
    assert reading.ok and reading.image.name == SHIPPED_NAMES[0], reading.error
    assert panel.frame.options == SHIPPED_NAMES and panel.frame.value == SHIPPED_NAMES[0]
    assert f"image f = {reading.flexibility_per_m:.2f} 1/m" in panel.result.content
    assert "ring: centre" in panel.ring.content and "markers" in panel.ring.content
    assert drawing.tube.visible and drawing.particles.visible and drawing.ring.visible
    assert np.allclose(drawing.particles.points, reading.particles_scene_m, atol=1e-6)
    assert IMAGE_ROPE_COLOR != ROPE_COLOR

    # The calibration's world (the renderer's: grasp at (0, 0, 1) m, gripper plane x-z) is put with
    # its grasp at the anchor beside the simulated gripper, axes kept: so the drawn particles are
    # the true ones of the frame (its JSON), moved rigidly, within perception's 3 mm.
    anchor = np.asarray(viewer.controller.config.gripper_pose[:3]) + IMAGE_ANCHOR_OFFSET_M
    t = truth(SHIPPED_NAMES[0])
    true_scene = np.asarray(t["particles_world_m"])[t["grasp_index"] :] - t["gripper"]["origin_m"] + anchor
    rms = np.sqrt(np.mean(np.sum((reading.particles_scene_m - true_scene) ** 2, axis=1)))
    assert rms < 0.003 and np.allclose(reading.grasp_scene_m, anchor)
    ring = reading.ring_scene
    assert math.isclose(ring.angle_rad, t["ring"]["angle_rad"], abs_tol=math.radians(1))
    assert np.linalg.norm(np.subtract(ring.centre_m, t["ring"]["centre_m"]) + t["gripper"]["origin_m"] - anchor) < 0.002
    assert np.allclose(drawing.ring.vertices, ring.mesh(sections=32).vertices, atol=1e-5)
    assert reading.wall_ms < 2000  # the first frame also loads the GNN


def test_scene_from_image_turns_a_gripper_plane_of_any_normal_onto_the_insertion_plane():
    plane = GripperPlane(origin_m=(1.0, 2.0, 0.5), normal=(1.0, 0.0, 0.0))  # plane x = normal x up = -y
    T = scene_from_image(plane, (0.0, 0.1, 0.45))
    below = np.asarray(plane.origin_m) + 0.1 * plane.x_axis - (0.0, 0.0, 0.2)
    assert np.allclose(T[:3, :3] @ plane.normal, (0, 1, 0)) and np.allclose(T[:3, :3] @ plane.x_axis, (1, 0, 0))
    assert np.allclose(T[:3, :3] @ below + T[:3, 3], (0.1, 0.1, 0.25))


def test_choosing_another_frame_perceives_that_frame(viewer):
    panel = viewer.camera_panel
    load(viewer, DEFAULT_FRAMES_DIR)
    first = viewer.camera.latest.flexibility_per_m
    panel.frame.value = SHIPPED_NAMES[3]
    assert viewer.camera.wait_idle(timeout_s=10)
    reading = viewer.camera.latest
    assert reading.ok and reading.image.name == SHIPPED_NAMES[3]
    assert reading.flexibility_per_m != first and SHIPPED_NAMES[3] in panel.result.content
    label = truth(SHIPPED_NAMES[3])["flexibility_label_per_m"]
    assert abs(reading.flexibility_per_m - label) < 0.15 * label + 0.15  # perception's own test bar


def _shipped_copy(
    folder: pathlib.Path, image: np.ndarray | None = None, source: str = SHIPPED_NAMES[0]
) -> pathlib.Path:
    """``folder/frame.jpg`` (the shipped frame, or ``image``) with the shipped camera.yml beside it."""
    folder.mkdir()
    shutil.copy(DEFAULT_FRAMES_DIR / "camera.yml", folder / "camera.yml")
    path = folder / "frame.jpg"
    if image is None:
        shutil.copy(DEFAULT_FRAMES_DIR / source, path)
    else:
        cv2.imwrite(str(path), image)
    return path


def _edited_frame(kind: str) -> np.ndarray:
    """Frame 0 with rope-coloured paint: the held rope extended to the border, or a second rope."""
    camera = load_camera(DEFAULT_FRAMES_DIR / "camera.yml")
    t = truth(SHIPPED_NAMES[0])
    uv = camera.project(np.asarray(t["particles_world_m"]))
    image = cv2.imread(str(DEFAULT_FRAMES_DIR / SHIPPED_NAMES[0]))
    colour = tuple(int(255 * c) for c in t["appearance"]["rope_rgb"][::-1])
    width = 2 * max(2, round(t["appearance"]["rope_radius_m"] * camera.K[0, 0] / 0.68))
    if kind == "leaves":
        tip = uv[-1].round().astype(int)
        cv2.line(image, (int(tip[0]), int(tip[1])), (int(tip[0]), camera.height - 1), colour, width)
    else:
        cv2.polylines(image, [(uv[t["grasp_index"] :] - (250, 0)).round().astype(np.int32)], False, colour, width)
    return image


def _error_case(kind: str, tmp: pathlib.Path) -> tuple[pathlib.Path, str]:
    """(the path to Load, the calibration to give) for one failure."""
    if kind == "missing":
        return tmp / "no_such_frames", ""
    if kind == "undecodable":
        path = _shipped_copy(tmp / "f")
        path.write_bytes(b"\xff\xd8 not a jpeg")
        return path, ""
    if kind == "bad_calibration":
        path = _shipped_copy(tmp / "f")
        text = (tmp / "f" / "camera.yml").read_text()
        (tmp / "f" / "camera.yml").write_text(text.replace("camera_matrix", "camera_matrx"))
        return path, ""
    if kind == "no_rope":
        return _shipped_copy(tmp / "f", source="frame_000_background.jpg"), ""
    if kind in ("leaves", "several"):
        return _shipped_copy(tmp / "f", _edited_frame(kind)), ""
    assert kind == "behind"
    path = _shipped_copy(tmp / "f")
    cam = load_camera(DEFAULT_FRAMES_DIR / "camera.yml")
    eye = cam.position_m
    away = Camera(cam.K, cam.dist, cam.width, cam.height, look_at(eye, 2 * eye - (0.27, 0.0, 0.84)))
    plane = GripperPlane.from_file(DEFAULT_FRAMES_DIR / "camera.yml")
    calibration = save_camera(
        tmp / "turned_away.yml", away, {"gripper_origin_m": plane.origin_m, "gripper_normal": plane.normal}
    )
    return path, str(calibration)


@pytest.mark.parametrize(
    "kind, error, words",
    [
        ("missing", "FileNotFoundError", "does not exist"),
        ("undecodable", "ValueError", "could not be decoded"),
        ("bad_calibration", "CalibrationError", "has no 'camera_matrix' field"),
        ("no_rope", "NoRopeFound", "no rope-coloured region"),
        ("several", "SeveralRopes", "other rope-like region"),
        ("leaves", "RopeLeavesFrame", "touches the image border"),
        ("behind", "GripperPlaneBehindCamera", "behind the camera"),
    ],
)
def test_a_failed_load_or_frame_shows_the_error_and_hides_the_drawn_rope(viewer, tmp_path, kind, error, words):
    panel, drawing = viewer.camera_panel, viewer.camera_panel._drawing
    assert load(viewer, DEFAULT_FRAMES_DIR).ok and drawing.tube.visible
    path, calibration = _error_case(kind, tmp_path)
    reading = load(viewer, path, calibration)
    assert not reading.ok and reading.error.startswith(f"{error}: ")
    assert f"**{error}**" in panel.result.content or f"frame.jpg: {error}**" in panel.result.content
    assert words in panel.result.content, panel.result.content
    assert not (drawing.tube.visible or drawing.particles.visible or drawing.ring.visible)
    viewer.panels.ring_angle.value = 80.0  # everything else still works
    assert math.isclose(math.degrees(viewer.state.ring.angle_rad), 80.0)
    viewer.controller.step()


def test_use_image_f_for_policy_makes_suggest_use_the_frames_flexibility(viewer):
    camera, policy = viewer.camera_panel, viewer.policy_panel
    reading = load(viewer, DEFAULT_FRAMES_DIR)
    gnn = policy.suggest()
    assert gnn is not None and gnn.flexibility_per_m == pytest.approx(viewer.flexibility.latest.gnn_per_m)
    camera.use_for_policy.value = True
    assert "camera image frame_000.jpg" in policy.status.content
    assert policy.planned_suggestion().flexibility_per_m == pytest.approx(reading.flexibility_per_m)  # re-suggested
    s = policy.suggest()
    assert s.flexibility_per_m == pytest.approx(reading.flexibility_per_m)
    assert "camera image frame_000.jpg" in policy.suggestion_info.content
    assert policy.preflight() is not None  # Preflight runs the image-f suggestion

    camera.frame.value = SHIPPED_NAMES[1]  # a new frame hands its own f over
    assert viewer.camera.wait_idle(timeout_s=10)
    assert policy.suggest().flexibility_per_m == pytest.approx(viewer.camera.latest.flexibility_per_m)

    load(viewer, pathlib.Path("/nonexistent/frames"))  # ticked, but the image has no f: refused, saying why
    count = viewer.state.notice_count
    assert policy.suggest() is None and viewer.state.notice_count == count + 1
    assert "FileNotFoundError" in viewer.state.notice

    camera.use_for_policy.value = False  # back to the GNN's estimate of the simulated rope
    s = policy.suggest()
    assert s.flexibility_per_m == pytest.approx(viewer.flexibility.latest.gnn_per_m)
    assert "GNN" in policy.status.content
