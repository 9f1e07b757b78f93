"""Pinhole camera with OpenCV conventions, read from and written to an OpenCV FileStorage file.

Imports numpy and cv2 only (no sim, models or workbench.app).

Conventions (the same as ``cv2.projectPoints`` / ``cv2.solvePnP``):

* Camera frame: x right, y down, z forward (optical axis) [m].
* Intrinsics ``K`` = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] [px]; pixel (0, 0) is the centre of the
  top-left pixel. Distortion: OpenCV's (k1, k2, p1, p2[, k3[, k4, k5, k6]]) plumb-bob model.
* Extrinsics: ``T_world_camera`` (4x4) maps camera-frame points to the world frame, i.e. it is the
  camera's pose in the world. ``cv2.solvePnP`` returns the inverse, ``T_camera_world``.

Calibration file (``cv2.FileStorage``: YAML or JSON, by extension), the node names
``cv2.calibrateCamera`` users already write:

    %YAML 1.2        (OpenCV 4 writes %YAML:1.0; both are read)
    image_width: 1280
    image_height: 720
    camera_matrix: !!opencv-matrix {rows: 3, cols: 3, dt: d, data: [fx, 0, cx, 0, fy, cy, 0, 0, 1]}
    distortion_coefficients: !!opencv-matrix {rows: 1, cols: 5, dt: d, data: [k1, k2, p1, p2, k3]}
    T_world_camera: !!opencv-matrix {rows: 4, cols: 4, dt: d, data: [...]}   # or T_camera_world

All five are required (a zero distortion row is fine); exactly one of ``T_world_camera`` and
``T_camera_world`` must be given. The gripper plane may sit in the same file (see
``workbench.perception.unproject.GripperPlane``).
"""

from __future__ import annotations

import dataclasses
import pathlib

import cv2
import numpy as np

UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 1e-9)
"""Iterate the undistortion to convergence (OpenCV's default is 5 fixed iterations)."""


class CalibrationError(ValueError):
    """A calibration file is missing, unreadable, or has a missing or malformed field."""


@dataclasses.dataclass(frozen=True)
class Camera:
    """Intrinsics, distortion and pose of one calibrated camera."""

    K: np.ndarray
    """(3, 3) float intrinsics [px]."""
    dist: np.ndarray
    """(k,) float OpenCV distortion coefficients, k in {4, 5, 8}."""
    width: int
    """Image width [px]."""
    height: int
    """Image height [px]."""
    T_world_camera: np.ndarray
    """(4, 4) float camera pose in the world: x_world = T @ [x_cam, 1] [m]."""

    def __post_init__(self):
        K = np.asarray(self.K, dtype=float)
        dist = np.asarray(self.dist, dtype=float).ravel()
        T = np.asarray(self.T_world_camera, dtype=float)
        if K.shape != (3, 3) or K[0, 0] <= 0 or K[1, 1] <= 0 or abs(K[2, 2] - 1) > 1e-9:
            raise CalibrationError(f"camera_matrix must be 3x3 with fx, fy > 0 and K[2,2] = 1, got {K.tolist()}")
        if dist.size not in (4, 5, 8, 12, 14):
            raise CalibrationError(f"distortion_coefficients must have 4, 5, 8, 12 or 14 entries, got {dist.size}")
        if T.shape != (4, 4) or not np.allclose(T[3], [0, 0, 0, 1]):
            raise CalibrationError(
                f"extrinsics must be a 4x4 rigid transform with last row [0 0 0 1], got {T.tolist()}"
            )
        R = T[:3, :3]
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-5) or np.linalg.det(R) < 0:
            raise CalibrationError(
                "the rotation part of the extrinsics is not a proper rotation (R R^T != I "
                "or det R < 0); write a rigid transform"
            )
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise CalibrationError(f"image_width and image_height must be positive, got {self.width} x {self.height}")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "dist", dist)
        object.__setattr__(self, "T_world_camera", T)
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))

    @property
    def T_camera_world(self) -> np.ndarray:
        """(4, 4) inverse of the pose: world points -> camera frame."""
        R, t = self.T_world_camera[:3, :3], self.T_world_camera[:3, 3]
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R.T, -R.T @ t
        return T

    @property
    def position_m(self) -> np.ndarray:
        """(3,) optical centre in the world [m]."""
        return self.T_world_camera[:3, 3].copy()

    def to_camera(self, points_world_m) -> np.ndarray:
        """World points (..., 3) [m] -> camera-frame points (..., 3) [m]."""
        p = np.asarray(points_world_m, dtype=float)
        T = self.T_camera_world
        return p @ T[:3, :3].T + T[:3, 3]

    def project(self, points_world_m) -> np.ndarray:
        """World points (n, 3) [m] -> distorted pixel coordinates (n, 2) [px] (points must be in front)."""
        p = np.asarray(points_world_m, dtype=float).reshape(-1, 3)
        T = self.T_camera_world
        rvec, _ = cv2.Rodrigues(T[:3, :3])
        uv, _ = cv2.projectPoints(p, rvec, T[:3, 3], self.K, self.dist)
        return uv.reshape(-1, 2)

    def pixel_rays(self, uv_px) -> np.ndarray:
        """Distorted pixels (n, 2) [px] -> unit ray directions (n, 3) in the world frame."""
        uv = np.asarray(uv_px, dtype=np.float64).reshape(-1, 1, 2)
        xy = cv2.undistortPoints(uv, self.K, self.dist, None, None, None, UNDISTORT_CRITERIA).reshape(-1, 2)
        d = np.concatenate([xy, np.ones((len(xy), 1))], axis=1)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        return d @ self.T_world_camera[:3, :3].T

    def check_image(self, image) -> None:
        """Raise CalibrationError unless the image has this camera's size."""
        h, w = np.asarray(image).shape[:2]
        self.check_size(w, h)

    def check_size(self, width: int, height: int, what: str = "image") -> None:
        """Raise CalibrationError unless ``width`` x ``height`` [px] is this camera's size."""
        if (width, height) != (self.width, self.height):
            raise CalibrationError(
                f"{what} is {width} x {height} px but the calibration is for {self.width} x "
                f"{self.height} px; use the calibration of the camera (and resolution) that took "
                "the image"
            )


