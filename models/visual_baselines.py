"""The paper's visual baselines (VB w/o f, VB w/ f) as policies over the insertion env's scenes.

VB w/o f: grasp the paper's particle i_p = 5 (ours: 4, counted from the head), hold the rope
horizontally (head towards the ring), look at the angle the head sags below the gripper (the
angle formed by gripping point and DLO tip; measured here on the settled simulated rope, which is
what a camera would see), and rotate the gripper by it so that the head lies along the ring's
axis; start before the entry face on the axis and push through along it.
VB w/ f: the same, with the grasp index from a square-root function of the flexibility f
(stiff ropes are grasped further from the head): i_p = clip(20 - 2.3 sqrt(max(f, 0)), 2, 20).
Both are expressed as actions of ``sim.primitive`` (inverted rectangle mapping) in the env's task
layout, so they run through exactly the same primitive, simulator and reward as the learned policies.
"""

from __future__ import annotations

import numpy as np

from sim.primitive import GRASP_PITCH_RAD, PrimitiveConfig, head_down_pitch, unit_from_range
from sim.statics import HangSpec, settle_hanging

VB_GRASP_INDEX = 4
"""The paper's i_p = 5 (1-based from the head) in our 0-based indices."""


def vb_grasp_index(flexibility: np.ndarray) -> np.ndarray:
    """Square-root rule of VB w/ f: near the head for flexible ropes, further for stiff ones."""
    return np.clip(np.rint(20.0 - 2.3 * np.sqrt(np.maximum(flexibility, 0.0))), 2, 20).astype(int)


def head_sag_rad(materials, grasp_index: np.ndarray, num_particles: int, segment_length_m: float) -> np.ndarray:
    """Angle [rad] by which the head (grip -> particle 0) sags below horizontal when the rope is
    held horizontally with the head side free (one batched settle)."""
    specs = [HangSpec(m, num_particles, int(g), 0.0, segment_length_m) for m, g in zip(materials, grasp_index)]
    pos = settle_hanging(specs)
    grip = pos[np.arange(len(specs)), grasp_index]
    head = pos[:, 0]
    d = head - grip  # the head is behind the clamp (towards -x)
    return np.arctan2(-d[:, 2], -d[:, 0])


def visual_baseline_actions(env, with_flexibility: bool, config: PrimitiveConfig | None = None) -> np.ndarray:
    """Actions (E, 7) of VB w/ f or VB w/o f for the env's current scenes, in the env's task layout
    (``config``, default ``env.primitive``): the same rule in both, the end pose as close to the
    entry face as the layout allows (the arm's hand 2 cm before it, the paper's picker at it)."""
    config = env.primitive if config is None else config
    from sim.env import NUM_PARTICLES, SEGMENT_LENGTH_M

    s = env.scenes
    if not s:
        raise RuntimeError("reset the env before asking the visual baseline for actions")
    E = env.num_envs
    if with_flexibility:
        if "flexibility" not in s:
            raise ValueError("VB w/ f needs an env that observes the flexibility")
        grasp = vb_grasp_index(s["flexibility"])
    else:
        grasp = np.full(E, VB_GRASP_INDEX)
    sag = head_sag_rad(s["materials"], grasp, NUM_PARTICLES, SEGMENT_LENGTH_M)
    theta = s["ring_angle_rad"]
    head_length = grasp * SEGMENT_LENGTH_M
    action = np.zeros((E, 7))
    action[:, 0] = unit_from_range(grasp, (1, NUM_PARTICLES - 2))
    # start on the axis with the head a few cm before the entry face; end pushed through
    action[:, 1] = unit_from_range(-(0.02 + 0.03 + head_length), config.p0_s_range_m)
    action[:, 2] = unit_from_range(0.0, config.p0_t_range_m)
    action[:, 3] = unit_from_range(config.pT_s_range_m[1], config.pT_s_range_m)
    action[:, 4] = unit_from_range(0.0, config.pT_t_range_m)
    # Held horizontally (the grasp pose, head towards +x) the head sags by `sag` below the tangent
    # line; if that shape turns with the gripper (the baseline's assumption), the hand's rotation
    # head_down - sag from the grasp lays the head on the axis (`head_sag_rad` measures the
    # mirror image, head towards -x, hence minus).
    rotation = head_down_pitch(theta) - GRASP_PITCH_RAD - sag
    action[:, 5] = unit_from_range(rotation, config.rotation_range_rad)
    action[:, 6] = action[:, 5]
    return action.astype(np.float32)
