"""`--ray` on a local Ray instance (issue 19): the same files and results as the local path for the
same seeds, a task that fails once is retried, one that fails twice is named, Ctrl-C cancels."""

from __future__ import annotations

import argparse
import json
import pathlib
import subprocess
import sys
import time

import pytest
import ray

from workbench.cluster import (
    INSTALL_HINT,
    ClusterUnavailable,
    Resources,
    Task,
    TaskFailed,
    connect,
    run_command,
)

TINY_SAC = {"episodes": 16, "num_envs": 8, "eval_every_episodes": 16, "eval_episodes": 8}
"""One validation and one checkpoint per run: seconds of training, every file a real run writes."""


@pytest.fixture(scope="module")
def cluster():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        yield connect(resources=Resources(num_cpus=1))  # joins the instance above
    finally:
        ray.shutdown()


def _train_into(out: pathlib.Path, cluster) -> None:
    """`dlo reproduce`'s SAC stage (four settings, seed 0) on the tiny budget into ``out``."""
    from models.policy_train import TrainConfig
    from workbench.cli.reproduce import Stage, _training_stage

    out.mkdir()
    args = argparse.Namespace(layout="arm", resume=False, parallel=2)
    _training_stage(Stage(out, True, cluster), {"seeds": [0]}, TrainConfig(**TINY_SAC), TINY_SAC, out, args)


def _files(out: pathlib.Path) -> set[str]:
    """Every file's relative path but TensorBoard's, whose names carry the time, host and pid."""
    return {str(p.relative_to(out)) for p in out.rglob("*") if p.is_file() and "tb" not in p.parts}


@pytest.mark.slow
def test_reproduce_training_on_ray_writes_the_local_runs_files_and_results(tmp_path, cluster):
    import torch

    local, remote = tmp_path / "local", tmp_path / "ray"
    _train_into(local, None)
    _train_into(remote, cluster)
    assert _files(local) == _files(remote)
    exported = sorted(p.relative_to(local) for p in (local / "policies").glob("*.pt"))
    assert len(exported) == 4
    for rel in exported:  # the shipped actor's weights, bit for bit
        a, b = torch.load(local / rel), torch.load(remote / rel)
        assert a["meta"] == b["meta"]
        assert all(torch.equal(a["actor"][k], b["actor"][k]) for k in a["actor"])
    for path in sorted((local / "policy").glob("*/history.json")):
        a, b = json.loads(path.read_text()), json.loads((remote / path.relative_to(local)).read_text())
        assert a["history"] == b["history"]
        # the node's temporary folder is written back as the driver's
        assert b["config"]["out_dir"] == str(remote / "policy")
        assert {**a["config"], "out_dir": None} == {**b["config"], "out_dir": None}
    assert (local / "commands.log").read_text().replace(str(local), "OUT") == (
        (remote / "commands.log").read_text().replace(str(remote), "OUT")
    )


