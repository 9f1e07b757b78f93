"""franky-sim (a MuJoCo FR3 speaking libfranka's protocol) in a child process.

franky-sim's 1 kHz control loop is Python: run in the bridge's process it shares the GIL with
the server, the watchdog and the franka backend, and a busy moment there delays both the
simulated arm and the bridge's own threads by tens of milliseconds. In a child process of its
own it behaves like the real arm does: a separate machine at the far end of libfranka's
loopback connection.

Usage::

    with FrankySimProcess() as sim:
        robot = franky.Robot(sim.hostname)
        ...
        sim.stop_motion()  # abort the running motion, as a reflex would

The child is ``python -m workbench.bridge.franky_sim_process``; it takes one request a line on
stdin (``stop_motion``, ``close``), answers one line on stdout, and exits when its stdin closes
(the parent closed it or died).

Must not import the server or zmq.
"""

from __future__ import annotations

import os
import queue
import select
import subprocess
import sys
import threading
import time
import traceback

CATCH_UP_S = 0.02
"""How far franky-sim's loop may fall behind its 1 ms schedule before it gives the lost time
up instead of running ticks back to back [s]."""

START_TIMEOUT_S = 120.0
"""How long the child may take to import MuJoCo and franky-sim and bind its sockets [s]."""


def serve() -> int:
    """The child: one FR3 with its gripper on the first free loopback address."""
    # Answers go to the original stdout; whatever else would print there (franky-sim, MuJoCo)
    # goes to stderr instead, so that it cannot garble them.
    out = os.fdopen(os.dup(1), "w")
    os.dup2(2, 1)
    sys.stdout = sys.stderr
    from franky_sim import SimulationServer
    from franky_sim.mujoco_simulator import MujocoSimulator

    with MujocoSimulator(enable_visualization=False) as sim:
        robot = sim.add_robot()
        with SimulationServer(sim) as server:
            server.running = True
            calls: queue.SimpleQueue = queue.SimpleQueue()
            loop = threading.Thread(target=_run, args=(server, calls), name="franky-sim", daemon=True)
            loop.start()
            print(f"ready {robot.hostname}", file=out, flush=True)
            for line in sys.stdin:
                request = line.strip()
                if request == "close":
                    break
                if request == "stop_motion":
                    done = threading.Event()
                    calls.put((server.robot_servers[0].stop_motion, done))
                    answer = "ok" if done.wait(5.0) else "error franky-sim's loop did not run it"
                    print(answer, file=out, flush=True)
                else:
                    print(f"error unknown request {request!r}", file=out, flush=True)
            server.running = False
            loop.join()
    return 0


def _run(server, calls: queue.SimpleQueue) -> None:
    """franky-sim's control loop on an absolute 1 ms schedule. SimulationServer.run_async
    sleeps out the rest of each tick, so every tick's overrun (its Python costs 0.6 to 1 ms a
    tick, and a sleep overshoots) slows simulated time: about 0.75 of wall time on a 2-core
    machine. Here a late tick is made up by the next ones, up to CATCH_UP_S behind. Requests
    from the parent (``calls``) run on this thread between ticks."""
    period = 0.001
    next_t = time.monotonic()
    try:
        while server.running:
            while not calls.empty():  # between ticks, not in the middle of one
                call, done = calls.get()
                call()
                done.set()
            server.run_once(realtime=False)
            next_t += period
            delay = next_t - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            elif delay < -CATCH_UP_S:
                next_t = time.monotonic()
    except BaseException:
        traceback.print_exc()
        os._exit(1)  # a simulator that stopped ticking must not look alive to franky


class FrankySimProcess:
    """A franky-sim FR3 server in a child process; ``hostname`` is the address for franky."""

    def __init__(self, start_timeout_s: float = START_TIMEOUT_S):
        env = dict(os.environ)
        root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
        env["PYTHONPATH"] = os.pathsep.join(filter(None, [root, env.get("PYTHONPATH")]))
        self._process = subprocess.Popen(
            [sys.executable, "-m", "workbench.bridge.franky_sim_process"],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            bufsize=1,
            env=env,
        )
        line = self._read_line(start_timeout_s)
        if not line.startswith("ready "):
            code = self._process.poll()
            self.close()
            raise RuntimeError(f"franky-sim did not start (answer {line!r}, exit code {code})")
        self.hostname: str = line.split()[1]

    @property
    def pid(self) -> int:
        return self._process.pid

    def _read_line(self, timeout_s: float) -> str:
        ready, _, _ = select.select([self._process.stdout], [], [], timeout_s)
        if not ready:
            return ""
        return self._process.stdout.readline().strip()

    def stop_motion(self, timeout_s: float = 5.0) -> None:
        """Abort the running motion from the robot's side (what a reflex looks like to franky)."""
        self._process.stdin.write("stop_motion\n")
        self._process.stdin.flush()
        answer = self._read_line(timeout_s)
        if answer != "ok":
            raise RuntimeError(f"franky-sim: stop_motion answered {answer!r}")

    def close(self, timeout_s: float = 5.0) -> None:
        if self._process.poll() is None:
            try:
                self._process.stdin.write("close\n")
                self._process.stdin.close()
            except (BrokenPipeError, OSError, ValueError):
                pass
            try:
                self._process.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self._process.terminate()
                try:
                    self._process.wait(timeout_s)
                except subprocess.TimeoutExpired:
                    self._process.kill()
                    self._process.wait()
        for stream in (self._process.stdin, self._process.stdout):
            try:
                stream.close()
            except Exception:
                pass

    def __enter__(self) -> FrankySimProcess:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


if __name__ == "__main__":
    raise SystemExit(serve())
