"""Starting a bridge from Python: in this process (tests, benchmarks) or as a child process
(what the workbench does by default).

``LocalBridge`` runs a sim-backend bridge on free loopback ports on a background thread;
``spawn_bridge`` starts ``python -m workbench.bridge`` and waits for its ready line.
"""

from __future__ import annotations

import collections
import os
import re
import subprocess
import sys
import threading
from dataclasses import dataclass, field

from .backends.base import Backend
from .client import BridgeClient, StateSubscriber
from .kinematics import Kinematics, robot_spec
from .planner import Planner, PlannerConfig
from .server import BridgeServer, ServerConfig

_READY = re.compile(r"ready on (\S+) \(state (\S+)\)")


class LocalBridge:
    """A bridge served on a background thread of this process; use as a context manager."""

    def __init__(
        self,
        backend: Backend | None = None,
        robot_model: str = "panda",
        planner_config: PlannerConfig = PlannerConfig(),
        server_config: ServerConfig = ServerConfig(port=0, state_port=0),
    ):
        from .backends.sim import SimBackend

        self.kin = Kinematics(robot_spec(robot_model))
        self.planner = Planner(self.kin, planner_config)
        self.backend = backend if backend is not None else SimBackend(self.kin.limits, robot_model=robot_model)
        self.server = BridgeServer(self.backend, self.kin, self.planner, server_config)
        self.endpoint = self.server.endpoint.replace("0.0.0.0", "127.0.0.1")
        self.state_endpoint = self.server.state_endpoint.replace("0.0.0.0", "127.0.0.1")
        self._thread = None

    def client(self, **kwargs) -> BridgeClient:
        return BridgeClient(self.endpoint, **kwargs)

    def subscriber(self) -> StateSubscriber:
        return StateSubscriber(self.state_endpoint, token=self.server.config.token)

    def __enter__(self) -> LocalBridge:
        self._thread = self.server.start_background()
        return self

    def __exit__(self, *exc) -> None:
        self.server.shutdown()
        if self._thread is not None:
            self._thread.join(timeout=10.0)


@dataclass
class BridgeProcess:
    process: subprocess.Popen
    endpoint: str
    state_endpoint: str
    output: collections.deque = field(default_factory=lambda: collections.deque(maxlen=200))
    """The process's latest output lines (drained continuously so that it never blocks)."""

    def stop(self, timeout_s: float = 10.0) -> int:
        self.process.terminate()
        try:
            return self.process.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.process.kill()
            return self.process.wait()


def spawn_bridge(args: list[str], python: str = sys.executable) -> BridgeProcess:
    """Start ``python -m workbench.bridge ARGS`` and wait for its ready line. The child watches
    this process (``--parent-pid``): if this process dies, even by SIGKILL, the bridge stops its
    arm and exits.

    Raises RuntimeError with the process's output if it exits before it is ready.
    """
    proc = subprocess.Popen(
        [python, "-m", "workbench.bridge", *args, "--parent-pid", str(os.getpid())],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    lines = []
    for line in proc.stdout:
        lines.append(line)
        m = _READY.search(line)
        if m:
            bridge = BridgeProcess(proc, m.group(1), m.group(2))
            bridge.output.extend(lines)
            threading.Thread(
                target=bridge.output.extend,
                args=(proc.stdout,),
                name="bridge-output",
                daemon=True,
            ).start()
            return bridge
    proc.wait()
    raise RuntimeError(f"the bridge exited with {proc.returncode}:\n{''.join(lines)}")
