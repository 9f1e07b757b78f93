"""SAC on the insertion task end to end on a tiny budget: files appear, evaluation reports."""

from __future__ import annotations

import json
import pathlib

import numpy as np
import pytest

from models.insertion_policy import InsertionVecEnv, true_flexibility
from models.policy_train import TrainConfig, train
from sim.materials import PRESETS


def test_true_flexibility_orders_the_presets_from_wire_to_silk():
    f = true_flexibility([PRESETS["wire_rope"], PRESETS["thin_nylon"], PRESETS["silk"]])
    assert f[0] < f[1] < f[2]


def test_random_f_draws_over_the_whole_range_of_the_presets_labels():
    from sim.env import F_RANGE_PER_M, F_REF_PER_M

    f = true_flexibility(list(PRESETS.values()))
    assert F_RANGE_PER_M[0] <= f.min() and f.max() <= F_RANGE_PER_M[1]
    assert f.max() >= 0.9 * F_RANGE_PER_M[1]  # the range is the presets', not a narrower one
    venv = InsertionVecEnv(256, theta="rand", flex="random", seed=0)
    shown = venv.reset()[:, -1] * F_REF_PER_M  # the observation carries f / F_REF_PER_M
    assert shown.min() < 20.0 and shown.max() > 180.0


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
    result = train(
        TrainConfig(
            theta="fix",
            flex="true",
            episodes=128,
            num_envs=16,
            eval_every_episodes=64,
            eval_episodes=16,
            out_dir=str(tmp_path),
        )
    )
    out = pathlib.Path(result["out_dir"])
    assert (out / "final.zip").is_file() and (out / "training_curve.png").is_file()
    record = json.loads((out / "history.json").read_text())
    history = record["history"]
    # where the time went: the batched rollouts, the validations, and SB3's updates
    assert record["config"]["device"] == "cpu"
    spent = record["time_s"]
    assert spent["simulation"] > 0.0 and spent["evaluation"] > 0.0 and spent["gradient_steps_and_rest"] > 0.0
    assert sum(spent.values()) == pytest.approx(record["wall_s"], rel=1e-6)
    assert [h["episodes_trained"] for h in history] == [64, 128]
    assert all(0.0 <= h["success_rate"] <= 1.0 for h in history)
    assert any(p.name.startswith("events") for p in (out / "tb").rglob("*"))
    # the best validation checkpoint is kept and is what --export ships
    best = max(reversed(history), key=lambda h: h["success_rate"])
    assert result["best_episodes"] == best["episodes_trained"]
    assert (out / "best.zip").read_bytes() == (out / f"checkpoint_{best['episodes_trained']}.zip").read_bytes()
    from workbench.cli import main as dlo

    assert dlo(["policy", "export", str(out / "final.zip"), "--best", "--out", str(tmp_path / "best.pt")]) == 0
    from models.insertion_policy import load_policy

    assert load_policy(tmp_path / "best.pt").meta == {
        "layout": "arm",
        "theta": "fix",
        "flex": "true",
        "seed": 0,
        "episodes": 128,
        "episodes_selected": best["episodes_trained"],
    }
    # a later run in the same folder without evaluations ships its own final model, not the old best
    again = train(
        TrainConfig(
            theta="fix",
            flex="true",
            episodes=32,
            num_envs=16,
            eval_every_episodes=64,
            eval_episodes=16,
            out_dir=str(tmp_path),
        )
    )
    assert "best_episodes" not in again and not (out / "best.zip").exists()
    # the learning rate decays linearly to zero: the last updates settle the policy
    model = result["model"]
    assert model.lr_schedule(1.0) == pytest.approx(3e-4) and model.lr_schedule(0.0) == 0.0
    assert model.actor.optimizer.param_groups[0]["lr"] <= 3e-4 * 16 / 128 + 1e-12


def test_best_checkpoint_is_the_peak_of_the_validation_curve_and_the_later_one_on_a_tie(tmp_path):
    from models.policy_train import best_checkpoint

    rates = {64: 0.2, 128: 0.7, 192: 0.4, 256: 0.7, 320: 0.5}
    (tmp_path / "history.json").write_text(
        json.dumps({"history": [{"episodes_trained": k, "success_rate": v} for k, v in rates.items()]})
    )
    for k in rates:
        (tmp_path / f"checkpoint_{k}.zip").write_bytes(b"")
    path, entry = best_checkpoint(tmp_path)
    assert path == tmp_path / "checkpoint_256.zip" and entry["success_rate"] == 0.7


