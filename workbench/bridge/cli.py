"""``dlo bridge``: run the bridge process.

The workbench's CLI wires :func:`add_arguments` and :func:`run` into its ``bridge`` subcommand;
``python -m workbench.bridge`` runs the same thing alone. On start it prints one line,
``dlo bridge: ready ...``, naming both endpoints, and then serves until SIGINT or SIGTERM.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import math
import os
import signal
import sys
import threading
import time

import numpy as np

from .protocol import (
    DEFAULT_HEARTBEAT_TIMEOUT_S,
    DEFAULT_PORT,
    DEFAULT_STATE_PORT,
    DEFAULT_STATE_RATE_HZ,
    TOKEN_ENV,
    ProtocolError,
    is_loopback,
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--backend",
        choices=("sim", "franka"),
        default="sim",
        help="sim: kinematic arm in real time (default); franka: a real arm through franky",
    )
    parser.add_argument("--robot-ip", default=None, help="the arm's FCI address (franka backend)")
    parser.add_argument(
        "--robot-model",
        choices=("panda", "fr3"),
        default=None,
        help="kinematic model (default: panda; fr3 with --franky-sim)",
    )
    parser.add_argument(
        "--franky-sim", action="store_true", help="franka backend against an embedded franky-sim FR3 on loopback"
    )
    parser.add_argument("--bind", default="127.0.0.1", help="address to bind; beyond loopback a token is required")
    parser.add_argument("--port", type=int, default=DEFAULT_PORT, help="command (REQ/REP) port; 0 picks a free one")
    parser.add_argument(
        "--state-port", type=int, default=DEFAULT_STATE_PORT, help="state (PUB) port; 0 picks a free one"
    )
    parser.add_argument("--token", default=None, help=f"shared secret every request must carry (default: ${TOKEN_ENV})")
    parser.add_argument(
        "--heartbeat-timeout",
        type=float,
        default=DEFAULT_HEARTBEAT_TIMEOUT_S,
        help="stop a motion after this long without a request [s]",
    )
    parser.add_argument("--state-rate", type=float, default=DEFAULT_STATE_RATE_HZ, help="state publish rate [Hz]")
    parser.add_argument(
        "--speed-scale", type=float, default=None, help="default fraction of Franka's joint limits plans use (0, 1]"
    )
    parser.add_argument(
        "--workspace",
        type=float,
        nargs=6,
        default=None,
        metavar=("XMIN", "YMIN", "ZMIN", "XMAX", "YMAX", "ZMAX"),
        help="box every TCP target must lie in, robot base frame [m]",
    )
    parser.add_argument("--no-realtime", action="store_true", help="franka backend: do not require a realtime kernel")
    parser.add_argument(
        "--initial-q",
        type=float,
        nargs=7,
        default=None,
        metavar="Q",
        help="sim backend only: start the arm at these 7 joint angles [rad] instead of "
        "the ready pose (checked like set_joints: limits, collisions)",
    )
    parser.add_argument(
        "--parent-pid",
        type=int,
        default=None,
        help="stop the arm and exit when this process is gone (the workbench "
        "passes its own PID, so that a killed workbench leaves no bridge)",
    )


def _refused_settings(args: argparse.Namespace) -> str | None:
    """Why the numbers of the command line cannot run a bridge (None if they can)."""
    if args.speed_scale is not None and not 0.0 < args.speed_scale <= 1.0:
        return f"--speed-scale {args.speed_scale} is outside (0, 1]"
    for flag, port in (("--port", args.port), ("--state-port", args.state_port)):
        if not 0 <= port <= 65535:
            return f"{flag} {port} is not a port: give 0 (a free one) to 65535"
    for flag, value in (("--heartbeat-timeout", args.heartbeat_timeout), ("--state-rate", args.state_rate)):
        if not (value > 0.0 and math.isfinite(value)):
            return f"{flag} {value} must be a positive number"
    if args.workspace is not None:
        low, high = args.workspace[:3], args.workspace[3:]
        if not all(math.isfinite(v) for v in args.workspace) or any(lo >= hi for lo, hi in zip(low, high)):
            return f"--workspace {' '.join(map(str, args.workspace))}: each minimum must lie below its maximum"
    return None


def run(args: argparse.Namespace) -> int:
    # Heavy imports here, so that `dlo --help` stays fast.
    from .kinematics import Kinematics, robot_spec
    from .planner import Planner, PlannerConfig
    from .server import BridgeServer, ServerConfig

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    token = args.token if args.token is not None else os.environ.get(TOKEN_ENV) or None
    if not is_loopback(args.bind) and not token:
        print(f"dlo bridge: binding to {args.bind} needs a token (--token or ${TOKEN_ENV})", file=sys.stderr)
        return 2
    if args.backend == "franka" and not (args.robot_ip or args.franky_sim):
        print("dlo bridge: the franka backend needs --robot-ip (or --franky-sim)", file=sys.stderr)
        return 2
    refusal = _refused_settings(args)
    if refusal:
        print(f"dlo bridge: {refusal}", file=sys.stderr)
        return 2

    model = args.robot_model or ("fr3" if args.franky_sim else "panda")
    kin = Kinematics(robot_spec(model))
    planner_kwargs = {}
    if args.speed_scale is not None:
        planner_kwargs["speed_scale"] = args.speed_scale
    if args.workspace is not None:
        planner_kwargs["workspace_min_m"] = tuple(args.workspace[:3])
        planner_kwargs["workspace_max_m"] = tuple(args.workspace[3:])
    planner = Planner(kin, PlannerConfig(**planner_kwargs))

    with contextlib.ExitStack() as stack:
        if args.backend == "sim":
            from .backends.sim import SimBackend

            backend = SimBackend(kin.limits, robot_model=model)
        else:
            from .backends.franka import FrankaBackend

            robot_ip = args.robot_ip
            realtime = not args.no_realtime
            if args.franky_sim:
                robot_ip = stack.enter_context(_franky_sim())
                realtime = False
            # franky-sim's hand has no rope to hold: its grasps close on nothing, so the check is off
            try:
                backend = FrankaBackend(
                    robot_ip, robot_model=model, realtime=realtime, verify_grasp=not args.franky_sim
                )
            except Exception as exc:  # franky's own types: no realtime kernel, no FCI at that address
                print(
                    f"dlo bridge: cannot connect to the Franka at {robot_ip}: {type(exc).__name__}: {str(exc).rstrip('.')}. "
                    "Check the address and that FCI is enabled in Desk; on a kernel without realtime "
                    "capabilities pass --no-realtime (not for a real cell)",
                    file=sys.stderr,
                )
                return 2
        config = ServerConfig(
            bind=args.bind,
            port=args.port,
            state_port=args.state_port,
            token=token,
            heartbeat_timeout_s=args.heartbeat_timeout,
            state_rate_hz=args.state_rate,
        )
        try:
            server = BridgeServer(backend, kin, planner, config)
        except Exception as exc:  # a taken port, a bad address
            backend.close()
            print(f"dlo bridge: cannot start: {exc}", file=sys.stderr)
            return 2
        if args.initial_q is not None:
            try:
                server.place_arm(np.array(args.initial_q))
            except ProtocolError as exc:
                server.shutdown()
                backend.close()
                print(f"dlo bridge: --initial-q refused ({exc.code.value}): {exc}", file=sys.stderr)
                return 2
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                signal.signal(sig, lambda *_: server.shutdown())
        if args.parent_pid is not None:
            threading.Thread(
                target=_watch_parent, args=(args.parent_pid, server), name="bridge-parent", daemon=True
            ).start()
        print(
            f"dlo bridge: ready on {server.endpoint} (state {server.state_endpoint}), "
            f"backend {backend.name}, robot {model}",
            flush=True,
        )
        server.serve_forever()
    return 0


PARENT_POLL_S = 0.05


def _watch_parent(pid: int, server) -> None:
    """Stop the arm and shut the bridge down once process ``pid`` is gone (or this process was
    handed to another parent, which is what a parent's death does): a parent-death signal
    alone would fire when the parent's spawning *thread* ends, not the parent."""
    while True:
        if os.getppid() != pid or not _alive(pid):
            logging.getLogger(__name__).warning("parent process %d is gone: stopping the arm and exiting", pid)
            server.backend.stop()
            server.shutdown()
            return
        time.sleep(PARENT_POLL_S)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # exists, owned by someone else
    return True


@contextlib.contextmanager
def _franky_sim():
    """franky-sim's FR3 server in a child process (franky_sim_process.py: its 1 kHz Python loop
    then shares no GIL with the bridge); yields the hostname to connect franky to."""
    from .franky_sim_process import FrankySimProcess

    with FrankySimProcess() as sim:
        yield sim.hostname
