"""`dlo reproduce --quick` end to end: the paper's whole pipeline on a tiny budget (CI runs it)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest


@pytest.mark.slow
@pytest.mark.parametrize("layout", ["arm", "paper"])
def test_quick_reproduction_writes_both_tables_figures_and_policies(tmp_path, layout):
    out = tmp_path / "repro"
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "workbench.cli",
            "reproduce",
            "--quick",
            "--layout",
            layout,
            "--out",
            str(out),
            "--json",
        ],
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    summary = json.loads(done.stdout)
    assert "SAC training: 100%" in done.stderr and "4/4" in done.stderr  # progress shows with --json too
    assert summary["quick"] and summary["wall_s"] > 0 and summary["layout"] == layout
    assert {r["layout"] for r in summary["table_ii"]} == {layout}
    methods = {(r["method"], r["theta"]) for r in summary["table_ii"]}
    assert methods == {
        (m, t) for m in ("Ours w/ f", "Ours w/o f", "VB w/ f", "VB w/o f", "Random f") for t in ("rand", "fix")
    }
    assert {r["model"] for r in summary["table_i"]} == {"analytic", "mlp", "gnn", "gnn-noaug"}
    report = (out / "REPORT.md").read_text()
    assert "## Table I" in report and "| rand θ | success rate (%) |" in report and "fix θ" in report
    for name in ("policy_angles.png", "flex/table1.png", "table_ii.md"):
        assert (out / name).stat().st_size > 0
    assert len(list((out / "policies").glob(f"{layout}_theta-*_flex-*_seed-0.pt"))) == 4
    assert len(list((out / "policy").glob(f"sac_{layout}_*/training_curve.png"))) == 4
    angles = json.loads((out / "policy_angles.json").read_text())["rows"]
    assert {r["angle_range"] for r in angles} == {"low", "mid", "high"}


def test_the_device_reaches_every_training_command_and_a_missing_gpu_stops_at_once(tmp_path, capsys):
    """`dlo reproduce --device cuda:0` trains every SAC run with `dlo policy train --device cuda:0`;
    without the flag the commands name no device (the CPU default). On a machine without a GPU the
    command stops before its first stage, with the fix in the message."""
    import pathlib

    import warp as wp

    from models.policy_train import TrainConfig
    from workbench.cli import main as dlo
    from workbench.cli.reproduce import _train_command

    cmd = _train_command(TrainConfig(device="cuda:0"), {"seed", "device"}, pathlib.Path("p.pt"))
    assert cmd[cmd.index("--device") + 1] == "cuda:0"
    assert "--device" not in _train_command(TrainConfig(), {"seed"}, pathlib.Path("p.pt"))
    if not wp.is_cuda_available():
        assert dlo(["reproduce", "--quick", "--device", "cuda:0", "--out", str(tmp_path / "r")]) == 2
        assert "train with --device cpu" in capsys.readouterr().err
        assert not (tmp_path / "r").exists()
