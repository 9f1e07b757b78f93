"""Run independent units of work as processes of this machine: ``--workers N`` (issue 19).

A machine with many cores and no Ray cluster (a workstation, the GPU machine's 16 cores) runs the
same tasks that ``workbench.cluster.Cluster`` hands to Ray, through the same interface
(``run(tasks, desc, quiet, on_result)``), so a command takes either. Each worker is a fresh
*spawned* interpreter (never a fork of a process that has started Warp, torch or threads) with one
BLAS / torch thread: N workers use N cores. As on Ray, a task that raises is run once more and one
that fails twice is named after the others finish; Ctrl-C cancels what has not started and stops
the workers.
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import os
import sys
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool

from workbench.cluster import RETRIES, Task, TaskFailed, _call

THREAD_VARIABLES = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


def _one_thread() -> None:
    """Worker initializer: one thread of BLAS and torch, as the local path's units run."""
    for name in THREAD_VARIABLES:
        os.environ[name] = "1"
    try:
        import torch
    except ImportError:  # a task that needs no torch
        return
    torch.set_num_threads(1)


@dataclasses.dataclass(frozen=True)
class LocalPool:
    """``workers`` processes of this machine in place of a Ray cluster."""

    workers: int

    def __post_init__(self):
        if self.workers < 1:
            raise ValueError(f"--workers needs at least 1 worker, got {self.workers}")

    def run(self, tasks: list[Task], desc: str = "tasks", quiet: bool = False, on_result=None) -> list:
        """Each task's result, in order; ``on_result(k, result)`` sees each as it arrives. A task that
        fails twice does not stop the others; after they finish, TaskFailed names every such task."""
        from tqdm import tqdm

        results, failures, tries = [None] * len(tasks), [], [0] * len(tasks)
        context = multiprocessing.get_context("spawn")

        def new_pool() -> ProcessPoolExecutor:
            return ProcessPoolExecutor(min(self.workers, max(len(tasks), 1)), context, initializer=_one_thread)

        pool, pending = new_pool(), {}

        def submit(k: int) -> None:
            nonlocal pool
            tries[k] += 1
            try:
                future = pool.submit(_call, tasks[k].fn, *tasks[k].args)
            except BrokenProcessPool:  # a worker died (killed, out of memory): its pool takes no more
                pool.shutdown(wait=False, cancel_futures=True)
                pool = new_pool()
                future = pool.submit(_call, tasks[k].fn, *tasks[k].args)
            pending[future] = k

        with tqdm(total=len(tasks), desc=desc, unit="task", disable=quiet, file=sys.stderr) as bar:
            try:
                for k in range(len(tasks)):
                    submit(k)
                while pending:
                    done, _ = wait(list(pending), return_when=FIRST_COMPLETED)
                    for future in done:
                        k = pending.pop(future)
                        exc = future.exception()
                        if exc is not None and tries[k] <= RETRIES:
                            submit(k)
                            continue
                        if exc is not None:
                            failures.append(f"task {tasks[k].name!r} failed twice: {type(exc).__name__}: {exc}")
                        else:
                            results[k] = future.result()
                            if on_result is not None:
                                on_result(k, results[k])
                        bar.set_postfix_str(tasks[k].name)
                        bar.update(1)
            except KeyboardInterrupt:
                bar.write(f"{desc}: interrupted, {len(pending)} task(s) cancelled")
                _stop(pool)
                raise
        pool.shutdown(wait=True)
        if failures:
            raise TaskFailed("; ".join(failures))
        return results


def _stop(pool: ProcessPoolExecutor) -> None:
    """Cancel what has not started and end the workers (a running task is killed, not awaited)."""
    processes = list(getattr(pool, "_processes", {}).values())  # the executor keeps no public handle
    pool.shutdown(wait=False, cancel_futures=True)
    for p in processes:
        if p.is_alive():
            p.terminate()
    for p in processes:
        p.join(timeout=5.0)
