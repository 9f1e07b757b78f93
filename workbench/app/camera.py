"""Camera frames for the viewer, GUI-free: load an image or a folder, perceive a frame, place it.

``CameraMonitor`` runs ``workbench.perception.pipeline.perceive`` on its own thread (about 30 ms a
frame; the first call also loads the GNN, about 1 s), so neither the real-time loop nor a GUI
callback waits for it. Requests coalesce into the latest: a new Load supersedes everything pending,
a new frame choice supersedes a frame not yet started.

* ``open_source(path, camera_path)``: an image file or a folder of frames (``*_background.*``
  images are skipped, as ``load_frames`` does), with the calibration (default ``camera.yml``
  beside the image(s)) and the gripper plane read from it (``GripperPlane.from_file``).
* Every failure becomes a ``Reading`` with ``error`` set to ``"<ErrorType>: <message>"``: a
  missing file or folder, an image that does not decode, a bad calibration (``CalibrationError``)
  and the pipeline's ``PerceptionError``s (``NoRopeFound``, ``SeveralRopes``, ``RopeLeavesFrame``,
  ``RopeTooShort``, ``GripperPlaneBehindCamera``). Nothing is raised to the caller.

Frames. The calibration's world frame is the renderer's (``workbench.perception.render``): z up,
the held rope hanging in the vertical gripper plane through ``GripperPlane.origin_m`` (the
predefined estimation grasp, by default ``sim.statics``' clamp at (0, 0, 1) m) with normal
``GripperPlane.normal``; rings in it follow ``sim.ring``'s convention. The viewer's world is the
simulator's: z up, table at z = 0, insertion plane x-z (normal +y). ``scene_from_image`` is the
rigid map between them: plane x (``normal x up``) -> +x, the plane normal -> +y, up -> up, and the
grasp point -> ``anchor_m`` (beside the simulated gripper, see ``IMAGE_ANCHOR_OFFSET_M``). So the
image's rope is drawn as it hangs from its grasp, in a plane parallel to the simulated rope's, and
the ring found by the markers at the same place relative to that grasp.

Imports numpy, sim.ring and workbench.perception (cv2, and torch on the first perception); no viser.
"""

from __future__ import annotations

import dataclasses
import pathlib
import threading
import time
from collections.abc import Callable

import numpy as np

from sim.ring import Ring, angle_of_direction

REPO_ROOT = pathlib.Path(__file__).resolve().parents[2]
DEFAULT_FRAMES_DIR = REPO_ROOT / "static" / "perception"
"""The shipped example frames and their ``camera.yml``."""
CAMERA_FILE = "camera.yml"
IMAGE_ANCHOR_OFFSET_M = (0.0, 0.12, 0.0)
"""Where the image's grasp point is drawn relative to the simulated gripper's initial position:
12 cm behind it across the insertion plane, so both ropes and rings are seen side by side."""


@dataclasses.dataclass(frozen=True)
class FrameSource:
    """What Load found: the images and the calibration they share."""

    path: pathlib.Path
    """The image file or folder that was loaded."""
    images: tuple[pathlib.Path, ...]
    camera_path: pathlib.Path
    camera: object
    """A ``workbench.perception.camera.Camera``."""
    config: object
    """The ``PerceptionConfig`` (its gripper plane read from the calibration file)."""

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.images)


