import os

import numpy as np
import pytest

os.environ.setdefault("PYTHONHASHSEED", "0")
os.environ.setdefault("RAY_DEDUP_LOGS", "0")


@pytest.fixture(scope="module")
def ray_local():
    """A local Ray runtime for one test module (module scope: test_cluster.py runs `ray stop`)."""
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
