"""Config: paper defaults, TOML and --set overrides, and errors that name the key."""

import subprocess
import sys

import pytest

from hdqn.common.config import Config, ConfigError, from_dict, load_config, to_dict


def test_defaults_are_the_papers_values():
    cfg = Config()
    assert cfg.replay.d1_capacity == 1_000_000 and cfg.replay.d2_capacity == 50_000
    assert cfg.learner.controller_lr == cfg.learner.meta_lr == 2.5e-4
    assert cfg.learner.meta_gamma == 0.99 and cfg.learner.batch_size == 32
    assert cfg.montezuma.frameskip == 4 and cfg.montezuma.goal_radius_px == 9.0
    assert cfg.exploration.epsilon_start == 1.0 and cfg.exploration.epsilon_end == 0.1
    assert cfg.learner.target_update == "soft" and cfg.learner.target_tau == 0.001
    assert cfg.mdp.anneal_steps == 50_000


def test_toml_then_set_overrides(tmp_path):
    path = tmp_path / "run.toml"
    path.write_text('[learner]\nmeta_lr = 5e-4\nbatch_size = 256\n[run]\nname = "exp1"\n')
    endpoints = "zenoh.connect=tcp/127.0.0.1:1,tcp/127.0.0.1:2"
    cfg = load_config(path, ["learner.batch_size=64", endpoints])
    assert cfg.learner.meta_lr == 5e-4
    assert cfg.learner.batch_size == 64  # --set wins over the file
    assert cfg.run.name == "exp1"
    assert cfg.zenoh.connect == ["tcp/127.0.0.1:1", "tcp/127.0.0.1:2"]


def test_profile_applies_before_overrides():
    cfg = load_config(profile="test", overrides=["replay.d1_min_size=600"])
    assert cfg.replay.d1_capacity == 20_000 and cfg.replay.d1_min_size == 600


@pytest.mark.parametrize("override, words", [
    ("learner.lrr=1", ["learner.lrr", "unknown", "controller_lr"]),
    ("nosuch.x=1", ["nosuch.x", "unknown", "learner"]),
    ("learner.batch_size=abc", ["learner.batch_size", "an integer"]),
    ("learner.batch_size=2.5", ["learner.batch_size", "an integer"]),
    ("learner.meta_gamma=1.5", ["learner.meta_gamma", "[0.0, 1.0]"]),
    ("learner.gamma=0.9", ["learner.gamma is no longer a config key", "learner.meta_gamma"]),
    ("learner.optimizer=sgd", ["learner.optimizer", "rmsprop", "adam"]),
    ("learner.double_dqn=maybe", ["learner.double_dqn", "boolean"]),
    ("learner.gamma", ["SECTION.NAME=VALUE"]),
])
def test_bad_overrides_name_the_key_and_expectation(override, words):
    with pytest.raises(ConfigError) as error:
        load_config(overrides=[override])
    for word in words:
        assert word in str(error.value)


def test_bad_toml_types_and_unknown_sections(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text('[learner]\nbatch_size = "big"\n')
    with pytest.raises(ConfigError, match=r"learner\.batch_size: expected an integer"):
        load_config(path)
    path.write_text('[nonsense]\nx = 1\n')
    with pytest.raises(ConfigError, match=r"unknown config key 'nonsense\.x'"):
        load_config(path)
    path.write_text('not = [valid')
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(path)
    with pytest.raises(ConfigError, match="cannot read config file"):
        load_config(tmp_path / "missing.toml")


def test_cross_field_rules():
    with pytest.raises(ConfigError, match=r"replay\.d1_min_size"):
        load_config(overrides=["replay.d1_capacity=100", "replay.d1_min_size=200"])
    with pytest.raises(ConfigError, match=r"exploration\.epsilon_end"):
        load_config(overrides=["exploration.epsilon_end=1.0", "exploration.epsilon_start=0.5"])
    with pytest.raises(ConfigError, match=r"replay\.rate_limit is no longer a config key: use "
                                          r"replay\.pacing"):
        load_config(overrides=["replay.rate_limit=false"])
    # n-step targets are flat DQN's: the controller's goal changes between its options.
    with pytest.raises(ConfigError, match=r"learner\.n_step: expected 1 for agent 'hdqn'"):
        load_config(overrides=["learner.n_step=3"])
    assert load_config(overrides=["run.agent=dqn", "learner.n_step=3"]).learner.n_step == 3


def test_round_trip_through_dict():
    cfg = load_config(profile="test", overrides=["learner.double_dqn=true"])
    assert from_dict(to_dict(cfg)) == cfg
    old = to_dict(cfg)  # an older checkpoint's config, under the keys it had then
    old["learner"]["gamma"] = old["learner"].pop("meta_gamma")
    old["replay"]["rate_limit"] = True
    assert from_dict(old) == cfg


def test_cli_reports_config_errors_without_traceback():
    result = subprocess.run([sys.executable, "-m", "hdqn.common.cli", "mdp", "--set",
                             "mdp.seeds=0"], capture_output=True, text=True, timeout=60)
    assert result.returncode == 2
    assert "mdp.seeds" in result.stderr and "Traceback" not in result.stderr
