"""The viewer: one viser server, the rope controller, its scene and panels, and the real-time loop."""

from __future__ import annotations

import time

import viser

from workbench.app.controller import RopeController
from workbench.app.loop import RealTimeLoop
from workbench.app.panels import ControlPanels
from workbench.app.scene import RopeScene
from workbench.app.state import ViewerConfig, ViewerState

FRAME_RATE_HZ = 60.0
STATS_PERIOD_S = 0.5
CAMERA_POSITION_M = (0.26, -0.46, 0.32)
CAMERA_LOOK_AT_M = (0.12, 0.0, 0.25)
"""Looking at the insertion plane (x-z) from -y, slightly above; the look-at point sits right of the
scene so the GUI panel (top right) does not cover the rope."""


class WorkbenchViewer:
    """Serve the live rope on ``http://host:port``; ``start()`` begins stepping, ``stop()`` ends everything.

    Binds loopback by default; viser's share-URL feature is never used and its button is hidden.
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 8080, config: ViewerConfig = ViewerConfig(),
                 verbose: bool = False):
        self.controller = RopeController(config)
        self.server = viser.ViserServer(host=host, port=port, verbose=verbose)
        self.server.gui.configure_theme(show_share_button=False, control_width="medium")
        self.server.initial_camera.position = CAMERA_POSITION_M
        self.server.initial_camera.look_at = CAMERA_LOOK_AT_M
        self.scene = RopeScene(self.server.scene, self.controller.snapshot())
        self.panels = ControlPanels(self.server, self.controller)
        self.loop = RealTimeLoop(self._frame, FRAME_RATE_HZ)
        self._last_stats = 0.0

    @property
    def state(self) -> ViewerState:
        return self.controller.state

    @property
    def port(self) -> int:
        return self.server.get_port()

    @property
    def url(self) -> str:
        return f"http://{self.server.get_host()}:{self.port}"

    def _frame(self) -> None:
        snapshot = self.controller.step()
        with self.server.atomic():
            self.scene.update(snapshot)
        now = time.perf_counter()
        if now - self._last_stats >= STATS_PERIOD_S:
            self._last_stats = now
            self.panels.show_stats(self.loop.measured_rate_hz, 1e3 * self.controller.step_seconds,
                                   self.controller.state.resets)

    def start(self) -> "WorkbenchViewer":
        self.loop.start()
        return self

    def stop(self) -> None:
        self.loop.stop()
        self.server.stop()

    def __enter__(self) -> "WorkbenchViewer":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
