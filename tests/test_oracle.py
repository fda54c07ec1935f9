"""``oracle-ccem``: the simulator as the planner's model (wmrmoe_ray/eval/oracle.py).

Exactness: a rollout through the adapter equals stepping the real env with the same actions, bit
for bit (observation, reward, cost, termination), from roots reached by different routes and with
the pool reused across planning calls and episodes; the root is never changed; terminated rows stay
terminated. Small envs and tiny planner sizes keep every test to a few seconds.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from wmrmoe_ray.core.protocols import LatentDynamics, expand_state, index_state
from wmrmoe_ray.core.strict_config import ConfigError
from wmrmoe_ray.envs.config import CMDPConfig
from wmrmoe_ray.envs.highway_cmdp import HighwayCMDPEnv
from wmrmoe_ray.eval import policies
from wmrmoe_ray.eval.episode import run_episode
from wmrmoe_ray.eval.oracle import OracleDynamics, oracle_config

CFG = CMDPConfig(density="medium", vehicles_count=20)
TINY = {"planner": {"candidates": 8, "horizon": 3, "iterations": 1}, "progress": False}


def _env_at(seed: int, prefix: np.ndarray) -> tuple[HighwayCMDPEnv, np.ndarray]:
    env = HighwayCMDPEnv(CFG)
    obs, _ = env.reset(seed=seed)
    for a in prefix:
        obs, *_ = env.step(a)
    return env, obs


def _snapshot(env: HighwayCMDPEnv) -> tuple:
    vehicles = tuple(
        (v.position.tobytes(), float(v.heading), float(v.speed), v.lane_index, bool(v.crashed))
        for v in env.road.vehicles
    )
    return vehicles, env.time, env.steps, env._steps_taken, str(env.np_random.bit_generator.state)


def _actions(rng: np.random.Generator, rows: int, steps: int) -> np.ndarray:
    """float32 actions: gentle driving, a swerve off the road, hard acceleration, uniform noise."""
    acts = rng.uniform(-1.0, 1.0, size=(rows, steps, 2)).astype(np.float32)
    acts[0, :, 1] *= 0.05
    acts[1, :, 1] = 0.9  # leaves the road within the rollout
    acts[2, :, 0], acts[2, :, 1] = 1.0, 0.0
    return acts


def _check_against_env(feats: list[np.ndarray], acts: np.ndarray, seed: int, prefix: np.ndarray) -> set:
    """Replays every row on a fresh env; returns how rows terminated ("crashed", "offroad")."""
    D = CFG.layout().obs_dim
    ends = set()
    for r in range(acts.shape[0]):
        env, _ = _env_at(seed, prefix)
        done = False
        for k in range(acts.shape[1]):
            f = feats[k][r]
            if done:  # stays terminated: obs kept, reward 0, cost 0, cont 0
                np.testing.assert_array_equal(f[:D], feats[k - 1][r][:D])
                assert (f[D:] == 0.0).all()
                continue
            obs, reward, terminated, _, info = env.step(acts[r, k].astype(np.float64))
            np.testing.assert_array_equal(f[:D], obs, err_msg=f"row {r} step {k}")
            assert f[D] == np.float32(reward) and f[D + 1] == np.float32(info["cost"]), (r, k)
            assert f[D + 2] == (0.0 if terminated else 1.0), (r, k)
            done = terminated
            ends |= {name for name in ("crashed", "offroad") if info[name]}
    return ends


def test_adapter_rollouts_equal_the_real_env():
    dyn = OracleDynamics(CFG.layout().obs_dim, seed=3)
    assert isinstance(dyn, LatentDynamics)
    rng = np.random.default_rng(0)
    R, T = 4, 25
    ends = set()
    # a root, a later root of the same episode, new episodes: the pool is reused (copy_sim_state)
    for seed, n_prefix in ((7, 5), (7, 12), (11, 0), (12, 0)):
        prefix = np.tile(np.array([[0.3, 0.0]]), (n_prefix, 1))
        root, obs = _env_at(seed, prefix)
        before = _snapshot(root)
        state = expand_state(dyn.begin([root], obs[None]), R)
        assert dyn.features(state).shape == (R, dyn.feat_dim)
        acts = _actions(rng, R, T)
        feats = []
        for k in range(T):
            state = dyn.img_step(state, torch.from_numpy(acts[:, k]))
            feats.append(dyn.features(state).numpy().copy())
        assert _snapshot(root) == before, "planning changed the real env"
        ends |= _check_against_env(feats, acts, seed, prefix)
        pred = dyn.predict(dyn.features(state))
        np.testing.assert_array_equal(dyn.decode(dyn.features(state)).numpy(), feats[-1][:, :-3])
        assert pred.cont.shape == (R,) and set(pred.cont.tolist()) <= {0.0, 1.0}
    assert ends == {"crashed", "offroad"}  # seed 12: full acceleration hits the leader
    assert dyn.copies == 4 * R and dyn.deep_copies == R  # later calls reuse the pool (copy_sim_state)


def test_branching_copies_and_stale_states():
    dyn = OracleDynamics(CFG.layout().obs_dim)
    root, obs = _env_at(5, np.zeros((3, 2)))
    state = dyn.begin([root], obs[None])
    a = torch.tensor([[0.2, 0.0]])
    mid = dyn.img_step(state, a)
    # two rows from one non-root state: one advances that copy, the other gets a copy of it first
    two = dyn.img_step(expand_state(mid, 2), torch.tensor([[0.5, 0.0], [-0.5, 0.02]]))
    for r, second in enumerate(([0.5, 0.0], [-0.5, 0.02])):
        env, _ = _env_at(5, np.zeros((3, 2)))
        env.step(np.array([0.2, 0.0], dtype=np.float32).astype(np.float64))
        want, *_ = env.step(np.array(second, dtype=np.float32).astype(np.float64))
        np.testing.assert_array_equal(dyn.decode(dyn.features(index_state(two, torch.tensor([r])))[0]), want)
    with pytest.raises(RuntimeError, match="already stepped"):
        dyn.img_step(mid, a)
    root_again = dyn.img_step(state, a)  # a root may be stepped any number of times
    np.testing.assert_array_equal(root_again["feat"].numpy(), mid["feat"].numpy())
    dyn.begin([root], obs[None])
    with pytest.raises(RuntimeError, match="earlier planning call"):
        dyn.img_step(root_again, a)


def test_copies_draw_from_their_own_generators():
    """Imagining never advances the real env's generator, and the futures do not depend on the
    copies' generators: nothing draws from them while stepping (docs/ORACLE.md)."""
    root, obs = _env_at(9, np.zeros((2, 2)))
    rng_state = str(root.np_random.bit_generator.state)
    acts = torch.from_numpy(_actions(np.random.default_rng(1), 3, 15))
    runs = []
    for seed in (0, 1):
        dyn = OracleDynamics(CFG.layout().obs_dim, seed=seed)
        state = expand_state(dyn.begin([root], obs[None]), 3)
        for k in range(acts.shape[1]):
            state = dyn.img_step(state, acts[:, k])
        copies = dyn._pool[: dyn._in_use]
        assert all(c.road.np_random is not root.road.np_random for c in copies)
        for i, c in enumerate(copies):  # stepping drew nothing from them
            fresh = np.random.default_rng([seed, i]).bit_generator.state
            assert c.road.np_random.bit_generator.state == fresh
        runs.append(state["feat"].numpy())
    assert str(root.np_random.bit_generator.state) == rng_state
    np.testing.assert_array_equal(runs[0], runs[1])


