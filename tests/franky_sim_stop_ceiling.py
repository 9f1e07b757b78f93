"""How fast can franky-sim's arm be brought to rest? Prints the figures; not a pytest module.

    .venv/bin/python tests/franky_sim_stop_ceiling.py [--runs N] [--variants ...]

franky-sim runs in a child process (workbench/bridge/franky_sim_process.py), franky in this
one, nothing else. The arm moves joints 1 and 7 by 0.6 rad at 0.3 of FR3's limits (the
heartbeat test's motion, sent the way the franka backend sends it), and at its peak commanded
speed (about 0.7 rad/s) one stop is issued. Timed from that call, with the heartbeat test's
definition of rest (joint speed on positions over 20 ms windows below 0.05 rad/s from then on):
when franky's command (q_d, what a real Franka's joint controller tracks) and when franky-sim's
simulated arm (q) came to rest, on the robot's clock (franky-sim's, which on a loaded machine
runs slower than wall time; the rate prints). Variants:

  stop_motion     franky's JointStopMotion at relative_dynamics_factor 1.0 (the franka
                  backend's stop until now): a relative zero target, i.e. back to where the
                  command was when the stop began
  brake           the franka backend's stop: a waypoint at rest at each joint's braking point
  brake_measured  the same from the measured state (q, dq) instead of the commanded one:
                  aiming at where the lagging arm is rather than where its command is
  robot_stop      robot.stop(): the motion generator is cut off, franky-sim holds q_d
  velocity_stop   the same speed as a JointVelocityMotion (velocity control), stopped by a
                  JointVelocityStopMotion: what a velocity-mode backend would give

Last, a bound that no position command within FR3's acceleration limits beats on franky-sim:
its PD (kp, kv per joint; gravity and Coriolis compensated) makes the arm follow the command
like x' = (c - x) kp/kv (the fast pole, near kv/I, is ignored), so the fastest stop in
principle is a bang-bang command acceleration that reverses the command to meet the lagging arm
at rest (jerk ignored, which only makes the bound lower).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import franky  # noqa: E402

from workbench.bridge.backends.franka import FrankaBackend, braking_distance  # noqa: E402
from workbench.bridge.franky_sim_process import FrankySimProcess  # noqa: E402
from workbench.bridge.kinematics import Kinematics, robot_spec  # noqa: E402
from workbench.bridge.timing import time_segment  # noqa: E402

REST_SPEED = 0.05
WINDOW_S = 0.02
SPEED_SCALE = 0.3
DELTA = np.array([0.6, 0, 0, 0, 0, 0, 0.6])
VARIANTS = ("stop_motion", "brake", "brake_measured", "robot_stop", "velocity_stop")


def rest_time(t: np.ndarray, q: np.ndarray) -> float:
    """The heartbeat test's definition: the time after which every 20 ms window's joint
    speed (on positions) stays below 0.05 rad/s."""
    lag = np.searchsorted(t, t - WINDOW_S)
    speed = np.max(np.abs(q - q[lag]), axis=1) / np.maximum(t - t[lag], 1e-3)
    moving = (speed > REST_SPEED) & (t - t[lag] > 0.015)
    if not moving.any():
        return float(t[0])
    last = np.flatnonzero(moving)[-1]
    return float(t[last + 1]) if last + 1 < len(t) else np.inf  # still moving at the end


class _Backend:
    """Just enough of a FrankaBackend for its _motion and _braking_motion."""

    _franky = franky

    def __init__(self, robot):
        self.robot = robot
        self._a_max = np.array(robot.joint_acceleration_limit.get())
        self._j_max = np.array(robot.joint_jerk_limit.get())


def _wait_rest(robot, timeout_s: float = 3.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and np.max(np.abs(robot.state.dq)) > 1e-3:
        time.sleep(0.01)


def one_run(backend: _Backend, variant: str, sign: float) -> dict:
    robot = backend.robot
    robot.recover_from_errors()
    _wait_rest(robot)
    q0 = np.array(robot.current_joint_positions)
    segment = time_segment(
        "joints", np.vstack([q0, q0 + sign * DELTA]), Kinematics(robot_spec("fr3")).limits.scaled(SPEED_SCALE)
    )
    peak = float(np.max(np.abs(segment.dq)))
    if variant == "velocity_stop":
        robot.move(
            franky.JointVelocityMotion(
                (sign * peak * DELTA / 0.6).tolist(),
                duration=franky.Duration(2000),
                relative_dynamics_factor=SPEED_SCALE,
            ),
            asynchronous=True,
        )
    else:
        robot.move(FrankaBackend._motion(backend, segment), asynchronous=True)
    deadline = time.monotonic() + segment.duration_s
    while time.monotonic() < deadline:  # stop at the commanded peak speed
        s = robot.state
        if np.max(np.abs(s.dq_d)) >= 0.99 * peak:
            break
        time.sleep(0.0002)
    speed, lag = float(np.max(np.abs(s.dq))), float(np.max(np.abs(np.subtract(s.q_d, s.q))))
    t0, t0_robot = time.monotonic(), s.time.to_sec()
    if variant == "stop_motion":
        robot.move(franky.JointStopMotion(relative_dynamics_factor=1.0), asynchronous=True)
    elif variant == "brake":
        robot.move(FrankaBackend._braking_motion(backend), asynchronous=True)
    elif variant == "brake_measured":
        now = robot.state
        target = np.array(now.q) + braking_distance(now.dq, np.zeros(7), backend._a_max, backend._j_max)
        robot.move(
            franky.JointWaypointMotion(
                [franky.JointWaypoint(franky.JointState(target.tolist()))], relative_dynamics_factor=1.0
            ),
            asynchronous=True,
        )
    elif variant == "robot_stop":
        robot.stop()
    elif variant == "velocity_stop":
        robot.move(franky.JointVelocityStopMotion(relative_dynamics_factor=1.0), asynchronous=True)
    rows = [(t0, t0_robot, s.q, s.q_d)]
    while rows[-1][1] < t0_robot + 0.8 and time.monotonic() < t0 + 10.0:  # robot clock
        s = robot.state
        rows.append((time.monotonic(), s.time.to_sec(), s.q, s.q_d))
        time.sleep(0.0005)
    try:
        robot.join_motion(timeout=2.0)
    except Exception:
        pass  # robot.stop() aborts the motion with a ControlException
    wall, t = np.array([r[0] for r in rows]), np.array([r[1] for r in rows])
    q, q_d = np.array([r[2] for r in rows]), np.array([r[3] for r in rows])
    return {
        "variant": variant,
        "speed": speed,
        "lag": lag,
        "rate": (t[-1] - t0_robot) / (wall[-1] - t0),
        "command_ms": (rest_time(t, q_d) - t0_robot) * 1000,
        "arm_ms": (rest_time(t, q) - t0_robot) * 1000,
        "reversal": float(np.max(sign * np.sign(DELTA) * (q_d - q_d[-1]) * (np.abs(DELTA) > 0))),
    }


def lower_bound_s(v0: float, a_max: float, tc: float, dt: float = 1e-4) -> float:
    """Shortest time to rest for an arm following its command like x' = (c - x)/tc, moving at
    v0 with the steady lag tc v0, under any command with |c''| <= a_max: bang-bang, braking
    then re-accelerating, ending with the command at rest and within tc * REST_SPEED of the arm
    (slower from there on)."""
    best = np.inf
    for n1 in range(1, int(0.5 / dt)):
        n2 = int(round((v0 - a_max * n1 * dt) / (-a_max) / dt)) if v0 < a_max * n1 * dt else -1
        if n2 < 0:
            continue
        e, w = tc * v0, v0  # lag (command minus arm), command velocity
        for k in range(n1 + n2):
            e += (w - e / tc) * dt
            w += (-a_max if k < n1 else a_max) * dt
        if abs(e) <= tc * REST_SPEED:
            best = min(best, (n1 + n2) * dt)
    return best


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--variants", nargs="+", choices=VARIANTS, default=list(VARIANTS))
    args = parser.parse_args()
    from franky_sim.mujoco_simulator import MUJOCO_DEFAULT_KP, MUJOCO_DEFAULT_KV

    tc = np.array(MUJOCO_DEFAULT_KV) / np.array(MUJOCO_DEFAULT_KP)
    print(f"franky-sim's PD: kv/kp = {np.round(tc, 3).tolist()} s")
    results = []
    with FrankySimProcess() as sim:
        robot = franky.Robot(sim.hostname, realtime_config=franky.RealtimeConfig.Ignore)
        backend = _Backend(robot)
        for variant in args.variants:
            for i in range(args.runs):
                r = one_run(backend, variant, 1.0 if i % 2 == 0 else -1.0)
                results.append(r)
                reversal = max(r["reversal"], 0.0) * 1000 + 0.0
                print(
                    f"{variant:15s} joint speed {r['speed']:.2f} rad/s, arm {r['lag']:.3f} rad "
                    f"behind its command; after the stop: command at rest "
                    f"{r['command_ms']:4.0f} ms (reversing {reversal:4.1f} mrad), arm at rest "
                    f"{r['arm_ms']:4.0f} ms (robot clock at {r['rate']:.2f} of wall time)",
                    flush=True,
                )
        a_max = np.array(robot.joint_acceleration_limit.get())
    print("\nfrom the stop call to rest, median (max) over the runs:")
    for variant in args.variants:
        arm = np.array([r["arm_ms"] for r in results if r["variant"] == variant])
        cmd = np.array([r["command_ms"] for r in results if r["variant"] == variant])
        print(
            f"  {variant:15s} arm {np.median(arm):4.0f} ({arm.max():4.0f}) ms   "
            f"command {np.median(cmd):4.0f} ({cmd.max():4.0f}) ms"
        )
    v0 = float(np.median([r["speed"] for r in results]))
    print(
        f"\nno position command within FR3's acceleration limits brings franky-sim's arm to "
        f"rest from {v0:.2f} rad/s sooner than:"
    )
    for joint in (0, 6):
        bound = lower_bound_s(v0, float(a_max[joint]), float(tc[joint]))
        print(f"  joint {joint + 1} ({a_max[joint]:.0f} rad/s^2): {bound * 1000:.0f} ms after the stop")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
