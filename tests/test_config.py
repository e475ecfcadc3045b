"""Strict YAML configuration loading."""

import dataclasses
import os

import pytest

from mcts_gait import CONFIGS
from mpc_jax.config import ConfigError, from_dict, load_yaml, to_dict
from mpc_jax.mpc import MPC_SOLVER, MPCSetup, load_setup


def test_shipped_config_matches_the_defaults():
    assert load_setup(os.path.join(CONFIGS, "mpc.yaml")) == MPCSetup()


def test_round_trip_through_a_dict():
    setup = MPCSetup()
    assert from_dict(MPCSetup, to_dict(setup)) == setup


def test_unknown_key_names_the_key_the_file_and_a_suggestion(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text("mpc:\n  horizn: 8\n")
    with pytest.raises(ConfigError, match=r"bad.yaml: unknown key 'mpc.horizn'; did you mean "
                                          r"'mpc.horizon'\?"):
        load_setup(path)


def test_wrong_type_and_wrong_length_are_errors(tmp_path):
    path = tmp_path / "types.yaml"
    path.write_text("solver:\n  max_iter: 10.5\n")
    with pytest.raises(ConfigError, match="'solver.max_iter' must be an integer"):
        load_setup(path)
    path.write_text("mpc:\n  weight_velocity: [1, 2]\n")
    with pytest.raises(ConfigError, match="'mpc.weight_velocity' must have 3 entries"):
        load_setup(path)
    path.write_text("solver:\n  adaptive_rho: 1\n")
    with pytest.raises(ConfigError, match="must be true or false"):
        load_setup(path)


@pytest.mark.parametrize("text, name", [("solver:\n  alpha: 2.5\n", "alpha"),
                                        ("mpc:\n  max_normal_force: -1.0\n",
                                         "max_normal_force")])
def test_invalid_values_are_rejected_by_the_dataclasses(tmp_path, text, name):
    path = tmp_path / "values.yaml"
    path.write_text(text)
    with pytest.raises(ValueError, match=name):
        load_setup(path)


def test_missing_file_and_broken_yaml(tmp_path):
    with pytest.raises(ConfigError, match="config file not found"):
        load_setup(tmp_path / "nope.yaml")
    path = tmp_path / "broken.yaml"
    path.write_text("mpc: [unclosed\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_setup(path)


def test_extends_merges_sections(tmp_path):
    (tmp_path / "base.yaml").write_text("solver:\n  rho: 0.5\n  max_iter: 7\n")
    (tmp_path / "child.yaml").write_text("extends: base.yaml\nsolver:\n  max_iter: 9\n")
    setup = load_setup(tmp_path / "child.yaml")
    assert setup.solver == dataclasses.replace(MPC_SOLVER, rho=0.5, max_iter=9)
    (tmp_path / "loop.yaml").write_text("extends: loop.yaml\n")
    with pytest.raises(ConfigError, match="loops"):
        load_yaml(tmp_path / "loop.yaml", MPCSetup)
