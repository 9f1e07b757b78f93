"""``dlo bench bridge``: planning time and command round trip of a loopback bridge.

Runs a sim-backend bridge in this process on free loopback ports and measures, as medians:
the planning of a reference primitive inside the bridge (IK, checks, timing; the issue's bar
is 50 ms), the whole ``plan`` request as the client sees it (with the preview's JSON), a
``status`` round trip (the bar is 5 ms), and the e-stop's latency while the heaviest plan the
bounds allow is being computed (``stop_latency_ms``: from sending ``stop`` to the arm at rest,
and ``stop_reply_ms`` to its reply; issue 13's bar is 200 ms). ``python -m
workbench.bridge.bench --json`` prints the figures as one JSON object.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import statistics
import threading
import time

import numpy as np

from .kinematics import READY_Q
from .local import LocalBridge
from .protocol import MAX_PREVIEW_SAMPLES, GripperPose, PrimitiveMessage, RingMessage

REFERENCE_PRIMITIVE = PrimitiveMessage(
    grasp_m=(0.0, 0.0, 0.005),
    lift_height_m=0.15,
    start=GripperPose((-0.1, 0.0, 0.15), 0.2),
    end=GripperPose((0.05, 0.0, 0.12), 0.2),
)
REFERENCE_RING = RingMessage(
    centre_m=(0.2, 0.0, 0.12), angle_rad=math.pi / 2, inner_radius_m=0.015, outer_radius_m=0.04, depth_m=0.04
)
"""Inserting along +x (theta = pi/2), the paper's ring."""

HEAVIEST_PRIMITIVE = PrimitiveMessage(
    grasp_m=(0.3, 0.0, 0.005),
    lift_height_m=0.5,
    start=GripperPose((-0.45, 0.0, 0.5), 0.0),
    end=GripperPose((0.3, 0.0, 0.1), 0.0),
)
"""The most expensive request the bounds allow, near enough: a primitive across the whole
workspace with the highest lift, planned from the ready pose at ``HEAVIEST_SPEED_SCALE`` (just
under the 60 s duration bound: the most samples to time and check) with its preview at just
under the sample bound (``heaviest_sample_dt``). About 1 s of computing on this machine."""
HEAVIEST_SPEED_SCALE = 0.0985
"""The heaviest primitive then lasts 59.85 s (its start and end TCP poses 5.5 mm above the rope's:
the hand holds the rope, 5 mm up, that far below its TCP)."""
STOP_MOTION_Q = (READY_Q + np.array([0.8, 0.3, 0.0, 0.3, 0.0, -0.3, 0.5])).tolist()
"""A joint motion from the ready pose that is running at speed when the stop is sent."""


def heaviest_sample_dt(duration_s: float) -> float:
    return duration_s / (0.99 * MAX_PREVIEW_SAMPLES)


def stop_latencies(bridge: LocalBridge, n: int = 10) -> list[dict]:
    """``n`` trials: a motion runs, another client's heaviest plan is being computed, a third
    client sends ``stop``. Per trial: ms from sending it to its reply and to the arm at rest
    (every joint velocity zero), and whether the plan was still computing at the reply."""
    control, planner_client, watcher = (bridge.client(timeout_s=10.0) for _ in range(3))
    duration = planner_client.plan(HEAVIEST_PRIMITIVE, speed_scale=HEAVIEST_SPEED_SCALE).duration_s
    sample_dt = heaviest_sample_dt(duration)
    trials = []
    for _ in range(n):
        control.recover()
        if np.max(np.abs(control.status().q - READY_Q)) > 1e-3:
            control.wait_motion(control.home(speed_scale=1.0))
        motion = control.plan_joints(STOP_MOTION_Q)
        with watcher.keepalive():
            control.execute(motion.plan_id)
            time.sleep(0.3)  # at speed
            heavy = threading.Thread(target=_plan_quietly, args=(planner_client, sample_dt), daemon=True)
            heavy.start()
            deadline = time.monotonic() + 2.0  # the plan is admitted (a fixed wait raced a fast planner)
            while bridge.server._in_flight == 0 and heavy.is_alive() and time.monotonic() < deadline:
                time.sleep(0.001)
            time.sleep(0.01)  # and computing
            planning_at_send = bridge.server._in_flight > 0
            t0 = time.perf_counter()
            control.stop()
            t_reply = time.perf_counter()
            planning_at_reply = bridge.server._in_flight > 0
            while np.any(bridge.backend.arm_state().dq != 0.0):
                time.sleep(0.0005)
            t_rest = time.perf_counter()
            heavy.join()
        trials.append(
            {
                "stop_reply_ms": (t_reply - t0) * 1000.0,
                "stop_latency_ms": (t_rest - t0) * 1000.0,
                "overlapped_planning": planning_at_send and planning_at_reply,
            }
        )
    for c in (control, planner_client, watcher):
        c.close()
    return trials


