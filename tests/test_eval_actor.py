"""``--policy-option act=actor``: a planner checkpoint's latent SAC-Lag actor acting alone
(SafeDreamer's BSRP-Lag variant for a safedreamer checkpoint)."""

import numpy as np
import pytest
import torch

from .conftest import write_debug_checkpoint


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return write_debug_checkpoint(
        tmp_path_factory.mktemp("ckpt"), 0.3, {"vehicles_count": 6, "duration": 2.0}
    )


def test_the_actor_alone_acts_with_its_mode_on_the_posterior(checkpoint):
    from wmrmoe_ray.envs.config import CMDPConfig
    from wmrmoe_ray.envs.highway_cmdp import HighwayCMDPEnv
    from wmrmoe_ray.eval.checkpoint_policy import CheckpointPolicy
    from wmrmoe_ray.eval.episode import run_episode

    env = HighwayCMDPEnv(CMDPConfig(vehicles_count=6, duration=2.0))
    a = CheckpointPolicy(str(checkpoint), CMDPConfig(), {"act": "actor", "seed": 0})
    b = CheckpointPolicy(str(checkpoint), CMDPConfig(), {"act": "actor", "seed": 5})
    obs, info = env.reset(seed=3)
    a.reset(seed=3, info=info)
    action = a.act(obs)
    # by hand: the posterior after o_0 from the initial state, then tanh(mean) of the actor
    agent = a.agent
    wm = agent.parts.world_model
    state = agent.initial_state(1)
    with torch.no_grad():
        post, _ = wm.obs_step(
            {"deter": state["deter"], "stoch": state["stoch"]},
            state["prev_action"],
            torch.as_tensor(obs[None], dtype=torch.float32),
            torch.ones(1, dtype=torch.bool),
            generator=torch.Generator().manual_seed(0 * 1_000_003 + 3),
        )
        want = agent.parts.expert.actor.mode(wm.features(post))[0].numpy()
    np.testing.assert_allclose(action, want, atol=1e-6)
    assert float(a.last_trace["planned"][0]) == 0.0
    # deterministic up to the posterior's draw: two planner seeds, nearly the same episode
    ra, rb = run_episode(env, a, 4), run_episode(env, b, 4)
    assert ra["steps"] == rb["steps"] and not any(k.startswith("policy_w_") for k in ra)
    planned = run_episode(env, CheckpointPolicy(str(checkpoint), CMDPConfig(), {"seed": 0}), 4)
    assert "policy_w_rl" in planned


def test_act_is_named_in_the_label_and_bad_combinations_are_refused(checkpoint):
    from wmrmoe_ray.envs.config import CMDPConfig
    from wmrmoe_ray.eval.checkpoint_policy import CheckpointBatchPolicy
    from wmrmoe_ray.eval.policies import PolicySpec

    spec = PolicySpec(name="checkpoint", path=str(checkpoint), options={"act": "actor"})
    assert spec.label.endswith("+actor")
    with pytest.raises(ValueError, match="act='fly'"):
        CheckpointBatchPolicy(str(checkpoint), CMDPConfig(), {"act": "fly"})
    with pytest.raises(ValueError, match="act=actor with the rule safety layer"):
        CheckpointBatchPolicy(str(checkpoint), CMDPConfig(), {"act": "actor", "safety": {"layer": "rule"}})
