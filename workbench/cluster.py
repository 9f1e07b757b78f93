"""Run independent units of work (a training run, a Table II cell) as Ray tasks (issue 19).

`dlo reproduce --ray [ADDRESS]` and `dlo policy eval --ray [ADDRESS]` hand their units here. Ray is
an optional extra (`pip install -e .[cluster]`): it is imported by ``connect`` only, so the default
install never needs it. A task may run on another machine, so a `dlo` command unit runs in a
temporary folder of its node and returns the bytes of every file it wrote; the driver writes them
where the local run writes them (``Cluster.run_commands``). Every task is retried once; one that
fails twice is named; Ctrl-C cancels the tasks still out.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable

INSTALL_HINT = "pip install -e .[cluster]"
RETRIES = 1
"""Ray re-runs a failed task this many times (an exception or a lost worker) before it is named."""
WAIT_S = 0.5
"""How long one ``ray.wait`` blocks: short, so that Ctrl-C reaches the driver's loop at once."""
CANCEL_GRACE_S = 10.0
"""After Ctrl-C, how long the cancelled tasks get to end themselves (a `dlo` unit kills its child and
removes its folder) before their workers are killed (``ray.cancel(force=True)``)."""
LAUNCH_WITH_PARENT = (
    "import os, runpy, signal, sys\n"
    "if sys.platform.startswith('linux'):\n"
    "    import ctypes\n"
    "    ctypes.CDLL(None).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG: die with the worker\n"
    "    if os.getppid() != int(sys.argv[2]):\n"
    "        sys.exit('dlo unit: its Ray worker ended before it started')\n"
    "sys.argv = ['dlo', *sys.argv[3:]]\n"
    "runpy.run_module('workbench.cli', run_name='__main__')\n"
)
"""How a `dlo` unit's child starts: ``python -c LAUNCH workbench.cli WORKER_PID ARGS...``. It asks the
kernel to kill it when the worker that started it dies, so a worker killed on cancel (or lost)
leaves no training running on its node."""
TEXT_SUFFIXES = (".json", ".jsonl", ".md", ".txt", ".csv", ".log")
"""Files whose text may name the task's temporary folder (history.json's out_dir): that folder is
written back as the driver's. Binary files (SB3's .zip, TensorBoard events) keep the node's path."""


class ClusterUnavailable(RuntimeError):
    """--ray was given but Ray is not installed or cannot be reached."""


class TaskFailed(RuntimeError):
    """One or more tasks failed on their retry too; the message names each."""


class CommandFailed(RuntimeError):
    """A `dlo` command unit exited non-zero on its node (the message carries its stderr's tail)."""


@dataclasses.dataclass(frozen=True)
class Resources:
    """What each task asks Ray for: Ray starts a task where these are free, so they set how many
    run at once (the local path's one BLAS thread per run is ``num_cpus=1``)."""

    num_cpus: float = 1.0
    num_gpus: float = 0.0
    """A fraction of a GPU (0.25: four tasks share one); 0 keeps the tasks off GPU nodes' GPUs."""


@dataclasses.dataclass(frozen=True)
class Task:
    """One independent unit: ``fn(*args)``, named in the progress bar and in a failure."""

    name: str
    fn: Callable
    args: tuple = ()


@dataclasses.dataclass(frozen=True)
class CommandOutput:
    """What a `dlo` command unit sends back from its node: stdout and the files it wrote."""

    stdout: str
    files: dict
    """{path relative to the unit's root folder: bytes}."""
    wall_s: float


