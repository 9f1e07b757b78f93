"""The simulated cell of a trial: the paper's seven DLOs, the scenes, and the frame the camera sees.

The paper's real experiment (Sec. V-C): seven DLOs (wire rope, rubber rope, thick nylon, medium
nylon, thin nylon, soaked thin nylon, silk), a ring of inner radius 1 cm, depth 4 cm and outer
radius 4 cm, at three ring angles (about 66, 90 and 110 degrees, the paper's theta). The robot
first grasps the DLO at the estimation grasp (the paper's p_10) and holds it in front of the
camera, which also sees the ring's markers; the frame is all the robot learns the rope's
flexibility and the ring's pose from.

Here the rope's materials are ``sim.materials.PRESETS`` (named as in the paper), the rest of a scene
is drawn as the insertion task draws it (``sim.env.TaskConfig``: ring centre within a 10 cm square,
the rope's head within 10 cm), and the estimation frame is rendered by the perception package's
ray caster (``workbench.perception.render``: its lighting, blur and noise) from the rope settled
by ``sim.statics`` at the estimation grasp. The camera's world frame is the task's frame shifted
by ``CAMERA_FROM_TASK_M`` (the same axes: the insertion plane is x-z in both), the cell's
calibration; the arm's move to the estimation pose and back to the table is not simulated (the
rope is laid back where it lay).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from sim.env import TaskConfig
from sim.materials import PRESETS, RopeMaterial
from sim.ring import Ring

PAPER_DLOS = ("wire_rope", "rubber_rope", "thick_nylon", "medium_nylon", "thin_nylon", "soaked_thin_nylon", "silk")
"""Table III's seven DLOs, in the paper's order, as ``sim.materials.PRESETS`` names."""
PAPER_ANGLES_DEG = (66.0, 90.0, 110.0)
"""Table III's ring angles (the paper's theta, "approximated from image perception")."""
PAPER_RING = dict(inner_radius_m=0.01, outer_radius_m=0.04, depth_m=0.04)
"""The real ring: "the same configuration as the one in the simulation"."""
CAMERA_FROM_TASK_M = np.array([0.34, 0.0, 0.57])
"""Task frame -> camera world frame: puts the task's nominal ring (0.20, 0, 0.30) where the renderer's
rings are (x 0.49-0.59, z 0.82-0.92), right of the rope held at the estimation grasp (0, 0, 1)."""
DLO_RGB = {
    "wire_rope": (0.62, 0.62, 0.66),
    "rubber_rope": (0.12, 0.12, 0.14),
    "thick_nylon": (0.92, 0.88, 0.78),
    "medium_nylon": (0.10, 0.35, 0.85),
    "thin_nylon": (0.95, 0.55, 0.10),
    "soaked_thin_nylon": (0.55, 0.30, 0.10),
    "silk": (0.85, 0.10, 0.15),
}
"""Albedo of each DLO in the rendered frames (so that a contact sheet tells them apart)."""
TABLE_ROPE_NOISE_M = 0.001
"""Observation noise (sigma per coordinate) of the rope lying on the table as the policy sees it:
the perception's particle error rounded up (README: RMS 0.25-0.34 mm, max 0.74 mm)."""


TUNING_SEED = 0
"""Grid seed whose frames (two per DLO and angle, 42) the segmentation below was tuned on; `dlo
trial` defaults to another (``EVALUATION_SEED``)."""
EVALUATION_SEED = 1


def segmentation():
    """How the cell's camera finds the rope: the difference to the frame taken before the rope
    entered the view (``render_estimation_frame``'s background), since a grey wire rope, a black
    rubber one and a cream nylon have no colour to segment by (colour thresholds found 24 of the 42
    tuning frames). The signed difference is blurred by 1 px first and thresholded at 10 grey
    levels: a 1.5 mm grey wire rope in front of a grey wall is only 15-20 levels lighter than it
    (median 17 along the rope in a tuning frame), under the unblurred threshold of 20 that the
    sensor noise of two frames needs; blurred, the noise is about a quarter and 10 leaves no false
    pixel away from the rope in any tuning frame, while the mask covers 92 % of the wire rope's
    particles (76 % unblurred at 20). A closing of 11 px joins the dashes that a braid's light
    stripes leave. Measured on the tuning frames: 41 of 42 perceived (the miss: a wire rope at 90
    degrees whose mask breaks in two at the grasp), against 40 unblurred at 20 and 30 with the
    pipeline's defaults (40, 5 px); a 15 px closing saved that frame but lost six others."""
    from workbench.perception.segment import SegmentConfig

    return SegmentConfig(method="background", difference_threshold=10, difference_blur_px=1.0, close_px=11, open_px=1)


