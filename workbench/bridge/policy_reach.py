"""How many of a policy's primitives the bridge's planner accepts: ``python -m workbench.bridge.policy_reach``.

Draws scenes of the insertion task (``sim.env.DLOInsertionEnv(N, TaskConfig(theta, flexibility))``,
``reset_batch(seed)``), takes the policy's deterministic actions (or, with ``--uniform``, actions
drawn uniformly in [-1, 1]^7), decodes them (``sim.primitive.decode_action``), builds the bridge's
primitive and ring exactly as the workbench does (``workbench.app.robot.suggestion_primitive`` and
``ring_obstacle``) and plans each in-process from the ready pose with the default ``T_base_sim``.
Prints the number planned and the refusals grouped by code, segment and colliding pair.

A policy decodes correctly only with the sim/ conventions it was trained with (the ring angle
changed in commit 966e403, the task's layout - rope head towards the ring, hand rotations from
the grasp - for the arm). Not used by the bridge itself; imports sim/, models/ and the app.
"""

from __future__ import annotations

import argparse
import collections
import json
import re
import sys
from types import SimpleNamespace

import numpy as np

from .frames import default_T_base_sim
from .kinematics import READY_Q, Kinematics, robot_spec
from .planner import Planner, Primitive, ring_from_message
from .protocol import ProtocolError


def refusal_reason(err: ProtocolError) -> str:
    """``code: segment[ | pair]`` of a refusal, without its numbers."""
    msg = err.message
    if err.code.value == "out_of_workspace":
        return f"{err.code.value}: {msg.split(' TCP position')[0].split(' at t = ')[0]}"
    segment = msg.split(":")[0]
    if "collision between " in msg:
        return f"{err.code.value}: {segment} | {msg.split('collision between ')[1].split(' at t = ')[0]}"
    if "no IK solution" in msg:
        return f"{err.code.value}: {segment} (no IK solution)"
    if "jumps" in msg:
        return f"{err.code.value}: {segment} (IK branch switch)"
    m = re.search(r"joint (\d)", msg)
    return f"{err.code.value}: {segment}" + (f" (joint {m.group(1)})" if m else "")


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


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m workbench.bridge.policy_reach", description=__doc__.split("\n")[0])
    parser.add_argument("--policy", help="exported .pt actor or SB3 .zip (not with --uniform)")
    parser.add_argument("--uniform", action="store_true", help="uniform random actions instead of a policy")
    parser.add_argument("--theta", choices=("rand", "fix"), default="rand")
    parser.add_argument("--scenes", type=int, default=100)
    parser.add_argument("--seed", type=int, default=123)
    parser.add_argument("--no-ring", action="store_true", help="plan without the ring obstacle")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    if not args.uniform and not args.policy:
        parser.error("give --policy PATH or --uniform")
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


if __name__ == "__main__":
    sys.exit(main())
