"""The workbench's viser application: a live Warp rope next to a ring, with controls.

Layout (one concept per file):
- ``params``: the ranges the GUI offers, in the units a person reads (cm, degrees, g/m).
- ``state``: the dataclass holding what the viewer shows, readable by tests server-side.
- ``controller``: owns the simulator; validates, clamps or refuses every change; steps a frame.
- ``loop``: the background thread that steps the controller in real time at 60 Hz.
- ``scene``: draws rope, particles, ring, table and gripper; updates handles in place.
- ``panels``: the GUI folders; one-line callbacks into the controller.
- ``viewer``: puts the above together around one ``viser.ViserServer``.
- ``cli``: ``add_arguments`` / ``run`` for ``dlo workbench`` and ``python -m workbench.app``.

Imports sim and viser only: no torch, no models (yet), no bridge.
"""

from workbench.app.controller import RopeController
from workbench.app.state import ViewerConfig, ViewerState
from workbench.app.viewer import WorkbenchViewer

__all__ = ["RopeController", "ViewerConfig", "ViewerState", "WorkbenchViewer"]
