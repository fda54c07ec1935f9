"""cluster.yaml is a valid Ray cluster-launcher file (Ray's own schema) and installs our pins."""

import copy
import pathlib

import jsonschema
import pytest
import yaml
from ray.autoscaler._private.util import prepare_config, validate_config

PATH = pathlib.Path(__file__).resolve().parents[1] / "cluster.yaml"


def load():
    return yaml.safe_load(PATH.read_text())


def test_cluster_yaml_passes_rays_schema():
    validate_config(prepare_config(copy.deepcopy(load())))


def test_a_bad_key_fails_the_same_check():
    bad = load()
    bad["available_node_types"]["cpu_rollout"]["min_wrokers"] = 1
    with pytest.raises(jsonschema.ValidationError):
        validate_config(prepare_config(bad))


def test_node_types_setup_and_security():
    cfg = load()
    assert {"head", "cpu_rollout", "gpu_learner"} <= set(cfg["available_node_types"])
    assert cfg["available_node_types"]["gpu_learner"]["resources"]["GPU"] == 1
    setup = "\n".join(cfg["setup_commands"])
    assert "torch==2.13.0" in setup and "-c ~/wmrmoe_ray/constraints.txt" in setup
    assert setup.index("torch==2.13.0") < setup.index("-e ~/wmrmoe_ray")  # torch first (CPU wheel)
    assert "--dashboard-host=127.0.0.1" in " ".join(cfg["head_start_ray_commands"])
    assert "~/.ray/auth_token" in cfg["file_mounts"]  # token auth stays on


def test_no_hyperparameters_in_cluster_yaml():
    text = PATH.read_text()
    for word in ("planner", "horizon", "preset", "cost_budget", "learning_rate", "lr:"):
        assert word not in text
