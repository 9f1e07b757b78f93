"""Command-line entry: ``add_arguments`` and ``run`` for ``dlo workbench`` and ``python -m workbench.app``."""

from __future__ import annotations

import argparse
import signal
import threading

DESCRIPTION = (
    "Serve the live rope viewer: a Warp rope held next to a ring, with ring/rope/gripper sliders, "
    "and the Franka arm through its bridge (a separate process, simulated by default)."
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1: loopback only)")
    parser.add_argument("--port", type=int, default=8080, help="HTTP/websocket port (default 8080)")
    parser.add_argument(
        "--robot",
        choices=("sim", "franka"),
        default="sim",
        help="the bridge's backend: sim (simulated Panda, default) or franka (a real arm)",
    )
    parser.add_argument("--robot-ip", default=None, help="the arm's FCI address (with --robot franka)")
    parser.add_argument(
        "--no-bridge", action="store_true", help="do not start the robot bridge (the Robot panel can start it later)"
    )
    parser.add_argument(
        "--policy",
        default=None,
        metavar="PATH",
        help="policy for the Policy panel: an exported actor (.pt) or an SB3 SAC .zip "
        "(default: the shipped models.insertion_policy.DEFAULT_POLICY_PATH)",
    )
    parser.add_argument(
        "--layout",
        choices=("arm", "paper"),
        default="arm",
        help="task layout: arm (a Franka's primitives, default) or paper (SoftGym's picker as the "
        "paper uses it; its policies, and no Plan/Run on the arm: the picker is not an arm)",
    )
    parser.add_argument(
        "--flex-model",
        default=None,
        metavar="PATH",
        help="GNN checkpoint for the Flexibility panel (default: static/models/flex_gnn.pt)",
    )


def run(args: argparse.Namespace) -> int:
    """Serve until Ctrl-C (or SIGTERM), then stop the simulation thread, the bridge process and the
    server; returns 0."""
    from workbench.app.robot import BridgeOptions
    from workbench.app.viewer import WorkbenchViewer  # heavy (warp, viser): only when running

    if not 0 < args.port < 65536:
        raise SystemExit(f"--port {args.port} is outside [1, 65535]")
    if args.robot == "franka" and not args.robot_ip:
        raise SystemExit("--robot franka needs --robot-ip (the arm's FCI address)")
    stop = threading.Event()
    if threading.current_thread() is threading.main_thread():
        # Ctrl-C and SIGTERM both just set the event: a KeyboardInterrupt raised inside a native
        # call or a library's handler can be lost, and then the page never stops
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
    robot = BridgeOptions(robot=args.robot, robot_ip=args.robot_ip)
    print(f"workbench viewer starting on http://{args.host}:{args.port}", flush=True)
    viewer = None
    try:
        viewer = WorkbenchViewer(
            host=args.host,
            port=args.port,
            verbose=False,
            robot=robot,
            start_bridge=not args.no_bridge,
            policy_path=args.policy,
            flex_model_path=args.flex_model,
            layout=args.layout,
        )
        viewer.start()
        link = viewer.robot
        if link.process is not None:
            print(
                f"robot bridge ({args.robot}) on {link.process.endpoint} (state {link.process.state_endpoint})",
                flush=True,
            )
        elif not args.no_bridge:
            print(f"robot bridge did not start: {link.start_error}", flush=True)
        for name, error in (("flexibility", viewer.flexibility.error), ("policy", viewer.policy.error)):
            if error:
                print(f"{name} panel disabled: {error}", flush=True)
        print(f"workbench viewer on {viewer.url} (Ctrl-C stops)", flush=True)
        while not stop.wait(0.5):
            pass
    except KeyboardInterrupt:
        pass
    finally:
        if viewer is not None:
            viewer.stop()  # the loop, the bridge process (waiting for one still starting), the server
    print("workbench viewer stopped", flush=True)
    return 0
