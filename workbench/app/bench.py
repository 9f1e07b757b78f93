"""``dlo bench workbench``: the issue's performance figures, measured in a running viewer.

A ``WorkbenchViewer`` (the same one ``dlo workbench`` serves, with its bridge unless
``--no-bridge``) runs its real-time loop in this process; its controls are driven through their GUI
handles (assigning ``handle.value`` runs the same callbacks a browser's message does). Times are
taken where a frame's scene update is handed to viser (``WorkbenchViewer.on_frame``): the websocket
hop on loopback and the browser's own rendering come on top and are not in these numbers.

* ``slider_to_rope_ms``: stiffness slider set -> first frame whose rope differs by more than
  ``VISIBLE_M`` from the rope at rest before the change (about a pixel at the default camera).
* ``flex_readout_ms``: the same change -> the Flexibility readout shows the new material's estimate.
* ``preflight_s``: the Policy folder's Preflight of 64 scenes (one batched rollout, scene setup
  included); the first run also allocates the batched simulator.
* ``scene_rate_hz`` / ``real_time_factor``: frames handed to viser per second and simulated seconds
  per wall second, idle and while a Preview plays.

Machine load (``os.getloadavg``) is reported with the figures: on a shared 2-core machine they vary.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import pathlib
import statistics
import sys
import tempfile
import threading
import time

import numpy as np

VISIBLE_M = 0.001
STIFFNESS_LOG10 = (-3.0, -4.4)
"""The slider alternates between these (a stiff and a medium nylon rope)."""
TARGETS = {"slider_to_rope_ms": 100.0, "flex_readout_ms": 200.0, "preflight_s": 2.0, "scene_rate_hz": 60.0}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--trials", type=int, default=5, help="slider changes to time (default 5)")
    parser.add_argument("--preflights", type=int, default=3, help="Preflight runs to time (default 3)")
    parser.add_argument("--seconds", type=float, default=5.0, help="window for the scene rate (default 5 s)")
    parser.add_argument(
        "--policy",
        default=None,
        metavar="PATH",
        help="policy file (default: the shipped one; an untrained SAC stand-in if it is missing)",
    )
    parser.add_argument("--no-bridge", action="store_true", help="measure the viewer without the robot bridge")
    parser.add_argument("--json", action="store_true", help="print one JSON object")


class _Frames:
    """Frame times and ropes from ``WorkbenchViewer.on_frame``."""

    def __init__(self):
        self._cond = threading.Condition()
        self.times: list[float] = []
        self.last: np.ndarray | None = None
        self.count = 0
        self._watch = None  # (t0, reference, found list)

    def __call__(self, snapshot, t: float) -> None:
        with self._cond:
            self.count += 1
            self.times.append(t)
            if self._watch is not None:
                t0, reference, found = self._watch
                if t > t0 and not found and np.abs(snapshot.positions_m - reference).max() > VISIBLE_M:
                    found.append(t)
            self.last = snapshot.positions_m
            self._cond.notify_all()

    def wait_still(self, timeout_s: float = 6.0, tol_m: float = 1e-4) -> np.ndarray:
        """The rope once two frames 0.1 s apart differ by less than ``tol_m``."""
        deadline = time.perf_counter() + timeout_s
        previous = self.last
        while time.perf_counter() < deadline:
            time.sleep(0.1)
            current = self.last
            if previous is not None and np.abs(current - previous).max() < tol_m:
                return current
            previous = current
        return self.last

    def watch(self, t0: float, reference: np.ndarray) -> list:
        found: list = []
        with self._cond:
            self._watch = (t0, reference, found)
        return found


def _untrained_policy(directory: pathlib.Path) -> pathlib.Path:
    from stable_baselines3 import SAC

    from models.insertion_policy import InsertionVecEnv

    path = directory / "untrained_policy.zip"
    SAC("MlpPolicy", InsertionVecEnv(4, "rand", "true")).save(path)
    return path


def measure(args) -> dict:
    from models.insertion_policy import DEFAULT_POLICY_PATH
    from workbench.app.robot import BridgeOptions
    from workbench.app.viewer import FRAME_RATE_HZ, WorkbenchViewer

    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="dlo-bench-") as tmp:
        policy_path = pathlib.Path(args.policy) if args.policy else DEFAULT_POLICY_PATH
        policy_note = str(policy_path)
        if args.policy is None and not policy_path.is_file():
            policy_path = _untrained_policy(pathlib.Path(tmp))
            policy_note = f"untrained SAC stand-in ({DEFAULT_POLICY_PATH.name} is missing)"
        import socket

        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        viewer = WorkbenchViewer(
            port=port,
            robot=None if args.no_bridge else BridgeOptions(),
            policy_path=policy_path,
            runs_dir=pathlib.Path(tmp) / "runs",
        )
        frames = _Frames()
        viewer.on_frame(frames)
        viewer.start()
        try:
            if viewer.policy.error:
                raise SystemExit(f"dlo bench workbench: {viewer.policy.error}")
            time.sleep(1.0)
            slider, flex = [], []
            for k in range(args.trials):
                reference = frames.wait_still()
                value = STIFFNESS_LOG10[k % 2]
                t0 = time.perf_counter()
                found = frames.watch(t0, reference)
                viewer.panels.stiffness.value = value
                material = viewer.state.material
                deadline = t0 + 3.0
                while time.perf_counter() < deadline and not (
                    found and viewer.flex_panel.shown is not None and viewer.flex_panel.shown.material == material
                ):
                    time.sleep(0.002)
                if found:
                    slider.append(1e3 * (found[0] - t0))
                shown = viewer.flex_panel.shown
                if shown is not None and shown.material == material:
                    flex.append(1e3 * (viewer.flex_panel.shown_s - t0))
            idle = _rate(frames, viewer, args.seconds, FRAME_RATE_HZ)
            panel = viewer.policy_panel
            panel.suggest()
            preflights = []
            for _ in range(args.preflights):
                t0 = time.perf_counter()
                result = panel.preflight()
                preflights.append(time.perf_counter() - t0)
            panel.preview()
            during_preview = _rate(frames, viewer, min(args.seconds, 3.5), FRAME_RATE_HZ)
        finally:
            viewer.stop()
    load_after = os.getloadavg()

    def summary(values, unit_scale=1.0):
        if not values:
            return None
        return {
            "median": round(statistics.median(values), 1 if unit_scale == 1.0 else 3),
            "max": round(max(values), 1 if unit_scale == 1.0 else 3),
            "n": len(values),
        }

    out = {
        "benchmark": "workbench",
        "measured_at": "server: when a frame's scene update is handed to viser (no websocket, no browser render)",
        "bridge": not args.no_bridge,
        "policy": policy_note,
        "slider_to_rope_ms": summary(slider),
        "flex_readout_ms": summary(flex),
        "preflight_s": {
            "first": round(preflights[0], 3),
            "median": round(statistics.median(preflights), 3),
            "scenes": result.scenes if result else None,
            "success_rate": result.success_rate if result else None,
        }
        if preflights
        else None,
        "scene_rate_hz": idle["rate_hz"],
        "real_time_factor": idle["real_time_factor"],
        "during_preview": during_preview,
        "targets": TARGETS,
        "machine": {
            "cpus": os.cpu_count(),
            "loadavg_before": [round(v, 2) for v in load_before],
            "loadavg_after": [round(v, 2) for v in load_after],
        },
    }
    out["meets_targets"] = {
        "slider_to_rope_ms": bool(slider) and max(slider) < TARGETS["slider_to_rope_ms"],
        "flex_readout_ms": bool(flex) and max(flex) < TARGETS["flex_readout_ms"],
        "preflight_s": bool(preflights) and statistics.median(preflights) < TARGETS["preflight_s"],
        "scene_rate_hz": idle["rate_hz"] > 0.95 * TARGETS["scene_rate_hz"],
    }
    return out


def _rate(frames: _Frames, viewer, seconds: float, rate_hz: float) -> dict:
    """Frames handed to viser per wall second over ``seconds``, and the simulated time they cover."""
    n0, f0, t0 = frames.count, viewer.state.frame, time.perf_counter()
    time.sleep(seconds)
    n1, f1, t1 = frames.count, viewer.state.frame, time.perf_counter()
    intervals = np.diff(frames.times[n0:n1])
    return {
        "rate_hz": round((n1 - n0) / (t1 - t0), 1),
        "real_time_factor": round((f1 - f0) / rate_hz / (t1 - t0), 3),
        "frame_interval_p95_ms": round(1e3 * float(np.percentile(intervals, 95)), 1) if len(intervals) else None,
    }


def run(args) -> int:
    # viser prints its address banner to stdout whatever its verbose flag says: keep stdout for
    # the one JSON object (the banner goes to stderr)
    with contextlib.redirect_stdout(sys.stderr):
        out = measure(args)
    if args.json:
        print(json.dumps(out))
    else:
        print(json.dumps(out, indent=2))
    return 0
