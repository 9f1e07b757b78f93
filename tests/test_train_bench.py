"""`dlo bench train` (issue 19, training's cost): K real SB3 training loops at once, each timed
after the others have warmed up, and the SAC stage projected from those rates."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from models.policy_train import TrainConfig
from models.train_bench import summarize

DLO = [sys.executable, "-m", "workbench.cli"]


def _run(seed: int, start: float, iteration_s: float) -> dict:
    return {
        "seed": seed,
        "iteration_s": iteration_s,
        "sim_s_per_step": 0.5 * iteration_s,
        "ms_per_update": 10.0,
        "rest_s_per_step": 0.01,
        "updates_per_s": 64 / iteration_s,
        "validation_s": 2.0,
        "interval": [start, start + 4 * iteration_s],
        "net_device": "cpu",
    }


def test_the_projection_is_the_stage_of_the_measured_rates():
    config = TrainConfig(episodes=12288, num_envs=64, eval_every_episodes=1024, eval_episodes=128)
    row = summarize(config, [_run(0, 100.0, 1.0), _run(1, 100.5, 1.2), _run(2, 101.0, 1.4)], runs_total=12)
    assert row["runs"] == 3 and row["iteration_s"] == 1.2  # the median run
    assert row["updates_per_s_total"] == pytest.approx(64 / 1.0 + 64 / 1.2 + 64 / 1.4, abs=0.1)
    # 192 iterations of 1.2 s and 12 validations of 2 s a run, 12 runs three at a time
    assert row["projected_run_s"] == pytest.approx(192 * 1.2 + 12 * 2.0)
    assert row["projected_sac_stage_s"] == pytest.approx(4 * (192 * 1.2 + 12 * 2.0))
    # the timed spans 100-104, 100.5-105.3 and 101-106.6 share 101-104: 3 s of a mean 4.8 s
    assert row["overlap"] == pytest.approx(3.0 / 4.8, abs=1e-3)
    apart = summarize(config, [_run(0, 0.0, 1.0), _run(1, 50.0, 1.0)], runs_total=12)
    assert apart["overlap"] == 0.0  # runs that did not run together say so


@pytest.mark.slow
def test_bench_train_times_runs_that_run_together():
    out = subprocess.run(
        DLO
        + ["bench", "train", "--runs", "2", "--steps", "2", "--envs", "4", "--runs-total", "4", "--profile", "--json"],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert out.returncode == 0, out.stderr
    (row,) = json.loads(out.stdout)["rows"]
    assert row["runs"] == 2 and row["envs"] == 4 and row["device"] == "cpu"
    assert sorted(r["seed"] for r in row["per_run"]) == [0, 1]  # two runs of their own, like a reproduction's
    assert row["overlap"] > 0.5  # they waited for each other, so their timed iterations overlapped
    assert row["ms_per_update"] > 0 and row["sim_s_per_step"] > 0 and row["validation_s"] > 0
    for r in row["per_run"]:  # an iteration is its simulation, its 4 updates and the loop's rest
        parts = r["sim_s_per_step"] + 4 * r["ms_per_update"] / 1000 + r["rest_s_per_step"]
        assert parts == pytest.approx(r["iteration_s"], rel=1e-6)
        assert r["rest_s_per_step"] >= 0
        assert "aten::addmm" in r["profile"]  # the profiled updates' operators: the networks' layers among them


@pytest.mark.parametrize(
    "args, message",
    [
        (["--runs", "0"], "below 1"),
        (["--device", "cuda:0"], "no CUDA GPU"),
    ],
)
def test_bench_train_refuses_bad_input_before_any_work(args, message):
    out = subprocess.run(DLO + ["bench", "train", *args], capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and message in out.stderr, out.stderr
