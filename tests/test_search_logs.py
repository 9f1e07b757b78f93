"""Twin-search logs summarised (`dlo policy eval --method twin-search --from-log`): one log per bin of
f, and several logs of one evaluation side by side with their union."""

from __future__ import annotations

import json

import pytest

from models.twin_search import log_by_flexibility, union_of_logs


def write_log(path, rows):
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    return path


def row(batch, f, success):
    return {"batch": batch, "f_true_per_m": f, "success": success, "source": "search", "predicted_success": 0.5}


def test_the_union_counts_a_scene_any_log_inserted_on_the_scenes_all_logs_hold(tmp_path):
    # batch 1 finished before batch 0 in the first log (a run of batch tasks appends as they finish)
    a = write_log(
        tmp_path / "a.jsonl", [row(1, 30.0, False), row(1, 40.0, True), row(0, 10.0, True), row(0, 20.0, False)]
    )
    b = write_log(tmp_path / "b.jsonl", [row(0, 10.0, False), row(0, 20.0, True)])  # batch 1 not done yet
    out = union_of_logs([a, b], theta="fix", episodes=8, seed=3, bins=2)
    assert out["scenes_common"] == 2  # batch 0's two scenes
    assert out["inserted"] == [1, 1] and out["inserted_by_any"] == 2
    assert sum(r["episodes"] for r in out["by_flexibility"]) == 2
    assert sum(r["inserted_by_any"] for r in out["by_flexibility"]) == 2


def test_logs_of_different_evaluations_are_refused(tmp_path):
    a = write_log(tmp_path / "a.jsonl", [row(0, 10.0, True)])
    b = write_log(tmp_path / "b.jsonl", [row(0, 11.0, True)])
    with pytest.raises(ValueError, match="not of the same evaluation"):
        union_of_logs([a, b], theta="fix", episodes=8, seed=3)
    with pytest.raises(ValueError, match="two or more"):
        union_of_logs([a], theta="fix", episodes=8, seed=3)


def test_one_log_is_summarised_in_batch_order_per_bin(tmp_path):
    a = write_log(tmp_path / "a.jsonl", [row(1, 300.0, False), row(0, 0.01, True)])
    out = log_by_flexibility(a, theta="fix", episodes=8, seed=3, bins=2)
    assert out["scenes_done"] == 2 and out["success_rate"] == 0.5
    low, high = out["by_flexibility"]
    assert (low["success_rate"], high["success_rate"]) == (1.0, 0.0)  # clipped into the end bins