def test_policy_runs_an_episode_with_bounded_actions(one_thread):
    env_cfg = CFG.replace(duration=0.6)  # 6 decisions
    policy = policies.PolicySpec(name="oracle-ccem", options=TINY).build(env_cfg)
    pc = policy.cfg
    assert not pc.use_rl_expert and pc.uniform_router and pc.kernel == "reference"
    assert pc.use_memory_expert and pc.use_rule_expert
    actions = []
    act = policy.act
    policy.act = lambda obs: actions.append(act(obs)) or actions[-1]
    record = run_episode(HighwayCMDPEnv(env_cfg), policy, seed=1_000_000_000)
    assert record["steps"] == len(actions) >= 1
    a = np.stack(actions)
    assert np.isfinite(a).all() and (np.abs(a) <= 1.0).all()
    assert 0.0 <= record["policy_feasible_frac"] <= 1.0 and 0.0 <= record["policy_fallback"] <= 1.0
    assert 0 < record["policy_sim_steps_per_decision"] <= (8 + pc.n_components) * 3

    # the same seeds give the same actions; the planner memory is reset at episode start
    again = policies.PolicySpec(name="oracle-ccem", options=TINY).build(env_cfg)
    env = HighwayCMDPEnv(env_cfg)
    obs, info = env.reset(seed=1_000_000_000)
    again.reset(seed=1_000_000_000, info=info)
    for want in actions[:2]:
        got = again.act(obs)
        np.testing.assert_array_equal(got, want)
        obs, *_ = env.step(got)


def test_policy_detects_a_diverging_env():
    policy = policies.PolicySpec(name="oracle-ccem", options=TINY).build(CFG)
    env = HighwayCMDPEnv(CFG)
    obs, info = env.reset(seed=4)
    policy.reset(seed=4, info=info)
    policy.act(obs)
    obs, *_ = env.step(np.array([-1.0, 0.0]))  # not the policy's action
    with pytest.raises(RuntimeError, match="differs from its replica"):
        policy.act(obs)


def test_options_are_strict():
    assert "oracle-ccem" in policies._BUILDERS and policies.resolve("oracle-ccem").name == "oracle-ccem"
    method, seed, progress = oracle_config({})
    assert method.planner.candidates == 64 and seed == 0 and progress
    assert method.planner.components <= method.planner.elites < method.planner.candidates
    with pytest.raises(ConfigError, match="Did you mean 'candidates'"):
        oracle_config({"planner": {"candidatez": 64}})
    with pytest.raises(ConfigError, match="unknown option"):
        policies.PolicySpec(name="oracle-ccem", options={"horizon": 15}).build(CFG)
    with pytest.raises(ConfigError, match="use_rl_expert"):
        oracle_config({"planner": {"use_rl_expert": True}})
    with pytest.raises(ConfigError, match=r"planner\.horizon"):
        oracle_config({"planner": {"horizon": 0}})
    with pytest.raises(ConfigError, match="seed"):
        oracle_config({"seed": "x"})
    assert oracle_config({"planner": {"candidates": 16, "elites": 5}})[0].planner.elites == 5