def open_source(path, camera_path=None) -> FrameSource:
    """The images at ``path`` (one file, or every image of a folder) and their calibration
    (``camera_path``, default ``camera.yml`` beside them); raises with a message that names the file."""
    from workbench.perception.camera import load_camera
    from workbench.perception.pipeline import IMAGE_SUFFIXES, PerceptionConfig
    from workbench.perception.unproject import GripperPlane

    path = pathlib.Path(path).expanduser()
    if path.is_dir():
        images = tuple(
            sorted(
                p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and not p.stem.endswith("_background")
            )
        )
        if not images:
            raise FileNotFoundError(f"folder {path} has no images ({', '.join(IMAGE_SUFFIXES)})")
        folder = path
    elif path.is_file():
        if path.suffix.lower() not in IMAGE_SUFFIXES:
            raise ValueError(f"{path} is not an image ({', '.join(IMAGE_SUFFIXES)}); give an image file or a folder")
        images, folder = (path,), path.parent
    else:
        raise FileNotFoundError(f"{path} does not exist; give an image file or a folder of frames")
    camera_path = folder / CAMERA_FILE if camera_path in (None, "") else pathlib.Path(camera_path).expanduser()
    camera = load_camera(camera_path)
    config = PerceptionConfig(grasp=GripperPlane.from_file(camera_path))
    return FrameSource(path, images, camera_path, camera, config)


def scene_from_image(grasp, anchor_m) -> np.ndarray:
    """(4, 4) rigid map from the calibration's world to the viewer's (module docstring): the
    gripper plane (``GripperPlane``) onto a plane parallel to x-z, its grasp point onto ``anchor_m``."""
    up = np.array([0.0, 0.0, 1.0])
    R = np.stack([np.asarray(grasp.x_axis, float), np.asarray(grasp.normal, float), up])  # rows: image axes
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(anchor_m, float) - R @ np.asarray(grasp.origin_m, float)
    return T


def transform_points(T: np.ndarray, points_m) -> np.ndarray:
    p = np.asarray(points_m, dtype=float)
    return p @ T[:3, :3].T + T[:3, 3]


@dataclasses.dataclass(frozen=True)
class Reading:
    """One frame's perception (or why there is none), in both frames."""

    image: pathlib.Path | None
    """The frame perceived (None when the Load itself failed)."""
    perception: object | None
    """The ``Perception`` (calibration world frame), None on error."""
    error: str | None
    """``"<ErrorType>: <message>"`` when the frame (or the Load) failed."""
    particles_scene_m: np.ndarray | None = None
    """(31, 3) the particles in the viewer's world [m]."""
    grasp_scene_m: np.ndarray | None = None
    """(3,) the image's grasp point in the viewer's world [m]."""
    ring_scene: Ring | None = None
    """The ring the markers gave, in the viewer's world (default ring size: the markers give only
    the pose); None without markers."""
    wall_ms: float = 0.0
    """Read + perceive wall time [ms]."""

    @property
    def ok(self) -> bool:
        return self.perception is not None

    @property
    def flexibility_per_m(self) -> float | None:
        return None if self.perception is None else float(self.perception.flexibility_per_m)


def _error_text(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}"


