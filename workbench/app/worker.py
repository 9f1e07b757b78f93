"""Work that takes seconds, off the GUI thread, one job at a time: the page's background jobs
(the Sweep, the Policy folder's twin search and Preflight, the Trial).

A viser callback runs on viser's thread pool, one task per press, and two presses (two pages, or
a double click) may run at once; a batched rollout, a twin search or a trial on the arm run there
would hold that task for seconds and could run twice. So a folder hands such work to its ``Job``
and its callback returns at once: the callback (GUI code) only checks and reads the scene, the
physics runs on the job's thread, and one job of a kind runs at a time.

``Job.start(work, failed, ended)`` refuses (False) while the job runs, so a second press starts
nothing (the folder says why, or nothing, as it chooses); otherwise it runs ``work()`` on a daemon
thread named for the job, hands an exception it raises to ``failed(err)`` (what the folder shows:
the page stays usable and nothing propagates into viser) and calls ``ended()`` however it ended
(the folder gives its controls back). ``running`` is True from ``start`` until ``ended`` has
returned, so whoever sees it False sees everything the job wrote; ``wait`` joins the job (the
folders' ``wait``, for tests).

``failure_text(err)``: how every folder names an error ("ValueError: the ring is ...").

Imports the standard library only: a folder writes its own controls.
"""

from __future__ import annotations

import threading
from collections.abc import Callable


def failure_text(err: BaseException) -> str:
    """``err`` as the page shows it: its type and message."""
    return f"{type(err).__name__}: {err}"


class Job:
    """One background job of a folder (``start``, ``running``, ``wait``)."""

    def __init__(self, name: str):
        self.name = name
        """The thread's name (``workbench-sweep``): what a traceback or a profiler shows."""
        self._lock = threading.Lock()
        self._running = False
        self._thread: threading.Thread | None = None

    @property
    def running(self) -> bool:
        return self._running

    def start(
        self, work: Callable[[], None], failed: Callable[[Exception], None], ended: Callable[[], None] | None = None
    ) -> bool:
        """Run ``work`` on the job's thread; False (nothing started) if the job is running."""
        with self._lock:
            if self._running:
                return False
            self._running = True
        self._thread = threading.Thread(target=self._run, args=(work, failed, ended), name=self.name, daemon=True)
        self._thread.start()
        return True

    def _run(self, work, failed, ended) -> None:
        try:
            try:
                work()
            except Exception as err:  # a scene the simulator refuses, a planner error, a bug: the folder says so
                failed(err)
            finally:
                if ended is not None:
                    ended()
        finally:
            self._running = False

    def wait(self, timeout_s: float = 120.0) -> bool:
        """Join the job (if one was started); True once it is not running."""
        thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout_s)
        return not self._running