def _plan_quietly(client, sample_dt: float) -> None:
    try:
        client.plan(HEAVIEST_PRIMITIVE, speed_scale=HEAVIEST_SPEED_SCALE, sample_dt=sample_dt)
    except Exception:
        pass  # from a moving arm it may be refused; what it costs the bridge is the point


BARS_MS = {"plan_median_ms": 50.0, "status_rtt_median_ms": 5.0, "stop_latency_max_ms": 200.0}
"""The issues' bars, reported beside the figures (``bars``); timings are this command's to
measure, not a unit test's: a shared CI machine runs the same code 1.5-2x slower."""


def bars(result: dict) -> dict:
    """Each bar, its figure and whether the figure meets it."""
    figures = {"plan_median_ms": result["plan_median_ms"], "status_rtt_median_ms": result["status_rtt_median_ms"]}
    if "stop_latency_ms" in result:
        figures["stop_latency_max_ms"] = result["stop_latency_ms"]["max"]
    return {
        name: {"bar_ms": BARS_MS[name], "figure_ms": value, "met": bool(value < BARS_MS[name])}
        for name, value in figures.items()
    }


def run_bench(n_plans: int = 30, n_status: int = 500, n_stops: int = 10) -> dict:
    with LocalBridge() as bridge:
        client = bridge.client()
        client.hello()
        planning, plan_requests = [], []
        for _ in range(n_plans):
            t0 = time.perf_counter()
            preview = client.plan(REFERENCE_PRIMITIVE, ring=REFERENCE_RING)
            plan_requests.append(time.perf_counter() - t0)
            planning.append(preview.planning_time_s)
        rtt = []
        for _ in range(n_status):
            t0 = time.perf_counter()
            client.status()
            rtt.append(time.perf_counter() - t0)
        client.close()
        stops = stop_latencies(bridge, n_stops) if n_stops else []
    ms = 1000.0
    stop_figures = {}
    if stops:
        latency = [t["stop_latency_ms"] for t in stops]
        reply = [t["stop_reply_ms"] for t in stops]
        stop_figures = {
            "stop_latency_ms": {"median": statistics.median(latency), "max": max(latency)},
            "stop_reply_ms": {"median": statistics.median(reply), "max": max(reply)},
            "stop_trials": len(stops),
            "stop_trials_during_planning": sum(t["overlapped_planning"] for t in stops),
        }
    result = {
        "plan_median_ms": statistics.median(planning) * ms,
        "plan_max_ms": max(planning) * ms,
        "plan_request_median_ms": statistics.median(plan_requests) * ms,
        "status_rtt_median_ms": statistics.median(rtt) * ms,
        "status_rtt_p99_ms": sorted(rtt)[int(0.99 * (len(rtt) - 1))] * ms,
        **stop_figures,
        "n_plans": n_plans,
        "n_status": n_status,
        "robot_model": "panda",
        "machine": platform.processor() or platform.machine(),
    }
    result["bars"] = bars(result)
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="dlo bench bridge", description=__doc__)
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--plans", type=int, default=30)
    parser.add_argument("--status", type=int, default=500)
    parser.add_argument(
        "--stops", type=int, default=10, help="e-stop trials during the heaviest allowed plan (0: none)"
    )
    args = parser.parse_args(argv)
    result = run_bench(args.plans, args.status, args.stops)
    if args.json:
        print(json.dumps(result))
    else:
        for k, v in result.items():
            if k != "bars":
                print(f"{k:>24}: {v:.3f}" if isinstance(v, float) else f"{k:>24}: {v}")
        for name, bar in result["bars"].items():
            print(
                f"{'bar ' + name:>24}: {bar['figure_ms']:.1f} < {bar['bar_ms']:.0f} ms "
                f"{'met' if bar['met'] else 'NOT MET'}"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
