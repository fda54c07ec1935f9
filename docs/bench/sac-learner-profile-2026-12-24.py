"""Profile RLlib's SAC (``--algo sac``, the ``cpu`` preset) on the highway CMDP: where an update goes.

``python docs/bench/sac-learner-profile-2026-12-24.py [ITERATIONS]``: one env runner with 4 envs,
learning from 1 000 env steps, then cProfile over ITERATIONS training iterations (default 10).
The output of 2026-12-24 is ``sac-learner-profile-2026-12-24.txt`` beside it.
"""

import cProfile
import pstats
import sys
import time

import ray

import wmrmoe_ray.envs
from wmrmoe_ray.baselines.build import baseline_algo_config
from wmrmoe_ray.baselines.config import baseline_config
from wmrmoe_ray.envs.config import CMDPConfig


def main(iterations: int) -> None:
    wmrmoe_ray.envs.register()
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    cfg = baseline_config("sac", "cpu", {"sac": {"learning_starts": 1000}})
    config = baseline_algo_config(
        "sac",
        cfg,
        CMDPConfig.from_dict({}).to_dict(),
        num_env_runners=1,
        num_envs_per_runner=4,
        rollout_fragment_length=50,
        save_replay=False,
    )
    algo = config.build_algo()
    t = time.time()
    result = algo.train()
    while algo._env_steps < 1500:
        result = algo.train()
    print("warm", algo._env_steps, time.time() - t, flush=True)
    updates0, steps0, t = result["wmrmoe/learner_updates"], algo._env_steps, time.time()
    profile = cProfile.Profile()
    profile.enable()
    for _ in range(iterations):
        result = algo.train()
    profile.disable()
    dt = time.time() - t
    updates = result["wmrmoe/learner_updates"] - updates0
    steps = algo._env_steps - steps0
    print(f"updates {updates:.0f} env steps {steps} in {dt:.1f}s: {updates / dt:.2f} upd/s")
    stats = pstats.Stats(profile)
    stats.sort_stats("cumulative").print_stats(45)
    stats.sort_stats("tottime").print_stats(25)


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 10)