@pytest.mark.slow
def test_policy_eval_on_ray_gives_the_local_table(tmp_path, cluster):
    """`dlo policy eval --ray ADDRESS` (a second driver joining the cluster, as `dlo reproduce --ray`'s
    Table II stage does) against the same command run here."""
    common = ["policy", "eval", "--theta", "fix", "--episodes", "8", "--seeds", "0", "--json"]
    outputs = {}
    for name, extra in (("local", []), ("ray", ["--ray", cluster.address])):
        done = subprocess.run(
            [sys.executable, "-m", "workbench.cli", *common, "--table", str(tmp_path / f"{name}.md"), *extra],
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert done.returncode == 0, done.stderr[-3000:]
        outputs[name] = json.loads(done.stdout)
    assert len(outputs["local"]["rows"]) == 5
    assert outputs["local"]["rows"] == outputs["ray"]["rows"]
    assert (tmp_path / "local.md").read_text() == (tmp_path / "ray.md").read_text()


def test_a_task_that_fails_once_is_retried(tmp_path, cluster):
    def flaky(marker: str) -> str:
        path = pathlib.Path(marker)
        if not path.exists():
            path.write_text("first attempt")
            raise RuntimeError("the first attempt fails")
        return "second attempt"

    tasks = [Task("flaky", flaky, (str(tmp_path / "marker"),)), Task("steady", lambda x: 2 * x, (21,))]
    assert cluster.run(tasks, quiet=True) == ["second attempt", 42]


def test_a_task_that_fails_twice_is_named_and_the_others_still_arrive(tmp_path, cluster):
    def broken(attempts: str) -> None:
        with open(attempts, "a") as fh:
            fh.write("attempt\n")
        raise RuntimeError("this unit always fails")

    arrived = []
    tasks = [
        Task("train theta-rand flex-given seed 2", broken, (str(tmp_path / "attempts"),)),
        Task("steady", lambda x: 2 * x, (21,)),
    ]
    with pytest.raises(TaskFailed, match="task 'train theta-rand flex-given seed 2' failed twice: .*always fails"):
        cluster.run(tasks, quiet=True, on_result=lambda k, r: arrived.append((k, r)))
    assert (tmp_path / "attempts").read_text().count("attempt") == 2
    assert arrived == [(1, 42)]
    # a `dlo` command unit's failure carries its command and stderr
    bad = [Task("bad command", run_command, (["policy", "eval", "--layout", "nope"], str(tmp_path)))]
    with pytest.raises(TaskFailed, match=r"(?s)'bad command' failed twice: CommandFailed: .*exited 2.*invalid choice"):
        cluster.run(bad, quiet=True)


def _training_children_finder(seed: int):
    """A function listing the pids of `dlo` children with ``seed`` among their words (in /proc): a
    closure, so that Ray sends it by value (a worker cannot import this test module)."""

    def pids() -> list[int]:
        found = []
        for cmdline in pathlib.Path("/proc").glob("[0-9]*/cmdline"):
            try:
                words = cmdline.read_bytes().split(b"\0")
            except OSError:  # the process ended while we looked
                continue
            if b"workbench.cli" in words and str(seed).encode() in words:
                found.append(int(cmdline.parent.name))
        return found

    return pids


@pytest.mark.timeout(180)  # a cancel that does not arrive would otherwise wait for a 10M-episode training
@pytest.mark.skipif(not pathlib.Path("/proc/self/cmdline").exists(), reason="finds the child in /proc")
def test_ctrl_c_cancels_the_tasks_and_their_dlo_children(tmp_path, cluster):
    seed = 918273645  # marks this test's `dlo policy train` child (no other process has it)
    children = _training_children_finder(seed)

    def child_started() -> int:  # returns once the long training's child runs, not merely queued
        while not children():
            time.sleep(0.1)
        return 1

    def ctrl_c(_k, _result):
        raise KeyboardInterrupt  # as Ctrl-C in the driver's wait

    train = ["policy", "train", "--seed", str(seed), "--episodes", "10000000", "--out", str(tmp_path / "policy")]
    tasks = [Task("long training", run_command, (train, str(tmp_path))), Task("watcher", child_started)]
    with pytest.raises(KeyboardInterrupt):
        cluster.run(tasks, quiet=True, on_result=ctrl_c)
    deadline = time.monotonic() + 30
    while children() and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not children(), "the cancelled task's `dlo policy train` is still running"
    assert not (tmp_path / "policy").exists()  # nothing of the cancelled unit came back


def test_without_ray_the_flag_names_the_extra(monkeypatch, capsys, tmp_path):
    from workbench.cli import main

    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    with pytest.raises(ClusterUnavailable, match=r"pip install -e \.\[cluster\]"):
        connect()
    with pytest.raises(SystemExit) as exit_info:
        main(["reproduce", "--quick", "--out", str(tmp_path / "never"), "--ray"])
    assert exit_info.value.code == 2
    assert INSTALL_HINT in capsys.readouterr().err
    assert not (tmp_path / "never").exists()  # it failed before any stage


def test_an_address_nobody_listens_at_fails_at_once():
    from workbench.cluster import _check_reachable

    t0 = time.monotonic()
    with pytest.raises(ClusterUnavailable, match=r"no Ray cluster at 127\.0\.0\.1:1 .*ray start --head --port=1"):
        _check_reachable("127.0.0.1:1")
    assert time.monotonic() - t0 < 10  # Ray itself would retry it for minutes
    _check_reachable("auto")  # Ray resolves these itself
    _check_reachable(None)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_a_units_child_dies_with_the_worker_that_started_it(tmp_path):
    """A worker killed by a forced cancel (or lost) leaves no `dlo` child running on its node."""
    parent = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import os, subprocess, sys, time\n"
            "from workbench.cluster import LAUNCH_WITH_PARENT\n"
            "args = ['policy', 'train', '--episodes', '10000000', '--out', sys.argv[1]]\n"
            "child = subprocess.Popen([sys.executable, '-c', LAUNCH_WITH_PARENT, 'workbench.cli', str(os.getpid()), *args])\n"
            "print(child.pid, flush=True); time.sleep(600)",
            str(tmp_path / "policy"),
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    child = int(parent.stdout.readline())
    time.sleep(2.0)  # the child is past its start (importing the CLI)
    assert _alive(child), "the unit's child did not start"
    parent.kill()
    parent.wait()
    deadline = time.monotonic() + 10
    while _alive(child) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not _alive(child), "the unit's child outlived the process that started it"


def _alive(pid: int) -> bool:
    """Running (not a zombie waiting for a reaper)."""
    try:
        return pathlib.Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (FileNotFoundError, ProcessLookupError):
        return False
