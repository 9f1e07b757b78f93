"""The interface every backend implements, and the motion runner they share.

A backend owns the arm (simulated or real). The server hands it a list of steps (timed joint
segments and gripper actions, planner.py) to run in order on the backend's own thread; at most
one such motion runs at a time. ``stop`` brings the arm to rest as fast as its limits allow and
ends the motion; a backend fault (a franky reflex, a lost connection) ends it too and latches
``fault`` until ``recover``.

Must not import the server or zmq.
"""

from __future__ import annotations

import threading
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..planner import GripperAction, Step
from ..timing import TimedSegment


class BackendFault(Exception):
    """The arm or gripper reported an error; the motion is aborted and recover is needed."""


class MotionStopped(Exception):
    """Raised inside a step when a stop was requested."""


@dataclass
class MotionStatus:
    """What the current or last motion is doing; read by the server for the state message."""

    id: int = 0
    plan_id: str | None = None
    state: str = "none"
    """``none``, ``running``, ``succeeded``, ``stopped`` or ``failed``."""
    step_index: int = 0
    n_steps: int = 0
    step_name: str = ""
    progress: float = 0.0
    """Fraction of the motion's segment time elapsed, in [0, 1]."""
    error: str | None = None

    def to_dict(self) -> dict:
        return {
            "id": self.id,
            "plan_id": self.plan_id,
            "state": self.state,
            "step_index": self.step_index,
            "n_steps": self.n_steps,
            "step": self.step_name,
            "progress": round(self.progress, 4),
            "error": self.error,
        }


@dataclass(frozen=True)
class ArmState:
    q: np.ndarray
    """Joint positions, shape (7,) [rad]."""
    dq: np.ndarray
    """Joint velocities, shape (7,) [rad/s]."""
    gripper_width_m: float
    fault: str | None = None
    t_s: float | None = None
    """When ``q`` was the arm's [s since the epoch, ``time.time()``]; None: now (not known).
    A motion's samples carry the time of their place on the arm's own timeline (a real arm's: when
    its state was read), so a consumer that replays the motion (``dlo trial``'s rope) follows the
    arm, not the publisher's reading of it; an arm at rest is stamped with the time it is read."""


class Backend(ABC):
    """Common motion bookkeeping; subclasses implement the arm-specific parts."""

    name = "abstract"

    def __init__(self, robot_model: str):
        self.robot_model = robot_model
        self._lock = threading.Lock()
        self._stop_requested = threading.Event()
        self._thread: threading.Thread | None = None
        self._status = MotionStatus()
        self._motion_ids = 0
        self._fault: str | None = None

    # --- to implement -------------------------------------------------------------------

    @abstractmethod
    def arm_state(self) -> ArmState:
        """The latest joint state and gripper width (cheap; called at the publish rate)."""

    @abstractmethod
    def _run_segment(self, segment: TimedSegment, report: Callable[[float], None]) -> None:
        """Run one segment, calling ``report(fraction)`` as it goes; return at its end, or
        raise MotionStopped or BackendFault."""

    @abstractmethod
    def _run_gripper(self, action: GripperAction) -> None:
        """Run one gripper action to completion; raise MotionStopped or BackendFault."""

    @abstractmethod
    def _halt(self) -> None:
        """Begin bringing the arm and gripper to rest at once (called from any thread)."""

    def _recover(self) -> None:  # noqa: B027 - optional: most backends have no error state to clear
        """Clear the arm's own error state, if it has one."""

    def close(self) -> None:
        self.stop()
        if self._thread is not None:
            self._thread.join(timeout=5.0)

    # --- shared -------------------------------------------------------------------------

    @property
    def fault(self) -> str | None:
        return self._fault

    @property
    def busy(self) -> bool:
        thread = self._thread
        return thread is not None and thread.is_alive()

    def status(self) -> MotionStatus:
        with self._lock:
            return MotionStatus(**vars(self._status))

    def execute(self, steps: list[Step], plan_id: str | None = None) -> int:
        """Start running ``steps`` on the backend's thread; returns the motion id."""
        with self._lock:
            if self.busy:
                raise RuntimeError("a motion is already running")
            if self._fault is not None:
                raise BackendFault(self._fault)
            self._motion_ids += 1
            self._stop_requested.clear()
            self._status = MotionStatus(
                id=self._motion_ids,
                plan_id=plan_id,
                state="running",
                n_steps=len(steps),
            )
            status = self._status
            self._thread = threading.Thread(target=self._run, args=(steps, status), name="bridge-motion", daemon=True)
            self._thread.start()
            return status.id

    def stop(self) -> None:
        """Stop the running motion, if any, as fast as the arm allows."""
        self._stop_requested.set()
        if self.busy:
            self._halt()

    def wait(self, timeout: float | None = None) -> MotionStatus:
        """Block until the current motion ends (for tests and scripts)."""
        thread = self._thread
        if thread is not None:
            thread.join(timeout)
        return self.status()

    def recover(self) -> None:
        if self.busy:
            raise RuntimeError("cannot recover while a motion runs; stop it first")
        self._recover()
        self._fault = None

    def inject_fault(self, message: str) -> None:
        """Latch a fault as a backend would on a reflex (used by tests and the sim backend)."""
        self._fault = message
        self.stop()

    def _run(self, steps: list[Step], status: MotionStatus) -> None:
        total = sum(s.duration_s for s in steps if isinstance(s, TimedSegment)) or 1.0
        done = 0.0
        try:
            for i, step in enumerate(steps):
                if self._stop_requested.is_set():
                    raise MotionStopped()
                with self._lock:
                    status.step_index = i
                    status.step_name = step.name if isinstance(step, TimedSegment) else (f"gripper {step.action}")
                if isinstance(step, TimedSegment):

                    def report(fraction: float, _base=done, _d=step.duration_s) -> None:
                        status.progress = min(1.0, (_base + fraction * _d) / total)

                    self._run_segment(step, report)
                    done += step.duration_s
                else:
                    self._run_gripper(step)
            final, error = "succeeded", None
        except MotionStopped:
            final, error = "stopped", None
        except BackendFault as exc:
            self._fault = str(exc)
            final, error = "failed", str(exc)
        except Exception as exc:  # a bug or an unexpected library error: still report it
            self._fault = f"{type(exc).__name__}: {exc}"
            final, error = "failed", self._fault
        if self._fault is not None and error is None:
            final, error = "failed", self._fault
        with self._lock:
            status.state = final
            status.error = error
            if final == "succeeded":
                status.progress = 1.0