def test_best_checkpoint_says_what_is_missing(tmp_path):
    from models.policy_train import best_checkpoint

    with pytest.raises(ValueError, match="history.json"):
        best_checkpoint(tmp_path)
    (tmp_path / "history.json").write_text(json.dumps({"history": [{"episodes_trained": 64, "success_rate": 0.5}]}))
    with pytest.raises(ValueError, match="checkpoint_64.zip"):
        best_checkpoint(tmp_path)


def test_policy_eval_names_a_missing_or_corrupt_checkpoint(tmp_path):
    import subprocess
    import sys

    corrupt = tmp_path / "broken.zip"
    corrupt.write_bytes(b"not a zip file")
    for path, words in ((tmp_path / "missing.zip", "does not exist"), (corrupt, "cannot load")):
        out = subprocess.run(
            [
                sys.executable,
                "-m",
                "workbench.cli",
                "policy",
                "eval",
                "--model",
                str(path),
                "--episodes",
                "1",
                "--json",
            ],
            capture_output=True,
            text=True,
            timeout=300,
        )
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


def test_exported_policy_acts_like_the_trained_one_and_bad_files_are_named(tmp_path):
    from stable_baselines3 import SAC

    from models.insertion_policy import PolicyLoadError, export_policy, load_policy, observes_flexibility

    venv = InsertionVecEnv(4, theta="rand", flex="true", seed=1)
    model = SAC("MlpPolicy", venv, seed=0)
    obs = venv.reset()
    exported = load_policy(export_policy(model, tmp_path / "p.pt", {"seed": 0}))
    full, small = model.predict(obs, deterministic=True)[0], exported.predict(obs, deterministic=True)[0]
    assert np.abs(full - small).max() < 5e-3  # float16 weights
    assert observes_flexibility(exported) and exported.meta == {"seed": 0}
    with pytest.raises(PolicyLoadError, match="trained with the flexibility input, but without"):
        load_policy(tmp_path / "p.pt", expect_flexibility=False)
    (tmp_path / "bad.pt").write_bytes(b"garbage")
    for path, words in ((tmp_path / "none.pt", "does not exist"), (tmp_path / "bad.pt", "cannot load")):
        with pytest.raises(PolicyLoadError, match=words):
            load_policy(path)


def test_policy_export_writes_into_static_only_with_ship(tmp_path, monkeypatch, capsys):
    """Without --out, `policy export` and `policy train --export` overwrote the shipped
    static/models/policies/*.pt; now that needs --ship, and without either they refuse in one line."""
    from stable_baselines3 import SAC

    import models.insertion_policy as ip
    import models.policy_train as pt
    from workbench.cli import main

    shipped_dir = tmp_path / "static"
    real = ip.shipped_policy_path
    monkeypatch.setattr(
        ip, "shipped_policy_path", lambda t, f, s, folder=shipped_dir, layout="arm": real(t, f, s, folder, layout)
    )
    monkeypatch.setattr(pt, "train", lambda *a, **k: pytest.fail("trained before refusing"))
    run = tmp_path / "run"
    run.mkdir()
    SAC("MlpPolicy", InsertionVecEnv(2, theta="rand", flex="true", seed=1), seed=0).save(run / "final.zip")
    (run / "history.json").write_text(json.dumps({"config": {"theta": "rand", "flex": "true", "seed": 4}}))
    shipped = real("rand", "true", 4, shipped_dir)
    for argv in (
        ["policy", "export", str(run / "final.zip")],
        ["policy", "train", "--export"],
        ["policy", "export", str(run / "final.zip"), "--ship", "--out", str(tmp_path / "p.pt")],
    ):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert "--ship" in err and ("--out" in err or "--export" in err) and len(err.strip().splitlines()) == 1
        assert not shipped_dir.exists()
    assert main(["policy", "export", str(run / "final.zip"), "--out", str(tmp_path / "p.pt")]) == 0
    assert (tmp_path / "p.pt").is_file() and not shipped_dir.exists()
    assert main(["policy", "export", str(run / "final.zip"), "--ship"]) == 0
    assert shipped.is_file() and str(shipped) in capsys.readouterr().out
    assert ip.load_policy(shipped).meta["seed"] == 4


