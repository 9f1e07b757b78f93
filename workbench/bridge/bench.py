"""``dlo bench bridge``: planning time and command round trip of a loopback bridge.

Runs a sim-backend bridge in this process on free loopback ports and measures, as medians:
the planning of a reference primitive inside the bridge (IK, checks, timing; the issue's bar
is 50 ms), the whole ``plan`` request as the client sees it (with the preview's JSON), and a
``status`` round trip (the bar is 5 ms). ``python -m workbench.bridge.bench --json`` prints the
figures as one JSON object.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time

from .local import LocalBridge

REFERENCE_PRIMITIVE = {
    "grasp": [0.0, 0.0, 0.005],
    "lift_height_m": 0.15,
    "start": [-0.1, 0.0, 0.15, 0.2],
    "end": [0.05, 0.0, 0.12, 0.2],
}
REFERENCE_RING = {"center": [0.2, 0.0, 0.12], "axis_angle_rad": 0.0, "inner_radius_m": 0.015}


def run_bench(n_plans: int = 30, n_status: int = 500) -> dict:
    with LocalBridge() as bridge:
        client = bridge.client()
        client.hello()
        planning, plan_requests = [], []
        for _ in range(n_plans):
            t0 = time.perf_counter()
            preview = client.plan(**REFERENCE_PRIMITIVE, ring=REFERENCE_RING)
            plan_requests.append(time.perf_counter() - t0)
            planning.append(preview.planning_time_s)
        rtt = []
        for _ in range(n_status):
            t0 = time.perf_counter()
            client.status()
            rtt.append(time.perf_counter() - t0)
        client.close()
    ms = 1000.0
    return {
        "plan_median_ms": statistics.median(planning) * ms,
        "plan_max_ms": max(planning) * ms,
        "plan_request_median_ms": statistics.median(plan_requests) * ms,
        "status_rtt_median_ms": statistics.median(rtt) * ms,
        "status_rtt_p99_ms": sorted(rtt)[int(0.99 * (len(rtt) - 1))] * ms,
        "n_plans": n_plans,
        "n_status": n_status,
        "robot_model": "panda",
        "machine": platform.processor() or platform.machine(),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="dlo bench bridge", description=__doc__)
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--plans", type=int, default=30)
    parser.add_argument("--status", type=int, default=500)
    args = parser.parse_args(argv)
    result = run_bench(args.plans, args.status)
    if args.json:
        print(json.dumps(result))
    else:
        for k, v in result.items():
            print(f"{k:>24}: {v:.3f}" if isinstance(v, float) else f"{k:>24}: {v}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
