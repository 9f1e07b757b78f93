"""Which scenes any primitive of a hand-built family inserts: how far the floppy ropes can go.

Table II asks how often a policy succeeds. This asks, for the scenes of one flexibility band (by
default the floppiest fifth of f in the Table II distribution), how often at least one primitive
of a family a person would try succeeds, per ring angle. The family is the quasi-static strategy
for silk-like ropes, which cannot be pushed: grasp the rope 7-11 cm behind its head, turn the hand
a quarter turn so the head hangs down, and stop over the entry face's centre (or 1-2 cm beside it,
so the rope slides down the hole's wall), 2 or 4 cm before the face. Where the face turns sideways
or down (theta >= pi/2) the same recipe, clipped to the action rectangle, hangs the rope in front
of it. A scene that no member inserts is evidence, not proof, that no open-loop primitive will;
the fraction that one inserts shows what a policy could reach there.
"""

from __future__ import annotations

import itertools

import numpy as np

from models.policy_eval import ANGLE_RANGES_RAD

GRASP_INDICES = (6, 7, 8, 9)
"""Particles behind the head (1.2 cm apart): 7.2-10.8 cm of rope hangs below the hand."""
LATERAL_OFFSETS_M = (0.0, 0.01, 0.02)
STOPS_M = (-0.04, -0.06)
"""End pose along the insertion direction from the ring centre: 2 and 4 cm before the entry face."""
HANG_ROTATION_RAD = np.pi / 2
"""The hand's rotation from the grasp from above that points the clamp up and the head down."""


def hang_and_lower_actions(ring_angle_rad: np.ndarray, grasp_index: int, lateral_offset_m: float,
                           stop_m: float, depth_m: float = 0.04) -> np.ndarray:
    """Actions (E, 7) of one family member for rings with the given angles."""
    from sim.env import NUM_PARTICLES
    from sim.primitive import PrimitiveConfig, unit_from_range

    config = PrimitiveConfig()
    theta = np.asarray(ring_angle_rad, dtype=float)
    # the point straight above the entry face's centre, c - a h/2 + mu z, at s = stop: a_z = -cos theta
    a_z = -np.cos(theta)
    mu = (stop_m + 0.5 * depth_m) / np.where(np.abs(a_z) < 1e-6, -1e-6, a_z)
    t = mu * np.sin(theta) + lateral_offset_m
    action = np.zeros((len(theta), 7))
    action[:, 0] = unit_from_range(grasp_index, (1, NUM_PARTICLES - 2))
    action[:, 1] = unit_from_range(-0.20, config.p0_s_range_m)  # start well before the ring, on the same line
    action[:, 2] = unit_from_range(t, config.p0_t_range_m)
    action[:, 3] = unit_from_range(stop_m, config.pT_s_range_m)
    action[:, 4] = unit_from_range(t, config.pT_t_range_m)
    action[:, 5] = action[:, 6] = unit_from_range(HANG_ROTATION_RAD, config.rotation_range_rad)
    return action.astype(np.float32)


def family():
    """Every (grasp index, lateral offset [m], stop [m]) of the family."""
    return list(itertools.product(GRASP_INDICES, LATERAL_OFFSETS_M, STOPS_M))


def ceiling(theta: str = "rand", scenes: int = 512, seed: int = 12345, band=(0.8, 1.0),
            ring_radius_m: float = 0.01, model=None, angle_range_rad=None, progress=None) -> dict:
    """Per angle range: scenes of the band, the fraction any family member inserts, and (with
    ``model``, a policy trained with f) the fraction the policy inserts."""
    from models.insertion_policy import true_flexibility
    from sim.env import DLOInsertionEnv, TaskConfig

    low, high = float(band[0]), float(band[1])
    if not 0.0 <= low < high <= 1.0:
        raise ValueError(f"band = {band}: give quantiles 0 <= low < high <= 1 of f, e.g. 0.8,1.0 (floppiest fifth)")
    options = {"ring_radius_m": ring_radius_m}
    if angle_range_rad is not None:
        options["ring_angle_range_rad"] = tuple(angle_range_rad)
    probe = DLOInsertionEnv(scenes, TaskConfig(theta=theta, flexibility="given"), flexibility_fn=true_flexibility)
    probe.reset_batch(seed=seed, options=options)
    all_scenes = probe.scenes
    f = all_scenes["flexibility"]
    f_low, f_high = np.quantile(f, [low, high])
    keep = np.flatnonzero((f >= f_low) & (f <= f_high))
    picked = {k: ([v[i] for i in keep] if k == "materials" else np.asarray(v)[keep]) for k, v in all_scenes.items()}
    env = DLOInsertionEnv(len(keep), TaskConfig(theta=theta, flexibility="given"), flexibility_fn=true_flexibility)
    any_success = np.zeros(len(keep), dtype=bool)
    members = family()
    for k, (grasp, offset, stop) in enumerate(members):
        env.set_scenes(picked)
        _, infos = env.step_batch(hang_and_lower_actions(picked["ring_angle_rad"], grasp, offset, stop))
        any_success |= np.array([i["success"] for i in infos])
        if progress is not None:
            progress(k + 1, len(members) + (model is not None))
    policy_success = None
    if model is not None:
        obs = env.set_scenes(picked)
        _, infos = env.step_batch(model.predict(obs, deterministic=True)[0])
        policy_success = np.array([i["success"] for i in infos])
        if progress is not None:
            progress(len(members) + 1, len(members) + 1)
    angle = picked["ring_angle_rad"]
    rows = []
    for name, (a0, a1) in [*ANGLE_RANGES_RAD.items(), ("all", (-np.inf, np.inf))]:
        m = (angle >= a0) & (angle < a1) if name != "all" else np.ones(len(keep), bool)
        if not m.any():
            continue
        row = {"angle_range": name, "scenes": int(m.sum()), "any_family_success_rate": float(any_success[m].mean())}
        if policy_success is not None:
            row["policy_success_rate"] = float(policy_success[m].mean())
            row["policy_or_family_success_rate"] = float((policy_success | any_success)[m].mean())
        rows.append(row)
    width = high - low
    return {"theta": theta, "band_quantiles": [low, high], "f_range_per_m": [float(f_low), float(f_high)],
            "family_size": len(members), "rows": rows,
            "band_rate_needed_for_85_6": float(max(0.0, (0.856 - (1.0 - width)) / width))}
