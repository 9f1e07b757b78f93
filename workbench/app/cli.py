"""Command-line entry: ``add_arguments`` and ``run`` for ``dlo workbench`` and ``python -m workbench.app``."""

from __future__ import annotations

import argparse
import signal
import threading

DESCRIPTION = "Serve the live rope viewer: a Warp rope held next to a ring, with ring/rope/gripper sliders."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--host", default="127.0.0.1",
                        help="address to bind (default 127.0.0.1: loopback only)")
    parser.add_argument("--port", type=int, default=8080, help="HTTP/websocket port (default 8080)")


def run(args: argparse.Namespace) -> int:
    """Serve until Ctrl-C (or SIGTERM), then stop the simulation thread and the server; returns 0."""
    from workbench.app.viewer import WorkbenchViewer  # heavy (warp, viser): only when running

    if not 0 < args.port < 65536:
        raise SystemExit(f"--port {args.port} is outside [1, 65535]")
    stop = threading.Event()
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, lambda *_: stop.set())
    viewer = WorkbenchViewer(host=args.host, port=args.port, verbose=False)
    viewer.start()
    print(f"workbench viewer on {viewer.url} (Ctrl-C stops)", flush=True)
    try:
        while not stop.wait(0.5):
            pass
    except KeyboardInterrupt:
        pass
    finally:
        viewer.stop()
    print("workbench viewer stopped", flush=True)
    return 0
