"""One vocabulary for the flexibility input (sim.env.Flexibility), one observation size, and one
set of SAC defaults (models.policy_train.TrainConfig) that `dlo policy train` is built from."""

from __future__ import annotations

import json

import numpy as np
import pytest

from sim.env import (
    NUM_PARTICLES,
    Flexibility,
    TaskConfig,
    observation,
    observation_dim,
    observation_has_flexibility,
    observation_space,
)


@pytest.mark.parametrize(
    "word, member",
    [
        ("given", Flexibility.GIVEN),
        ("true", Flexibility.GIVEN),
        ("none", Flexibility.NONE),
        ("false", Flexibility.NONE),
        ("random", Flexibility.RANDOM),
        (Flexibility.RANDOM, Flexibility.RANDOM),
    ],
)
def test_every_spelling_in_use_names_one_setting(word, member):
    assert Flexibility.parse(word) is member
    assert TaskConfig(flexibility=word).flexibility is member


def test_an_unknown_spelling_is_refused_with_the_choices():
    with pytest.raises(ValueError, match="'given', 'true', 'none', 'false', 'random'"):
        Flexibility.parse("yes")
    with pytest.raises(ValueError):
        TaskConfig(flexibility=["given"])


def test_each_setting_says_what_it_observes_trains_with_and_how_it_is_written():
    assert [f.observed for f in Flexibility] == [True, False, True]
    assert [f.trained for f in Flexibility] == [Flexibility.GIVEN, Flexibility.NONE, Flexibility.GIVEN]
    assert [f.flag_word for f in Flexibility] == ["true", "false", "random"]
    assert [f.record_word for f in Flexibility] == ["true", "none", "random"]
    assert f"{Flexibility.GIVEN}" == str(Flexibility.GIVEN) == "given" and json.dumps(Flexibility.NONE) == '"none"'


def test_the_shipped_policies_are_named_by_the_settings():
    from models.insertion_policy import DEFAULT_POLICY_PATH, SETTINGS, SHIPPED_POLICY_DIR, shipped_policy_path

    assert SETTINGS == (
        ("rand", Flexibility.GIVEN),
        ("rand", Flexibility.NONE),
        ("fix", Flexibility.GIVEN),
        ("fix", Flexibility.NONE),
    )
    names = {shipped_policy_path(t, f, s).name for t, f in SETTINGS for s in (0, 1, 2)}
    assert names == {p.name for p in SHIPPED_POLICY_DIR.glob("arm_*.pt")}
    assert shipped_policy_path("fix", Flexibility.NONE, 2).name == "arm_theta-fix_flex-false_seed-2.pt"
    for spelling in ("none", "false", Flexibility.NONE):  # history.json says none, the CLI false
        assert shipped_policy_path("fix", spelling, 2, layout="paper").name == "paper_theta-fix_flex-false_seed-2.pt"
    assert shipped_policy_path("rand", Flexibility.RANDOM, 1) == DEFAULT_POLICY_PATH  # Random f: the w/ f policy
    assert DEFAULT_POLICY_PATH.name == "arm_theta-rand_flex-true_seed-1.pt" and DEFAULT_POLICY_PATH.is_file()


def test_table_ii_columns_show_their_policies_one_setting():
    from models.policy_eval import METHOD_FLEXIBILITY, METHODS, SEARCH_METHOD, trained_with

    assert METHOD_FLEXIBILITY == {
        "Ours w/ f": Flexibility.GIVEN,
        "Ours w/o f": Flexibility.NONE,
        "Random f": Flexibility.RANDOM,
    }
    assert [trained_with(m) for m in METHODS + (SEARCH_METHOD,)] == [
        Flexibility.GIVEN,
        Flexibility.NONE,
        None,
        None,
        Flexibility.GIVEN,
        Flexibility.GIVEN,
    ]


@pytest.mark.parametrize("with_f", [False, True])
def test_the_observation_size_is_written_once(with_f):
    E = 3
    obs = observation(
        np.zeros((E, NUM_PARTICLES, 3)), np.zeros((E, 3)), np.zeros(E), np.full(E, 0.01), np.ones(E) if with_f else None
    )
    assert obs.shape == (E, observation_dim(with_f)) and observation_space(with_f).shape == (observation_dim(with_f),)
    assert observation_has_flexibility(observation_dim(with_f)) is with_f
    with pytest.raises(ValueError, match=f"this task has {observation_dim(False)} \\(\\+1 with f\\)"):
        observation_has_flexibility(observation_dim(True) + 1)


def test_policy_train_flags_take_their_defaults_and_types_from_train_config():
    import argparse

    from models.policy_train import TrainConfig
    from workbench.cli.policy import TRAIN_FLAGS, add_arguments_train

    p = argparse.ArgumentParser()
    add_arguments_train(p)
    args, defaults = p.parse_args([]), TrainConfig()
    assert (args.layout, args.theta, Flexibility.parse(args.flex)) == (defaults.layout, defaults.theta, defaults.flex)
    for flag, field, _ in TRAIN_FLAGS:
        assert getattr(args, flag[2:].replace("-", "_")) == getattr(defaults, field), flag
    assert (defaults.episodes, defaults.num_envs, defaults.eval_every_episodes, defaults.eval_episodes) == (
        8192,
        64,
        2048,
        256,
    )  # `dlo policy train`'s defaults, unchanged
    assert p.parse_args(["--envs", "8", "--updates-per-episode", "0.5"]).updates_per_episode == 0.5


def test_a_run_records_its_setting_in_the_words_earlier_runs_used():
    from models.policy_train import TrainConfig

    config = TrainConfig(theta="fix", flex="false", seed=2)
    assert config.flex is Flexibility.NONE
    assert config.run_name() == "sac_arm_theta-fix_flex-none_seed-2"
    record = config.record()
    assert record["flex"] == "none" and list(record) == [f for f in TrainConfig.__dataclass_fields__]
    assert TrainConfig(**{**record, "flex": record["flex"]}).flex is Flexibility.NONE