def test_table_ii_markdown_has_the_papers_columns_and_std_over_seeds():
    from models.policy_eval import METHODS, table_markdown

    rows = [
        {
            "method": m,
            "theta": t,
            "success_rate": 0.5,
            "success_rate_std": 0.1,
            "avg_distance_cm": 1.0,
            "avg_distance_cm_std": 0.2,
            "seeds": 3 if m.startswith("Ours") or m == "Random f" else 1,
        }
        for m in METHODS
        for t in ("rand", "fix")
    ]
    md = table_markdown(rows).splitlines()
    assert md[0] == "| theta | metric | Ours w/ f | Ours w/o f | VB w/ f | VB w/o f | Random f |"
    assert md[2].startswith("| rand θ | success rate (%) | 50 ± 10 | 50 ± 10 | 50 | 50 | 50 ± 10 |")
    assert len(md) == 6


def test_policy_eval_json_schema_on_a_visual_baseline():
    import subprocess
    import sys

    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "workbench.cli",
            "policy",
            "eval",
            "--baseline",
            "vb-wo-f",
            "--theta",
            "fix",
            "--episodes",
            "4",
            "--json",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr
    row = json.loads(out.stdout)["rows"][0]
    assert {"method", "theta", "success_rate", "avg_distance_cm", "success_rate_std", "seeds"} <= set(row)
    assert row["method"] == "VB w/o f" and row["theta"] == "fix" and 0.0 <= row["success_rate"] <= 1.0


def test_success_by_flexibility_bins_the_scenes_by_their_true_f():
    from models.insertion_policy import DEFAULT_POLICY_PATH, load_policy
    from models.policy_eval import evaluate, success_by_flexibility

    policy = load_policy(DEFAULT_POLICY_PATH)
    rows = success_by_flexibility(policy, "rand", "true", episodes=24, seed=5, bins=3)
    assert sum(r["episodes"] for r in rows) == 24 and len(rows) == 3
    assert all(r["f_min_per_m"] <= r["f_max_per_m"] for r in rows)
    assert [r["f_max_per_m"] for r in rows] == sorted(r["f_max_per_m"] for r in rows)
    # the same scenes as evaluate(): the bins add up to its success rate
    overall = evaluate(policy, "rand", "true", 24, seed=5)["success_rate"]
    assert sum(r["success_rate"] * r["episodes"] for r in rows) / 24 == pytest.approx(overall)


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--by-flex", "-2", "--model", "x.pt"], "--by-flex: -2 is below 1"),  # argparse's type
        (["--by-flex", "3"], "--by-flex BINS needs BINS >= 1"),
        (["--by-flex", "3", "--model", "a.pt", "--model", "b.pt"], "--by-flex BINS needs BINS >= 1"),
    ],
)
def test_policy_eval_by_flex_needs_one_model_and_positive_bins(extra, message, capsys):
    from workbench.cli import main

    with pytest.raises(SystemExit) as info:
        raise SystemExit(main(["policy", "eval", "--theta", "rand", "--episodes", "4", *extra]))
    assert info.value.code == 2
    assert message in capsys.readouterr().err


def test_a_device_the_machine_lacks_is_refused_before_any_work(tmp_path):
    """`dlo policy train --device` / `dlo reproduce --device`: a GPU that is not there, or a device
    name that is none, stops the command at once with the fix in the message (nothing written)."""
    import warp as wp

    from models.policy_train import check_device

    check_device("cpu")
    with pytest.raises(ValueError, match="choose 'cpu' or 'cuda:N'"):
        check_device("tpu:0")
    if not wp.is_cuda_available():
        with pytest.raises(ValueError, match="train with --device cpu"):
            train(TrainConfig(episodes=16, num_envs=8, out_dir=str(tmp_path), device="cuda:0"))
        assert not any(tmp_path.iterdir())