def connect(address: str | None = None, resources: Resources = Resources()) -> Cluster:
    """Join the Ray cluster at ``address`` ("HOST:6379", "auto"), or Ray's default for None (RAY_ADDRESS,
    else a cluster `ray start` began on this machine, else a local instance of all its cores)."""
    try:
        import ray
    except ImportError as exc:
        raise ClusterUnavailable(f"--ray needs Ray, an optional extra: {INSTALL_HINT} ({exc})") from exc
    if not ray.is_initialized():
        _check_reachable(address)
        # Ray runs its workers at nice 15; a local instance started here runs them as the local path
        # runs its units (nice 0): a trial's bridge is real time (heartbeats, a planning bound), and
        # starved by any other load its cell fails for the load's sake. A cluster of `ray start` reads
        # this from its own environment (README, "Cluster").
        os.environ.setdefault("RAY_worker_niceness", "0")
        try:  # log_to_driver off: a worker's prints would land in the driver's stdout (--json's object)
            ray.init(address=address or None, include_dashboard=False, log_to_driver=False)
        except ConnectionError as exc:
            raise ClusterUnavailable(f"no Ray cluster at {address!r}: {exc}") from exc
    return Cluster(ray.get_runtime_context().gcs_address, resources)


def _check_reachable(address: str | None, timeout_s: float = 5.0) -> None:
    """Fail at once on a HOST:PORT nobody listens at: Ray itself retries such an address for minutes."""
    host, _, port = (address or "").rpartition(":")
    if not host or not port.isdigit() or "://" in address:
        return  # "auto", Ray's default, or a ray:// client address: Ray resolves those
    try:
        socket.create_connection((host, int(port)), timeout=timeout_s).close()
    except OSError as exc:
        raise ClusterUnavailable(
            f"no Ray cluster at {address} ({exc}); start one there with `ray start --head --port={port}`"
        ) from exc


def add_ray_arguments(p, units: str) -> None:
    """--ray [ADDRESS] and --ray-gpus of a command whose ``units`` can run as tasks."""
    p.add_argument(
        "--ray",
        nargs="?",
        const="",
        default=None,
        metavar="ADDRESS",
        help=f"run {units} as Ray tasks on the cluster at ADDRESS (HEAD:6379, auto), or without ADDRESS on "
        f"Ray's default (RAY_ADDRESS, a `ray start` cluster here, else a local one); needs `{INSTALL_HINT}`",
    )
    p.add_argument(
        "--ray-gpus",
        type=float,
        default=0.0,
        metavar="FRACTION",
        help="with --ray: the GPU fraction each task declares (default 0: CPU tasks, one core each)",
    )


def connect_from_args(args, command: str) -> Cluster | None:
    """The cluster of --ray (None without it); a missing Ray exits 2 with the fix, as argparse does."""
    if args.ray is None:
        return None
    try:
        return connect(args.ray or None, Resources(num_gpus=args.ray_gpus))
    except ClusterUnavailable as exc:
        print(f"dlo {command}: error: {exc}", file=sys.stderr)
        raise SystemExit(2) from exc