def _read_matrix(fs, name: str, path) -> np.ndarray | None:
    node = fs.getNode(name)
    if node.empty() or node.isNone():
        return None
    m = node.mat()
    if m is None:
        raise CalibrationError(
            f"calibration file {path}: field {name!r} is not an OpenCV matrix "
            "(write it with cv2.FileStorage.write or as !!opencv-matrix {rows, cols, dt, data})"
        )
    return np.asarray(m, dtype=float)


def _require(value, name: str, path, what: str):
    if value is None:
        raise CalibrationError(
            f"calibration file {path} has no {name!r} field ({what}); see workbench/perception/camera.py for the format"
        )
    return value


def open_storage(path) -> cv2.FileStorage:
    """Open an OpenCV FileStorage for reading, with errors that name the file."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise CalibrationError(
            f"calibration file {path} does not exist; write one with save_camera() or "
            "`dlo perceive render` (OpenCV FileStorage YAML/JSON)"
        )
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as exc:  # the parser's error surfaces as either
        raise CalibrationError(
            f"calibration file {path} could not be parsed as OpenCV FileStorage YAML/JSON; "
            "write it with cv2.FileStorage or save_camera()"
        ) from exc
    if not fs.isOpened():
        raise CalibrationError(f"calibration file {path} could not be opened as OpenCV FileStorage YAML/JSON")
    return fs


def load_camera(path) -> Camera:
    """Read a Camera from an OpenCV FileStorage YAML/JSON file (format in the module docstring)."""
    fs = open_storage(path)
    try:
        K = _require(_read_matrix(fs, "camera_matrix", path), "camera_matrix", path, "3x3 intrinsics")
        dist = _require(
            _read_matrix(fs, "distortion_coefficients", path),
            "distortion_coefficients",
            path,
            "1x5 row k1 k2 p1 p2 k3; zeros if undistorted",
        )
        size = []
        for name in ("image_width", "image_height"):
            node = fs.getNode(name)
            _require(None if node.empty() or node.isNone() else node, name, path, "image size [px]")
            size.append(int(node.real()))
        T_wc = _read_matrix(fs, "T_world_camera", path)
        T_cw = _read_matrix(fs, "T_camera_world", path)
    finally:
        fs.release()
    if T_wc is None and T_cw is None:
        raise CalibrationError(
            f"calibration file {path} has no 'T_world_camera' field (4x4 camera pose in the "
            "world) nor its inverse 'T_camera_world'; add one of them"
        )
    if T_wc is not None and T_cw is not None:
        raise CalibrationError(f"calibration file {path} has both 'T_world_camera' and 'T_camera_world'; keep one")
    if T_wc is None:
        if T_cw.shape != (4, 4):
            raise CalibrationError(f"calibration file {path}: T_camera_world must be 4x4, got {T_cw.shape}")
        T_wc = np.linalg.inv(T_cw)
    try:
        return Camera(K, dist, size[0], size[1], T_wc)
    except CalibrationError as exc:
        raise CalibrationError(f"calibration file {path}: {exc}") from None


def save_camera(path, camera: Camera, extra: dict | None = None) -> pathlib.Path:
    """Write ``camera`` (and ``extra`` name -> array/number nodes) as OpenCV FileStorage YAML/JSON."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", camera.width)
    fs.write("image_height", camera.height)
    fs.write("camera_matrix", camera.K)
    fs.write("distortion_coefficients", camera.dist.reshape(1, -1))
    fs.write("T_world_camera", camera.T_world_camera)
    for name, value in (extra or {}).items():
        fs.write(name, np.asarray(value, dtype=float).reshape(1, -1) if np.ndim(value) else float(value))
    fs.release()
    return path


def look_at(eye_m, target_m, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """T_world_camera of a camera at ``eye_m`` looking at ``target_m`` with image-up along ``up``."""
    eye, target = np.asarray(eye_m, float), np.asarray(target_m, float)
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, float))
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("look_at: the viewing direction is parallel to 'up'; choose another up vector")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T
