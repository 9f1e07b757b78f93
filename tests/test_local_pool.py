"""`--workers N` (workbench.local_pool): tasks as spawned processes of this machine, with Ray's
contract (results in order, each seen as it arrives, one retry, a task failing twice named)."""

from __future__ import annotations

import os
import pathlib

import pytest

from workbench.cluster import Task, TaskFailed
from workbench.local_pool import LocalPool


def square_in_a_worker(x: int) -> tuple[int, int, str]:
    return x * x, os.getpid(), os.environ.get("OMP_NUM_THREADS", "")


def fails_the_first_time(marker: str) -> str:
    path = pathlib.Path(marker)
    if not path.exists():
        path.write_text("tried")
        raise RuntimeError("first try")
    return "second try"


def always_fails(x: int) -> None:
    raise ValueError(f"bad unit {x}")


def test_results_come_back_in_task_order_from_other_processes():
    seen = []
    results = LocalPool(2).run(
        [Task(f"sq {x}", square_in_a_worker, (x,)) for x in range(5)], quiet=True, on_result=lambda k, r: seen.append(k)
    )
    assert [r[0] for r in results] == [0, 1, 4, 9, 16]
    assert sorted(seen) == [0, 1, 2, 3, 4]
    assert os.getpid() not in {r[1] for r in results}  # nothing ran in this process
    assert {r[2] for r in results} == {"1"}  # one BLAS thread per worker


def test_a_task_that_fails_once_is_retried_and_one_that_fails_twice_is_named(tmp_path):
    assert LocalPool(1).run([Task("flaky", fails_the_first_time, (str(tmp_path / "m"),))], quiet=True) == ["second try"]
    with pytest.raises(TaskFailed, match=r"task 'unit 3' failed twice: ValueError: bad unit 3") as info:
        LocalPool(2).run([Task("fine", square_in_a_worker, (2,)), Task("unit 3", always_fails, (3,))], quiet=True)
    assert "fine" not in str(info.value)


def test_no_workers_is_refused():
    with pytest.raises(ValueError, match="at least 1 worker"):
        LocalPool(0)


WORKERS_REFUSAL = "--workers N (N >= 1) runs the twin-search row's tasks"


@pytest.mark.parametrize(
    "args, message",
    [
        (["--workers", "2"], WORKERS_REFUSAL),  # the full table: not the twin-search row's tasks
        (["--method", "twin-search", "--workers", "-1"], "--workers: -1 is below 1"),  # argparse's type
        (["--method", "twin-search", "--workers", "2", "--ray"], WORKERS_REFUSAL),
    ],
)
def test_policy_eval_refuses_workers_where_they_do_not_apply(args, message, capsys):
    from workbench.cli import main

    with pytest.raises(SystemExit) as info:
        raise SystemExit(main(["policy", "eval", "--episodes", "1", *args]))
    assert info.value.code == 2
    assert message in capsys.readouterr().err


def sleep_and_tell(folder: str, k: int) -> None:
    import time

    (pathlib.Path(folder) / f"{k}.pid").write_text(str(os.getpid()))
    time.sleep(120)


DRIVER = """
import signal
import sys
import time
# a suite started in the background inherits SIGINT ignored; a terminal's Ctrl-C raises KeyboardInterrupt
signal.signal(signal.SIGINT, signal.default_int_handler)
from workbench.cluster import Task
from workbench.local_pool import LocalPool
from tests.test_local_pool import sleep_and_tell
try:
    LocalPool(2).run([Task(f"sleep {k}", sleep_and_tell, (sys.argv[1], k)) for k in range(3)], quiet=True)
except KeyboardInterrupt:
    print("interrupted", flush=True)
    time.sleep(60)  # a driver that goes on: its workers must be gone already, not at its exit
"""


def test_ctrl_c_stops_the_running_workers_and_starts_no_more(tmp_path):
    import signal
    import subprocess
    import sys
    import time

    root = pathlib.Path(__file__).resolve().parents[1]
    driver = subprocess.Popen(
        [sys.executable, "-c", DRIVER, str(tmp_path)], cwd=root, stdout=subprocess.PIPE, text=True
    )
    deadline = time.monotonic() + 60
    while len(list(tmp_path.glob("*.pid"))) < 2 and time.monotonic() < deadline:
        time.sleep(0.1)
    workers = [int(p.read_text()) for p in tmp_path.glob("*.pid")]
    assert len(workers) == 2, "the two workers never started their tasks"
    driver.send_signal(signal.SIGINT)  # the driver alone, as a signal from another terminal would be
    assert driver.stdout.readline().strip() == "interrupted"
    for pid in workers:
        with pytest.raises(ProcessLookupError):
            for _ in range(100):  # terminated workers are reaped by the driver; allow them a moment
                os.kill(pid, 0)
                time.sleep(0.05)
    assert len(list(tmp_path.glob("*.pid"))) == 2  # the third task never started
    driver.kill()
    driver.wait()


KILLED_DRIVER = """
import sys
from workbench.cluster import Task
from workbench.local_pool import LocalPool
from tests.test_local_pool import sleep_and_tell
LocalPool(1).run([Task("sleep", sleep_and_tell, (sys.argv[1], 0))], quiet=True)
"""


def test_a_task_dies_with_a_driver_that_is_killed_outright(tmp_path):
    """SIGKILL (or the OOM killer) gives the driver no chance to stop its tasks: the kernel must."""
    import signal
    import subprocess
    import sys
    import time

    root = pathlib.Path(__file__).resolve().parents[1]
    driver = subprocess.Popen([sys.executable, "-c", KILLED_DRIVER, str(tmp_path)], cwd=root)
    pid_file = tmp_path / "0.pid"
    deadline = time.monotonic() + 60
    while not pid_file.exists() and time.monotonic() < deadline:
        time.sleep(0.1)
    worker = int(pid_file.read_text())
    driver.send_signal(signal.SIGKILL)
    driver.wait()

    def alive() -> bool:
        try:
            return pathlib.Path(f"/proc/{worker}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
        except OSError:
            return False

    deadline = time.monotonic() + 10
    while alive() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not alive(), "the task outlived its killed driver"
