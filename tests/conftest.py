import os

import numpy as np
import pytest

os.environ.setdefault("PYTHONHASHSEED", "0")
os.environ.setdefault("RAY_DEDUP_LOGS", "0")


@pytest.fixture
def one_thread():
    """One torch thread for the test (the test machine is shared: more only oversubscribe it)."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def ray_local():
    """A local Ray runtime of its own for one test module."""
    import ray

    if not ray.is_initialized():
        # "local": a runtime of its own even when a `ray start` cluster runs on this machine
        ray.init(
            address="local", num_cpus=2, include_dashboard=False, log_to_driver=False, logging_level="ERROR"
        )
    yield ray
    ray.shutdown()


def make_obs(layout, ego_y=4.0, ego_v=25.0, heading=0.0, neighbours=(), progress=100.0):
    """Normalised observation from raw features; ``neighbours`` = [(dx, dy, dvx), ...]."""
    from wmrmoe_ray.core.layout import FEATURES_PER_VEHICLE

    raw = np.zeros(layout.obs_dim)
    raw[:6] = (
        progress,
        ego_y,
        ego_v * np.cos(heading),
        ego_v * np.sin(heading),
        np.cos(heading),
        np.sin(heading),
    )
    for i, (dx, dy, dvx) in enumerate(neighbours):
        j = FEATURES_PER_VEHICLE * (1 + i)
        raw[j : j + 6] = (dx, dy, dvx, 0.0, 1.0, 0.0)
    off, scale = layout.offsets_scales()
    norm = (raw - off) / scale
    norm[FEATURES_PER_VEHICLE * (1 + len(neighbours)) :] = 0.0
    assert np.all(np.abs(norm) <= 1.0), "test scene outside the normalisation range"
    return norm.astype(np.float32)


def write_debug_checkpoint(directory, lagrange_lambda, env_config, method_overrides=None):
    """A ``wmrmoe_policy.pt`` of freshly initialised debug-preset parts (seeded) in ``directory``,
    saved with the debug preset's config and ``method_overrides`` merged in."""
    import torch

    from wmrmoe_ray.core.config import MethodConfig, build_parts
    from wmrmoe_ray.rllib.policy_file import save_policy

    torch.manual_seed(0)
    cfg = MethodConfig.from_preset("debug", method_overrides)
    parts = build_parts(cfg)
    state = {"lagrange_lambda": torch.tensor(lagrange_lambda)}
    for name in ("world_model", "expert", "router"):
        part = getattr(parts, name)
        state.update({f"{name}.{k}": v for k, v in part.state_dict().items()})
    save_policy(str(directory), state, cfg.to_dict(), env_config)
    return directory
