"""Policy primitives on the arm's planner: ``arm_plannable`` (what the twin search, the Policy
panel and the trial ask of every candidate) and how many of a policy's primitives the planner
accepts (``scene_primitives`` and ``plan_all``, the analysis behind ``dlo policy reach``).

``dlo policy reach`` draws scenes of the insertion task (``sim.env.DLOInsertionEnv(N,
TaskConfig(theta, flexibility))``, ``reset_batch(seed)``), takes the policy's deterministic actions
(or, with ``--uniform``, actions drawn uniformly in [-1, 1]^7), decodes them
(``sim.primitive.decode_action``), builds the bridge's primitive and ring exactly as the workbench
does (``workbench.bridge_messages.suggestion_message`` and ``ring_message``, which the Robot panel's
``workbench.app.robot.suggestion_primitive`` and ``ring_obstacle`` wrap) and plans each in-process
from the ready pose with the default ``T_base_sim``; it prints the number planned and the refusals
grouped by code, segment and colliding pair.

A policy decodes correctly only with the sim/ conventions it was trained with (the ring angle,
the arm layout). An analysis of the policies, not part of the bridge: it imports sim/, models/, the
primitive conversion (``workbench.bridge_messages``, not the viewer) and the bridge's planner, and counts refusals by their structured
details (``ProtocolError.details``), never by parsing their words. The command line is
``workbench.cli.policy``'s.
"""

from __future__ import annotations

import collections
from types import SimpleNamespace

import numpy as np

from workbench.bridge.frames import default_T_base_sim
from workbench.bridge.kinematics import READY_Q, Kinematics, robot_spec
from workbench.bridge.planner import Planner, PlannerConfig, Primitive, ring_from_message
from workbench.bridge.protocol import ProtocolError


def arm_plannable(layout: str = "arm", planner_config: PlannerConfig = PlannerConfig()):
    """``plannable(knowledge, action) -> bool`` for ``models.twin_search``: the bridge's planner
    (Panda, default ``T_base_sim``, from the ready pose, the measured ring as an obstacle) on the
    primitive exactly as the workbench sends it (``workbench.bridge_messages.suggestion_message``); None
    for the paper layout, which is not an arm. The bridge's bound on planning time (2 s of wall
    clock) is kept by default, so a loaded machine refuses as the bridge would; a larger
    ``planner_config.max_planning_time_s`` asks about the geometry alone."""
    if layout != "arm":
        return None
    from sim.env import NUM_PARTICLES
    from sim.primitive import decode_action, layout_config
    from sim.ring import Ring
    from workbench.bridge_messages import ring_message, suggestion_message

    planner, T = Planner(Kinematics(robot_spec("panda")), planner_config), default_T_base_sim().tolist()
    config = layout_config(layout)

    def plannable(know, action) -> bool:
        d = decode_action(np.asarray(action)[None], know.ring_centre_m, know.ring_angle_rad, NUM_PARTICLES, config)
        suggestion = SimpleNamespace(
            rope_m=know.rope_m,
            grasp_index=int(d["grasp_index"][0]),
            start_pose=d["start_pose"][0],
            end_pose=d["end_pose"][0],
        )
        ring = Ring(
            centre_m=tuple(know.ring_centre_m),
            angle_rad=float(know.ring_angle_rad),
            inner_radius_m=float(know.ring_radius_m),
        )
        try:
            planner.plan_primitive(
                Primitive.from_message({**suggestion_message(suggestion, config).to_message(), "T_base_sim": T}),
                READY_Q,
                ring=ring_from_message(ring_message(ring).to_message()),
            )
        except ProtocolError:
            return False
        return True

    return plannable


def refusal_reason(err: ProtocolError) -> str:
    """``code: segment[ | pairs][ (link / joint / reason)]`` of a refusal, from its details."""
    d = err.details or {}
    text = f"{err.code.value}: {d.get('segment', '?')}"
    if d.get("pairs"):
        text += " | " + ", ".join(" / ".join(pair) for pair in d["pairs"])
    extra = [f"{k} {d[k]}" for k in ("link", "joint", "reason") if k in d]
    return text + (f" ({', '.join(extra)})" if extra else "")


def scene_primitives(policy_path: str | None, theta: str, scenes: int, seed: int, uniform: bool):
    """(primitive message, ring message) per scene, built as the workbench builds them."""
    import torch

    from models.insertion_policy import load_policy, observes_flexibility, true_flexibility
    from sim.env import DLOInsertionEnv, Flexibility, TaskConfig
    from sim.primitive import ACTION_DIM, decode_action, layout_config
    from sim.ring import Ring
    from workbench.bridge_messages import ring_message, suggestion_message

    torch.set_num_threads(1)
    policy = None if uniform else load_policy(policy_path, expect_layout="arm")  # the arm's poses are planned
    with_f = policy is not None and observes_flexibility(policy)
    flexibility = Flexibility.GIVEN if with_f else Flexibility.NONE
    env = DLOInsertionEnv(
        scenes,
        task=TaskConfig(theta=theta, flexibility=flexibility),
        flexibility_fn=true_flexibility if with_f else None,
    )
    obs = env.reset_batch(seed=seed)
    if policy is None:
        actions = np.random.default_rng(seed).uniform(-1.0, 1.0, (scenes, ACTION_DIM))
    else:
        actions = policy.predict(obs, deterministic=True)[0]
    s = env.scenes
    rope = env._start
    decoded = decode_action(actions, s["ring_centre_m"], s["ring_angle_rad"], rope.shape[1])
    out = []
    for e in range(scenes):
        suggestion = SimpleNamespace(
            rope_m=rope[e],
            grasp_index=int(decoded["grasp_index"][e]),
            start_pose=decoded["start_pose"][e],
            end_pose=decoded["end_pose"][e],
        )
        ring = Ring(
            centre_m=tuple(s["ring_centre_m"][e]),
            angle_rad=float(s["ring_angle_rad"][e]),
            inner_radius_m=float(s["ring_radius_m"][e]),
        )
        out.append((suggestion_message(suggestion, layout_config("arm")).to_message(), ring_message(ring).to_message()))
    return out


def plan_all(cases, T_base_sim: np.ndarray, with_ring: bool = True, planner: Planner | None = None):
    """(number planned, Counter of refusal reasons)."""
    planner = planner or Planner(Kinematics(robot_spec("panda")))
    reasons: collections.Counter = collections.Counter()
    ok = 0
    for msg, ring in cases:
        primitive = Primitive.from_message({**msg, "T_base_sim": np.asarray(T_base_sim).tolist()})
        try:
            planner.plan_primitive(primitive, READY_Q, ring=ring_from_message(ring) if with_ring else None)
            ok += 1
        except ProtocolError as err:
            reasons[refusal_reason(err)] += 1
    return ok, reasons