class CameraMonitor:
    """Loads frames and perceives the chosen one on a daemon thread; ``latest`` is the newest reading."""

    def __init__(self, anchor_m):
        self.anchor_m = np.asarray(anchor_m, dtype=float)
        """Where the image's grasp point is drawn in the viewer's world [m]."""
        self.source: FrameSource | None = None
        self.index = 0
        """The frame of ``source`` last asked for."""
        self.latest: Reading | None = None
        self.busy = False
        self._cond = threading.Condition()
        self._pending_load: tuple[str, str | None] | None = None
        self._pending_frame: int | None = None
        self._stop = False
        self._listeners: list[Callable[[Reading], None]] = []
        self._source_listeners: list[Callable[[FrameSource | None], None]] = []
        self._thread = threading.Thread(target=self._run, name="workbench-camera", daemon=True)

    def on_reading(self, listener: Callable[[Reading], None]) -> None:
        """Call ``listener(reading)`` on the monitor's thread after every frame (or failed Load)."""
        self._listeners.append(listener)

    def on_source(self, listener: Callable[[FrameSource | None], None]) -> None:
        """Call ``listener(source)`` on the monitor's thread after every Load (None if it failed)."""
        self._source_listeners.append(listener)

    def start(self) -> None:
        if not self._thread.is_alive():
            self._thread.start()

    def stop(self, timeout_s: float = 2.0) -> None:
        with self._cond:
            self._stop = True
            self._cond.notify_all()
        if self._thread.is_alive():
            self._thread.join(timeout_s)

    def request_load(self, path, camera_path=None) -> None:
        """Load ``path`` and perceive its first frame soon (non-blocking)."""
        with self._cond:
            self._pending_load, self._pending_frame = (str(path), camera_path or None), None
            self.busy = True
            self._cond.notify_all()

    def request_frame(self, index: int) -> None:
        """Perceive frame ``index`` of the loaded source soon (non-blocking)."""
        with self._cond:
            self._pending_frame = int(index)
            self.busy = True
            self._cond.notify_all()

    def wait_idle(self, timeout_s: float = 10.0) -> bool:
        """Wait until every request so far was answered; False on timeout."""
        deadline = time.perf_counter() + timeout_s
        with self._cond:
            while self.busy:
                left = deadline - time.perf_counter()
                if left <= 0:
                    return False
                self._cond.wait(left)
        return True

    # ---- work (the monitor's thread, or a test calling in directly) --------------------------
    def load(self, path, camera_path=None) -> Reading:
        """Open ``path`` and perceive its first frame, now, on this thread."""
        try:
            source = open_source(path, camera_path)
        except Exception as exc:  # missing file, not an image, bad calibration: the panel says which
            self.source = None
            for listener in self._source_listeners:
                listener(None)
            return self._publish(Reading(None, None, _error_text(exc)))
        self.source, self.index = source, 0
        for listener in self._source_listeners:
            listener(source)
        return self.perceive_frame(0)

    def perceive_frame(self, index: int) -> Reading:
        """Perceive frame ``index`` of the loaded source, now, on this thread."""
        source = self.source
        if source is None:
            return self._publish(Reading(None, None, "nothing loaded: press Load first"))
        index = min(max(int(index), 0), len(source.images) - 1)
        self.index = index
        return self._publish(self.read(source, index))

    def read(self, source: FrameSource, index: int) -> Reading:
        """Read and perceive one frame of ``source``; errors become the reading's ``error``."""
        from workbench.perception.pipeline import perceive, read_image

        path = source.images[index]
        t0 = time.perf_counter()
        try:
            result = perceive(read_image(path), source.camera, source.config)
        except Exception as exc:  # the PerceptionErrors, an undecodable image, a missing estimator
            return Reading(path, None, _error_text(exc), wall_ms=1e3 * (time.perf_counter() - t0))
        wall_ms = 1e3 * (time.perf_counter() - t0)
        T = scene_from_image(source.config.grasp, self.anchor_m)
        ring = None
        if result.ring_pose is not None:
            axis = T[:3, :3] @ np.asarray(result.ring_pose.T_world_ring, float)[:3, 2]
            ring = Ring(
                centre_m=tuple(float(v) for v in transform_points(T, result.ring_pose.centre_m)),
                angle_rad=angle_of_direction(axis),
            )
        return Reading(
            path,
            result,
            None,
            transform_points(T, result.particles_m),
            transform_points(T, source.config.grasp.origin_m),
            ring,
            wall_ms,
        )

    def _publish(self, reading: Reading) -> Reading:
        self.latest = reading
        for listener in self._listeners:
            listener(reading)
        return reading

    def _run(self) -> None:
        while True:
            with self._cond:
                while self._pending_load is None and self._pending_frame is None and not self._stop:
                    self._cond.wait()
                if self._stop:
                    return
                load, frame = self._pending_load, self._pending_frame
                if load is not None:  # a frame chosen after this Load stays pending and runs next
                    self._pending_load = None
                else:
                    self._pending_frame = None
            try:
                if load is not None:
                    self.load(*load)
                else:
                    self.perceive_frame(frame)
            except Exception as exc:  # a listener's failure must not end the worker
                self._publish(Reading(None, None, _error_text(exc)))
            with self._cond:
                if self._pending_load is None and self._pending_frame is None:
                    self.busy = False
                self._cond.notify_all()