@dataclasses.dataclass(frozen=True)
class Cluster:
    """A connected Ray cluster: ``address`` is what a child `dlo ... --ray ADDRESS` joins."""

    address: str
    resources: Resources = Resources()

    def run(self, tasks: list[Task], desc: str = "tasks", quiet: bool = False, on_result=None) -> list:
        """Each task's result, in order; ``on_result(k, result)`` sees each as it arrives (write its
        files now: a later failure or Ctrl-C keeps them). A task that fails twice does not stop the
        others; after they finish, TaskFailed names every such task. Ctrl-C cancels the tasks out."""
        import ray
        from tqdm import tqdm

        remote = ray.remote(
            num_cpus=self.resources.num_cpus,
            num_gpus=self.resources.num_gpus,
            max_retries=RETRIES,
            retry_exceptions=True,
        )(_call)
        refs = {remote.remote(t.fn, *t.args): k for k, t in enumerate(tasks)}
        results, failures, pending = [None] * len(tasks), [], list(refs)
        with tqdm(total=len(tasks), desc=desc, unit="task", disable=quiet, file=sys.stderr) as bar:
            try:
                while pending:
                    done, pending = ray.wait(pending, num_returns=1, timeout=WAIT_S)
                    for ref in done:
                        k = refs[ref]
                        try:
                            results[k] = ray.get(ref)
                        except ray.exceptions.RayError as exc:
                            cause = getattr(exc, "cause", None) or exc
                            failures.append(f"task {tasks[k].name!r} failed twice: {type(cause).__name__}: {cause}")
                        else:
                            if on_result is not None:
                                on_result(k, results[k])
                        bar.set_postfix_str(tasks[k].name)
                        bar.update(1)
            except KeyboardInterrupt:
                for ref in pending:
                    ray.cancel(ref)
                # a cancel that reaches a task while its worker is between states can be lost: what
                # has not ended within the grace is ended by killing its worker (its child with it)
                _, still = ray.wait(pending, num_returns=len(pending), timeout=CANCEL_GRACE_S) if pending else ([], [])
                for ref in still:
                    ray.cancel(ref, force=True)
                bar.write(f"{desc}: interrupted, {len(pending)} task(s) cancelled", file=sys.stderr)
                raise
        if failures:
            raise TaskFailed("; ".join(failures))
        return results

    def run_commands(self, units: list[tuple[str, list[str]]], root, desc: str, quiet: bool = False) -> list[dict]:
        """(name, `dlo` args) units as tasks: each one's last stdout line as JSON (the local path's
        ``Stage.run_many`` result); every file a unit wrote under ``root`` is written there. Paths in
        the args under ``root`` are moved to the node's temporary folder, so a unit may write there
        but reads nothing there (a node has none of the driver's files)."""
        root = pathlib.Path(root)

        def write(_k, output: CommandOutput) -> None:
            for rel, data in output.files.items():
                (root / rel).parent.mkdir(parents=True, exist_ok=True)
                (root / rel).write_bytes(data)

        tasks = [Task(name, run_command, (list(args), str(root))) for name, args in units]
        outputs = self.run(tasks, desc, quiet, on_result=write)
        return [json.loads(o.stdout.strip().splitlines()[-1]) for o in outputs]


def _call(fn, *args):
    """The one remote function: a task is ``fn(*args)`` on a worker."""
    return fn(*args)


def run_command(args: list[str], root: str) -> CommandOutput:
    """A `dlo` command on this node, in a fresh folder standing in for ``root`` (the task's body).

    It runs as the local path runs it (a child process, one BLAS thread); the folder's path is
    replaced by ``root`` in stdout and in text files, so the results read as the local run's."""
    with tempfile.TemporaryDirectory(prefix="dlo-task-") as tmp:
        moved = [tmp + a[len(root) :] if a == root or a.startswith(root + os.sep) else a for a in args]
        t0 = time.perf_counter()
        proc = subprocess.Popen(
            [sys.executable, "-c", LAUNCH_WITH_PARENT, "workbench.cli", str(os.getpid()), *moved],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env={**os.environ, "OMP_NUM_THREADS": "1"},
        )
        stdout, stderr = _communicate(proc)
        if proc.returncode != 0:
            raise CommandFailed(f"`dlo {' '.join(args)}` exited {proc.returncode}:\n{stderr[-2000:]}")
        files = {}
        for path in sorted(p for p in pathlib.Path(tmp).rglob("*") if p.is_file()):
            data = path.read_bytes()
            if path.suffix in TEXT_SUFFIXES:
                data = data.replace(tmp.encode(), root.encode())
            files[str(path.relative_to(tmp))] = data
        return CommandOutput(stdout.replace(tmp, root), files, round(time.perf_counter() - t0, 2))


def _communicate(proc: subprocess.Popen) -> tuple[str, str]:
    """The child's stdout and stderr, waited for in short slices: ``ray.cancel`` interrupts a task
    between Python bytecodes only, so one long wait would let a cancelled child run to its end; on
    that interrupt (or any error) the child is killed."""
    try:
        while True:
            try:
                return proc.communicate(timeout=WAIT_S)
            except subprocess.TimeoutExpired:
                continue
    except BaseException:
        proc.kill()
        proc.wait()
        raise
