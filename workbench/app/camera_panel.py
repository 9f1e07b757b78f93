"""The Camera folder: load an image or a folder of frames, perceive the chosen frame (on the
``CameraMonitor``'s thread), draw the rope and ring it shows beside the simulated ones
(``scene.ImageRope``), show its flexibility and ring pose, and, with "use image f for policy"
ticked, hand its f to the Policy panel instead of the GNN's estimate of the simulated rope.

The frame itself is shown in the folder with the perceived rope and the ring's markers drawn over
it (``camera_overlay``), and the ring angle is the paper's theta, as the Ring slider gives it.
"Upload image" takes an image file from the browser (saved under the viewer's upload folder and
perceived with the calibration field's file, or the shipped ``camera.yml``).

Callbacks are one line into the monitor; the monitor's listeners write the result back. A failed
Load, upload or frame shows the error's type and message here and hides the drawn rope; nothing
else depends on this folder.
"""

from __future__ import annotations

import math
import pathlib
import re
import tempfile

import numpy as np

from workbench.app.camera import CAMERA_FILE, DEFAULT_FRAMES_DIR, CameraMonitor, FrameSource, Reading
from workbench.app.camera_overlay import overlay, paper_theta_rad
from workbench.app.policy_panel import FlexibilitySource, PolicyPanel
from workbench.app.scene import ImageRope

NO_FRAMES = "(none)"
MAX_UPLOAD_BYTES = 20_000_000
"""An upload larger than this is refused before it is decoded."""


def _shown_path(path: pathlib.Path) -> str:
    """``path`` relative to the working directory when it is inside it (shorter in the text field)."""
    try:
        return str(path.relative_to(pathlib.Path.cwd()))
    except ValueError:
        return str(path)


