"""How many of a policy's primitives the bridge's planner accepts: ``dlo policy reach``.

Draws scenes of the insertion task (``sim.env.DLOInsertionEnv(N, TaskConfig(theta, flexibility))``,
``reset_batch(seed)``), takes the policy's deterministic actions (or, with ``--uniform``, actions
drawn uniformly in [-1, 1]^7), decodes them (``sim.primitive.decode_action``), builds the bridge's
primitive and ring exactly as the workbench does (``workbench.app.robot.suggestion_primitive`` and
``ring_obstacle``) and plans each in-process from the ready pose with the default ``T_base_sim``.
Prints the number planned and the refusals grouped by code, segment and colliding pair.

A policy decodes correctly only with the sim/ conventions it was trained with (the ring angle
changed in commit 966e403, the task's layout - rope head towards the ring, hand rotations from
the grasp - for the arm). An analysis of the policies, not part of the bridge: it imports sim/,
models/, the app's primitive conversion and the bridge's planner, and counts refusals by their
structured details (``ProtocolError.details``), never by parsing their words.
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
from types import SimpleNamespace

import numpy as np

from workbench.bridge.frames import default_T_base_sim
from workbench.bridge.kinematics import READY_Q, Kinematics, robot_spec
from workbench.bridge.planner import Planner, Primitive, ring_from_message
from workbench.bridge.protocol import ProtocolError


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

    from models.insertion_policy import load_policy, true_flexibility
    from sim.env import NUM_PARTICLES, DLOInsertionEnv, TaskConfig
    from sim.primitive import decode_action
    from sim.ring import Ring
    from workbench.app.robot import ring_obstacle, suggestion_primitive

    torch.set_num_threads(1)
    policy = None if uniform else load_policy(policy_path)
    with_f = policy is not None and policy.observation_space.shape[0] == 2 * NUM_PARTICLES + 5
    env = DLOInsertionEnv(scenes, task=TaskConfig(theta=theta, flexibility="given" if with_f else "none"),
                          flexibility_fn=true_flexibility if with_f else None)
    obs = env.reset_batch(seed=seed)
    if policy is None:
        actions = np.random.default_rng(seed).uniform(-1.0, 1.0, (scenes, 7))
    else:
        actions = policy.predict(obs, deterministic=True)[0]
    s = env.scenes
    rope = env._start
    decoded = decode_action(actions, s["ring_centre_m"], s["ring_angle_rad"], rope.shape[1])
    out = []
    for e in range(scenes):
        suggestion = SimpleNamespace(rope_m=rope[e], grasp_index=int(decoded["grasp_index"][e]),
                                     start_pose=decoded["start_pose"][e], end_pose=decoded["end_pose"][e])
        ring = Ring(centre_m=tuple(s["ring_centre_m"][e]), angle_rad=float(s["ring_angle_rad"][e]),
                    inner_radius_m=float(s["ring_radius_m"][e]))
        out.append((suggestion_primitive(suggestion), ring_obstacle(ring)))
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


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--policy", help="exported .pt actor or SB3 .zip (not with --uniform)")
    p.add_argument("--uniform", action="store_true", help="uniform random actions instead of a policy")
    p.add_argument("--theta", choices=("rand", "fix"), default="rand")
    p.add_argument("--scenes", type=int, default=100)
    p.add_argument("--seed", type=int, default=123)
    p.add_argument("--no-ring", action="store_true", help="plan without the ring obstacle")
    p.add_argument("--json", action="store_true")


def run(args) -> int:
    if not args.uniform and not args.policy:
        print("dlo policy reach: error: give --policy PATH or --uniform", file=sys.stderr)
        return 2
    cases = scene_primitives(args.policy, args.theta, args.scenes, args.seed, args.uniform)
    ok, reasons = plan_all(cases, default_T_base_sim(), not args.no_ring, Planner(Kinematics(robot_spec("panda"))))
    result = {"planned": ok, "scenes": len(cases), "refusals": dict(reasons.most_common())}
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print(f"{ok}/{len(cases)} planned")
        for reason, n in result["refusals"].items():
            print(f"  {n:4d}  {reason}")
    return 0
