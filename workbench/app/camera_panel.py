"""The Camera folder: load an image or a folder of frames, perceive the chosen frame (on the
``CameraMonitor``'s thread), draw the rope and ring it shows beside the simulated ones
(``scene.ImageRope``), show its flexibility and ring pose, and, with "use image f for policy"
ticked, hand its f to the Policy panel instead of the GNN's estimate of the simulated rope.

Callbacks are one line into the monitor; the monitor's listeners write the result back. A failed
Load or frame shows the error's type and message here and hides the drawn rope; nothing else
depends on this folder.
"""

from __future__ import annotations

import math
import pathlib

from workbench.app.camera import DEFAULT_FRAMES_DIR, CameraMonitor, FrameSource, Reading
from workbench.app.policy_panel import FlexibilitySource, PolicyPanel
from workbench.app.scene import ImageRope

NO_FRAMES = "(none)"


def _shown_path(path: pathlib.Path) -> str:
    """``path`` relative to the working directory when it is inside it (shorter in the text field)."""
    try:
        return str(path.relative_to(pathlib.Path.cwd()))
    except ValueError:
        return str(path)


class CameraPanel:
    def __init__(self, server, monitor: CameraMonitor, drawing: ImageRope, policy: PolicyPanel):
        self._monitor = monitor
        self._drawing = drawing
        self._policy = policy
        self._listing = False  # set while the frame list is rewritten, so that is not a frame choice
        gui = server.gui
        with gui.add_folder("Camera"):
            self.path = gui.add_text("image or folder", _shown_path(DEFAULT_FRAMES_DIR),
                                     hint="an image file, or a folder of frames (its *_background images are skipped)")
            self.calibration = gui.add_text("calibration", "",
                                            hint="OpenCV FileStorage YAML/JSON with the gripper plane; "
                                                 "empty: camera.yml beside the image(s)")
            self.load_button = gui.add_button("Load", hint="read the frames and perceive the first one")
            self.load_button.on_click(lambda _: self.load())
            self.frame = gui.add_dropdown("frame", (NO_FRAMES,), disabled=True,
                                          hint="the frame of the folder to perceive")
            self.frame.on_update(lambda _: self._choose_frame())
            self.result = gui.add_markdown("no image loaded: press Load")
            self.ring = gui.add_markdown("")
            self.use_for_policy = gui.add_checkbox(
                "use image f for policy", False,
                hint="Suggest and Preflight use this frame's flexibility instead of the GNN's estimate "
                     "of the simulated rope")
            self.use_for_policy.on_update(lambda _: self._hand_to_policy())
        monitor.on_source(self._show_source)
        monitor.on_reading(self._show)

    def load(self) -> None:
        self.result.content = f"loading {self.path.value}..."
        self._monitor.request_load(self.path.value.strip(), self.calibration.value.strip() or None)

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
        else:
            p = reading.perception
            self.result.content = (
                f"**image f = {p.flexibility_per_m:.2f} 1/m** ({name}) · {len(p.particles_m)} particles "
                f"(cyan, beside the simulated rope), rope radius {1000 * p.rope_radius_m:.1f} mm · "
                f"perceived in {p.timings_ms['total']:.0f} ms")
            ring = p.ring_pose
            self.ring.content = ("ring: no ArUco marker of the layout seen" if ring is None else
                                 f"ring: centre ({100 * ring.centre_m[0]:.1f}, {100 * ring.centre_m[1]:.1f}, "
                                 f"{100 * ring.centre_m[2]:.1f}) cm in the camera's world, angle "
                                 f"{math.degrees(ring.angle_rad):.1f}°, markers {ring.marker_ids}, "
                                 f"reprojection {ring.reprojection_px:.2f} px")
        self._hand_to_policy()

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