class CameraPanel:
    def __init__(self, server, monitor: CameraMonitor, drawing: ImageRope, policy: PolicyPanel, upload_dir=None):
        """``upload_dir``: where uploaded images are written (default: a fresh temporary folder)."""
        self._upload_dir = pathlib.Path(upload_dir) if upload_dir is not None else None
        self._monitor = monitor
        self._drawing = drawing
        self._policy = policy
        self._listing = False  # set while the frame list is rewritten, so that is not a frame choice
        gui = server.gui
        with gui.add_folder("Camera"):
            self.path = gui.add_text(
                "image or folder",
                _shown_path(DEFAULT_FRAMES_DIR),
                hint="an image file, or a folder of frames (its *_background images are skipped)",
            )
            self.calibration = gui.add_text(
                "calibration",
                "",
                hint="OpenCV FileStorage YAML/JSON with the gripper plane; empty: camera.yml beside the image(s)",
            )
            self.load_button = gui.add_button("Load", hint="read the frames and perceive the first one")
            self.load_button.on_click(lambda _: self.load())
            self.upload = gui.add_upload_button(
                "Upload image",
                mime_type="image/*",
                hint="an image file from this computer, perceived with the "
                "calibration above (empty: the shipped camera.yml)",
            )
            self.upload.on_upload(lambda _: self.upload_image(self.upload.value.name, self.upload.value.content))
            self.frame = gui.add_dropdown(
                "frame", (NO_FRAMES,), disabled=True, hint="the frame of the folder to perceive"
            )
            self.frame.on_update(lambda _: self._choose_frame())
            self.result = gui.add_markdown("no image loaded: press Load")
            self.picture = gui.add_image(
                np.zeros((2, 2, 3), dtype=np.uint8),
                label="frame (cyan: perceived rope, blue: ring markers, red: insertion direction)",
                format="jpeg",
                visible=False,
            )
            self.ring = gui.add_markdown("")
            self.use_for_policy = gui.add_checkbox(
                "use image f for policy",
                False,
                hint="Suggest and Preflight use this frame's flexibility instead of the GNN's estimate "
                "of the simulated rope",
            )
            self.use_for_policy.on_update(lambda _: self._hand_to_policy())
        monitor.on_source(self._show_source)
        monitor.on_reading(self._show)

    def load(self) -> None:
        self.result.content = f"loading {self.path.value}..."
        self._monitor.request_load(self.path.value.strip(), self.calibration.value.strip() or None)

    def upload_image(self, name: str, content: bytes) -> bool:
        """Write an uploaded image to the upload folder and perceive it; False, with the reason in
        the folder, for a file that is not an image this page reads."""
        import cv2

        from workbench.perception.pipeline import IMAGE_SUFFIXES

        stem = pathlib.Path(name or "upload").name
        suffix = pathlib.Path(stem).suffix.lower()
        try:
            if suffix not in IMAGE_SUFFIXES:
                raise ValueError(f"{stem} is not an image file ({', '.join(IMAGE_SUFFIXES)})")
            if len(content) > MAX_UPLOAD_BYTES:
                raise ValueError(f"{stem} is {len(content) / 1e6:.0f} MB, more than {MAX_UPLOAD_BYTES / 1e6:.0f} MB")
            decoded = cv2.imdecode(np.frombuffer(content, dtype=np.uint8), cv2.IMREAD_COLOR) if content else None
            if decoded is None:
                raise ValueError(f"{stem} does not decode as an image (empty, truncated or another format)")
        except ValueError as err:
            self._show_failure(f"upload refused: {err}")
            return False
        if self._upload_dir is None:
            self._upload_dir = pathlib.Path(tempfile.mkdtemp(prefix="workbench-uploads-"))
        self._upload_dir.mkdir(parents=True, exist_ok=True)
        path = self._upload_dir / re.sub(r"[^A-Za-z0-9._-]", "_", stem)
        path.write_bytes(content)
        calibration = self.calibration.value.strip() or None
        if calibration is None:
            source = self._monitor.source
            calibration = str(source.camera_path if source is not None else DEFAULT_FRAMES_DIR / CAMERA_FILE)
        self.path.value = str(path)
        self.result.content = f"perceiving the upload {path.name}..."
        self._monitor.request_load(str(path), calibration)
        return True

    def _show_failure(self, text: str) -> None:
        self.result.content = f"**{text}**"
        self.ring.content = ""
        self.picture.visible = False
        self._drawing.show(None)

    def _choose_frame(self) -> None:
        source = self._monitor.source
        if self._listing or source is None or self.frame.value not in source.names:
            return
        self.result.content = f"perceiving {self.frame.value}..."
        self._monitor.request_frame(source.names.index(self.frame.value))

    def _show_source(self, source: FrameSource | None) -> None:
        self._listing = True
        try:
            if source is None:
                self.frame.options = (NO_FRAMES,)
                self.frame.value = NO_FRAMES
                self.frame.disabled = True
            else:
                self.frame.options = source.names
                self.frame.value = source.names[0]
                self.frame.disabled = len(source.names) < 2
        finally:
            self._listing = False

    def _show(self, reading: Reading) -> None:
        self._drawing.show(reading)
        source = self._monitor.source
        name = reading.image.name if reading.image is not None else None
        if name is not None and source is not None and self.frame.value != name and name in source.names:
            self._listing = True
            try:
                self.frame.value = name
            finally:
                self._listing = False
        if not reading.ok:
            where = f"{name}: " if name else ""
            kind, _, message = reading.error.partition(": ")
            self.result.content = f"**{where}{kind}**: {message}" if message else f"**{where}{kind}**"
            self.ring.content = ""
            self._show_picture(reading)
        else:
            p = reading.perception
            self.result.content = (
                f"**image f = {p.flexibility_per_m:.2f} 1/m** ({name}) · {len(p.particles_m)} particles "
                f"(cyan, beside the simulated rope), rope radius {1000 * p.rope_radius_m:.1f} mm · "
                f"perceived in {p.timings_ms['total']:.0f} ms"
            )
            ring = p.ring_pose
            self.ring.content = (
                "ring: no ArUco marker of the layout seen"
                if ring is None
                else f"ring: centre ({100 * ring.centre_m[0]:.1f}, {100 * ring.centre_m[1]:.1f}, "
                f"{100 * ring.centre_m[2]:.1f}) cm in the camera's world, "
                f"**θ = {math.degrees(self.theta_rad(reading)):.1f}°** (the paper's ring angle, "
                f"as the Ring slider), markers {ring.marker_ids}, "
                f"reprojection {ring.reprojection_px:.2f} px"
            )
            self._show_picture(reading)
        self._hand_to_policy()

    @staticmethod
    def theta_rad(reading: Reading) -> float | None:
        """The frame's ring angle as the paper's theta (``paper_theta_rad`` of the ring in the
        viewer's world, whose insertion plane is the Ring slider's), None without markers."""
        if reading.ring_scene is None:
            return None
        return paper_theta_rad(reading.ring_scene.angle_rad)

    def _show_picture(self, reading: Reading) -> None:
        """The frame with what was perceived drawn over it (or the error written over it); hidden
        when the frame itself does not read."""
        from workbench.perception.pipeline import read_image

        try:
            image = read_image(reading.image) if reading.image is not None else None
        except Exception:  # the error is already in the folder's text
            image = None
        if image is None:
            self.picture.visible = False
            return
        source = self._monitor.source
        self.picture.image = overlay(
            image,
            reading.perception,
            source.camera if source is not None else None,
            None if reading.ok else reading.error,
        )
        self.picture.visible = True

    def _hand_to_policy(self) -> None:
        """Give the Policy panel the image's f while the box is ticked (and the GNN's back when not)."""
        if not self.use_for_policy.value:
            if self._policy.flexibility_source is not None:
                self._policy.use_flexibility(None)
            return
        reading = self._monitor.latest
        if reading is None:
            source = FlexibilitySource("camera image", None, "no image loaded")
        elif reading.ok:
            source = FlexibilitySource(f"camera image {reading.image.name}", reading.flexibility_per_m)
        else:
            source = FlexibilitySource("camera image", None, reading.error)
        self._policy.use_flexibility(source)
