"""SAC on the insertion task end to end on a tiny budget: files appear, evaluation reports."""

from __future__ import annotations

import json
import pathlib

import numpy as np
import pytest

from models.insertion_policy import InsertionVecEnv, TrainConfig, train, true_flexibility
from sim.materials import PRESETS


def test_true_flexibility_orders_the_presets_from_wire_to_silk():
    f = true_flexibility([PRESETS["wire_rope"], PRESETS["thin_nylon"], PRESETS["silk"]])
    assert f[0] < f[1] < f[2]


def test_vec_env_ends_every_episode_and_resamples_scenes():
    venv = InsertionVecEnv(4, theta="rand", flex="true", seed=0)
    obs = venv.reset()
    assert obs.shape == (4, 85)
    obs2, rewards, dones, infos = venv.step(np.zeros((4, 7), dtype=np.float32))
    assert dones.all() and rewards.shape == (4,)
    assert all("terminal_observation" in i and "reward_terms" in i for i in infos)
    assert not np.allclose(obs2, obs)


@pytest.mark.slow
def test_tiny_training_run_writes_model_curve_and_history(tmp_path):
    result = train(TrainConfig(theta="fix", flex="true", episodes=128, num_envs=16, eval_every_episodes=64,
                               eval_episodes=16, out_dir=str(tmp_path)))
    out = pathlib.Path(result["out_dir"])
    assert (out / "final.zip").is_file() and (out / "training_curve.png").is_file()
    history = json.loads((out / "history.json").read_text())["history"]
    assert [h["episodes_trained"] for h in history] == [64, 128]
    assert all(0.0 <= h["success_rate"] <= 1.0 for h in history)
    assert any(p.name.startswith("events") for p in (out / "tb").rglob("*"))


def test_policy_eval_names_a_missing_or_corrupt_checkpoint(tmp_path):
    import subprocess
    import sys

    corrupt = tmp_path / "broken.zip"
    corrupt.write_bytes(b"not a zip file")
    for path, words in ((tmp_path / "missing.zip", "does not exist"), (corrupt, "cannot load")):
        out = subprocess.run([sys.executable, "-m", "workbench.cli", "policy", "eval", "--model", str(path),
                              "--episodes", "1", "--json"], capture_output=True, text=True, timeout=300)
        assert out.returncode == 2 and str(path) in out.stderr and words in out.stderr
        assert out.stdout == ""


def test_visual_baselines_produce_valid_actions_and_grasp_by_flexibility():
    from models.visual_baselines import VB_GRASP_INDEX, vb_grasp_index, visual_baseline_actions

    venv = InsertionVecEnv(4, theta="fix", flex="true", seed=3)
    venv.reset()
    for with_f in (False, True):
        actions = visual_baseline_actions(venv.env, with_f)
        assert actions.shape == (4, 7) and np.all(np.abs(actions) <= 1.0)
    assert vb_grasp_index(np.array([0.0, 60.0])).tolist() == [20, 2]  # stiff far from the head, soft near
    assert VB_GRASP_INDEX == 4  # the paper's i_p = 5, counted from the head
