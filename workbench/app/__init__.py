"""The workbench's viser application: a live Warp rope next to a ring, with controls.

Layout (one concept per file):
- ``params``: the ranges the GUI offers, in the units a person reads (cm, degrees, g/m).
- ``state``: the dataclass holding what the viewer shows, readable by tests server-side.
- ``controller``: owns the simulator; validates, clamps or refuses every change; steps a frame.
- ``loop``: the background thread that steps the controller in real time at 60 Hz.
- ``scene``: draws rope, particles, ring, table and gripper; updates handles in place.
- ``panels``: the GUI folders; one-line callbacks into the controller.
- ``flexibility`` / ``flexibility_panel``: the GNN's and eq. (2)'s f of the current material under
  the estimation grasp (``models.flex_data``), on a worker thread; the folder and its live plot.
- ``policy`` / ``policy_panel``: the SAC policy's Suggest (drawn by ``scene.SuggestionMarkers``),
  Preview (played by the controller in the live simulation) and the batched Preflight.
- ``camera`` / ``camera_panel``: the Camera folder: an image or folder of frames perceived by
  ``workbench.perception`` on a worker thread, drawn beside the simulated rope
  (``scene.ImageRope``), its f optionally handed to the policy.
- ``camera_overlay``: the Camera folder's picture (the frame, the perceived rope and the ring's
  markers drawn over it) and the ring angle as the paper's theta.
- ``plots``: labelled uPlot axes with room for their ticks.
- ``worker``: ``Job``, one background job of the page (refused while running, its failure shown).
- ``sweep_panel``: the Sweep folder: success against ring angle for the rope and policy, on a thread.
- ``runs`` / ``runs_panel``: Previews and robot runs recorded, saved under ``runs/workbench`` (with
  viser's scene recording and an offline page) and replayed from the Runs folder.
- ``bench``: ``dlo bench workbench``, the latency and rate figures measured in a running viewer.
- ``robot``: ``RobotLink``, the bridge child process and its clients, GUI-free (Plan, Arm, Run, STOP).
- ``robot_panel``: the STOP button and the Robot folder; one-line callbacks into ``RobotLink``.
- ``trial`` / ``trial_panel``: the Trial folder inside Robot: one trial of ``workbench.trial``
  (perception, policy, plan, execution, rope) on the page's rope and ring against the page's bridge,
  on a thread, stage by stage, and the last trials with their failed stage.
- ``arm``: the Franka arm from its URDF (viser's ``ViserUrdf``) at the bridge's base frame, the
  planned TCP path, and ``ArmHolder``: the joints that hold the rope at the clamp while idle.
- ``viewer``: puts the above together around one ``viser.ViserServer``.
- ``cli``: ``add_arguments`` / ``run`` for ``dlo workbench`` and ``python -m workbench.app``.

Imports sim, viser, models (``load_estimator``, ``load_policy``, the flexibility data's settles,
``twin_search`` for Suggest's twin search with ``workbench.policy_reach.arm_plannable`` as its planner
check; ``workbench.trial`` for the Trial folder;
torch and SB3 come with them, imported when the folders are built, and a failed import only
disables its folder), ``workbench.perception`` (cv2, for the Camera folder; imported when a frame
is loaded), and of the bridge its client, ``local`` (to spawn it), ``frames`` and ``kinematics``
(the idle arm's IK).
``bridge.local`` imports the planner modules too (for its in-process bridge), but
the planner and the backend the workbench uses run in the bridge's own process.
"""

from workbench.app.controller import RopeController
from workbench.app.state import ViewerConfig, ViewerState
from workbench.app.viewer import WorkbenchViewer

__all__ = ["RopeController", "ViewerConfig", "ViewerState", "WorkbenchViewer"]
