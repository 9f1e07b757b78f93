"""A background thread that calls a frame function at a fixed rate against the wall clock.

Frames are scheduled on absolute deadlines so the simulation keeps real time on average; if the
machine stalls (a slow frame, a suspended process) the schedule skips ahead instead of running a
burst of catch-up frames.
"""

from __future__ import annotations

import threading
import time
import traceback
from collections.abc import Callable

MAX_LAG_FRAMES = 5
"""Behind by more than this many frames, drop them rather than replay them all at once."""


class RealTimeLoop:
    """Call ``frame()`` ``rate_hz`` times per second on a daemon thread until ``stop()``."""

    def __init__(self, frame: Callable[[], None], rate_hz: float = 60.0, name: str = "workbench-sim"):
        self._frame = frame
        self.period_s = 1.0 / rate_hz
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self.frames = 0
        self.skipped_frames = 0
        self.measured_rate_hz = 0.0
        """Frames per second over the last second."""
        self.error: BaseException | None = None

    def start(self) -> None:
        self._thread.start()

    def stop(self, timeout_s: float = 2.0) -> None:
        self._stop.set()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(timeout_s)

    @property
    def running(self) -> bool:
        return self._thread.is_alive()

    def _run(self) -> None:
        next_deadline = time.perf_counter()
        window_start, window_frames = next_deadline, 0
        while not self._stop.is_set():
            try:
                self._frame()
            except Exception as err:  # keep the viewer alive; the frame function reports its own faults
                self.error = err
                traceback.print_exc()
            self.frames += 1
            window_frames += 1
            now = time.perf_counter()
            if now - window_start >= 1.0:
                self.measured_rate_hz = window_frames / (now - window_start)
                window_start, window_frames = now, 0
            next_deadline += self.period_s
            lag = now - next_deadline
            if lag > MAX_LAG_FRAMES * self.period_s:
                skipped = int(lag / self.period_s)
                self.skipped_frames += skipped
                next_deadline += skipped * self.period_s
            self._stop.wait(max(0.0, next_deadline - time.perf_counter()))