def dlo_material(name: str) -> RopeMaterial:
    if name not in PRESETS:
        raise ValueError(f"unknown DLO {name!r}: choose from {', '.join(PAPER_DLOS)}")
    return PRESETS[name]


@dataclasses.dataclass(frozen=True)
class TrialScene:
    """The truth of one trial (task frame, SI units)."""

    dlo: str
    angle_deg: float
    ring: Ring
    head_x_m: float
    seed: int
    """Seed of everything random in the trial (scene, frame, observation noise)."""

    @property
    def material(self) -> RopeMaterial:
        return dlo_material(self.dlo)

    def env_scene(self) -> dict:
        """The scene as ``sim.env.DLOInsertionEnv.set_scenes`` takes it (one environment)."""
        return {
            "ring_centre_m": np.array([self.ring.centre_m]),
            "ring_angle_rad": np.array([self.ring.angle_rad]),
            "ring_radius_m": np.array([self.ring.inner_radius_m]),
            "materials": [self.material],
            "head_x_m": np.array([self.head_x_m]),
        }


def sample_scene(dlo: str, angle_deg: float, seed: int, task: TaskConfig = TaskConfig()) -> TrialScene:
    """A trial's truth: the ring at ``angle_deg`` (the paper's theta) and the rest drawn as the task does."""
    dlo_material(dlo)
    rng = np.random.default_rng(seed)
    x = task.ring_centre_m[0] + rng.uniform(-task.ring_box_half_m, task.ring_box_half_m)
    z = task.ring_centre_m[1] + rng.uniform(-task.ring_box_half_m, task.ring_box_half_m)
    ring = Ring(centre_m=(float(x), 0.0, float(z)), angle_rad=math.radians(angle_deg), **PAPER_RING).validated()
    head_x = task.rope_head_x_m + rng.uniform(-task.rope_shift_half_m, task.rope_shift_half_m)
    return TrialScene(dlo, float(angle_deg), ring, float(head_x), int(seed))


def ring_in_camera_world(ring: Ring) -> Ring:
    return dataclasses.replace(ring, centre_m=tuple(float(v) for v in np.asarray(ring.centre_m) + CAMERA_FROM_TASK_M))


def ring_in_task(centre_camera_world_m, angle_rad: float, like: Ring) -> Ring:
    """A ring pose perceived in the camera's world frame, in the task frame (its size is the ring's spec)."""
    centre = np.asarray(centre_camera_world_m, dtype=float) - CAMERA_FROM_TASK_M
    return dataclasses.replace(like, centre_m=tuple(float(v) for v in centre), angle_rad=float(angle_rad))


def render_estimation_frame(scene: TrialScene, held_rope_m: np.ndarray):
    """(BGR frame, background frame, camera) of the rope held at the estimation grasp beside the
    ring, as the cell's camera sees it, and the same view before the rope entered it (a grey wire
    rope or a black rubber one has no colour to segment by: the pipeline's background difference
    finds every DLO). ``held_rope_m``: (40, 3) settled particles in the camera's world frame
    (``workbench.perception.render.settle_ropes``)."""
    from workbench.perception.render import Renderer, sample_camera
    from workbench.perception.render import sample_scene as sample_look

    rng = np.random.default_rng([scene.seed, 1])
    camera = sample_camera(rng)
    look = sample_look(rng, held_rope_m)
    look = dataclasses.replace(
        look,
        ring=ring_in_camera_world(scene.ring),
        rope_rgb=DLO_RGB.get(scene.dlo, look.rope_rgb),
        rope_radius_m=float(np.clip(scene.material.radius_m, 0.0015, 0.004)),
    )
    renderer = Renderer(camera)
    background = renderer.render(
        dataclasses.replace(look, rope_positions_m=None), np.random.default_rng([scene.seed, 3])
    )
    return renderer.render(look, rng), background, camera


def observed_table_rope(table_rope_m: np.ndarray, seed: int) -> np.ndarray:
    """The rope on the table as the policy sees it: the truth with ``TABLE_ROPE_NOISE_M`` noise,
    never below the table top (a rope seen on the table is on it; a grasp point 1 mm inside the
    table was refused by the bridge in 6 of 210 trials)."""
    rng = np.random.default_rng([seed, 2])
    seen = np.asarray(table_rope_m, dtype=float) + rng.normal(0.0, TABLE_ROPE_NOISE_M, np.shape(table_rope_m))
    seen[..., 2] = np.maximum(seen[..., 2], 0.0)
    return seen
