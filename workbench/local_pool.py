"""Run independent units of work as processes of this machine: ``--workers N`` (issue 19).

A machine with many cores and no Ray cluster (a workstation, the GPU machine's 16 cores) runs the
same tasks that ``workbench.cluster.Cluster`` hands to Ray, through the same interface
(``run(tasks, desc, quiet, on_result)``), so a command takes either. Each task runs in a fresh
*spawned* interpreter of its own (never a fork of a process that has started Warp, torch or
threads) with one BLAS / torch thread, at most N at a time: N workers use N cores. A task's
process starts in a few seconds, against minutes for a unit of work here. Its result comes back
through a pipe of its own, so stopping one process can corrupt no queue that others share. As on
Ray, a task that raises (or whose process dies) is run once more and one that fails twice is named
after the others finish; Ctrl-C stops the running processes and starts no more.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import multiprocessing
import multiprocessing.connection
import os
import sys

from workbench.cluster import RETRIES, WAIT_S, Task, TaskFailed

THREAD_VARIABLES = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


@contextlib.contextmanager
def _one_thread_environment():
    """The thread variables at 1 while a task's process is spawned: it starts with them, before its
    task's modules (numpy's BLAS reads them once, at its import) are unpickled there."""
    saved = {name: os.environ.get(name) for name in THREAD_VARIABLES}
    os.environ.update({name: "1" for name in THREAD_VARIABLES})
    try:
        yield
    finally:
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value


def _one_torch_thread() -> None:
    """One torch thread, as the local path's units run (torch reads no variable after its import)."""
    try:
        import torch
    except ImportError:  # a task that needs no torch
        return
    torch.set_num_threads(1)


def _die_with(parent_pid: int) -> None:
    """Ask the kernel to kill this process when its driver dies (PR_SET_PDEATHSIG, Linux): a driver
    killed outright (SIGKILL, OOM) must not leave its tasks burning the machine's cores."""
    if sys.platform.startswith("linux"):
        import ctypes
        import signal

        ctypes.CDLL(None).prctl(1, signal.SIGKILL)
        if os.getppid() != parent_pid:  # the driver died before the request took hold
            os._exit(1)


def _worker(conn, fn, args, parent_pid: int | None = None) -> None:
    """A task's process: ``fn(*args)``, its result or its error sent back once."""
    try:
        if parent_pid is not None:
            _die_with(parent_pid)
        _one_torch_thread()
        reply = ("ok", fn(*args))
    except BaseException as exc:  # noqa: BLE001 - whatever ends the task is the driver's to name
        reply = ("error", f"{type(exc).__name__}: {exc}")
    conn.send(reply)
    conn.close()


@dataclasses.dataclass(frozen=True)
class LocalPool:
    """``workers`` processes of this machine at a time, in place of a Ray cluster."""

    workers: int

    def __post_init__(self):
        if self.workers < 1:
            raise ValueError(f"--workers needs at least 1 worker, got {self.workers}")

    def run(self, tasks: list[Task], desc: str = "tasks", quiet: bool = False, on_result=None) -> list:
        """Each task's result, in order; ``on_result(k, result)`` sees each as it arrives. A task that
        fails twice does not stop the others; after they finish, TaskFailed names every such task."""
        from tqdm import tqdm

        context = multiprocessing.get_context("spawn")
        waiting = collections.deque(range(len(tasks)))
        results, failures, tries = [None] * len(tasks), [], [0] * len(tasks)
        running: dict = {}  # the reading end of a task's pipe -> (task index, its process)

        def start(k: int) -> None:
            tries[k] += 1
            receive, send = context.Pipe(duplex=False)
            process = context.Process(target=_worker, args=(send, tasks[k].fn, tasks[k].args, os.getpid()), daemon=True)
            with _one_thread_environment():
                process.start()
            send.close()  # the child holds the only writing end: its death reads as the pipe's end
            running[receive] = (k, process)

        with tqdm(total=len(tasks), desc=desc, unit="task", disable=quiet, file=sys.stderr) as bar:
            try:
                while waiting or running:
                    while waiting and len(running) < self.workers:
                        start(waiting.popleft())
                    for conn in multiprocessing.connection.wait(list(running), timeout=WAIT_S):
                        k, process = running.pop(conn)
                        try:
                            status, payload = conn.recv()
                        except EOFError:
                            status, payload = "error", "its process died without a result"
                        conn.close()
                        process.join()
                        if status == "error" and process.exitcode not in (0, None):
                            payload += f" (exit code {process.exitcode})"
                        if status == "error" and tries[k] <= RETRIES:
                            waiting.append(k)
                            continue
                        if status == "error":
                            failures.append(f"task {tasks[k].name!r} failed twice: {payload}")
                        else:
                            results[k] = payload
                            if on_result is not None:
                                on_result(k, payload)
                        bar.set_postfix_str(tasks[k].name)
                        bar.update(1)
            except KeyboardInterrupt:
                bar.write(
                    f"{desc}: interrupted, {len(running)} running task(s) stopped, {len(waiting)} not started",
                    file=sys.stderr,
                )
                _stop([process for _, process in running.values()])
                raise
        if failures:
            raise TaskFailed("; ".join(failures))
        return results


def _stop(processes) -> None:
    """End the running tasks' processes (a running task is killed, not awaited)."""
    for p in processes:
        if p.is_alive():
            p.terminate()
    for p in processes:
        p.join(timeout=5.0)
        if p.is_alive():
            p.kill()
            p.join()
