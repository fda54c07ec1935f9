import numpy as np
import pytest
import torch

from wmrmoe_ray.core.layout import DEFAULT_LAYOUT as L
from wmrmoe_ray.core.rule_expert import RuleExpert, RuleExpertConfig, idm_acceleration
from wmrmoe_ray.envs.highway_cmdp import HighwayCMDPEnv

from .conftest import make_obs

EXPERT = RuleExpert(L)


def decide(obs):
    action, target = EXPERT.decide(torch.as_tensor(obs))
    return action.numpy(), int(target)


def test_idm_matches_the_formula():
    cfg = RuleExpertConfig()
    v, vf, gap = torch.tensor([25.0]), torch.tensor([20.0]), torch.tensor([30.0])
    a = idm_acceleration(v, vf, gap, torch.tensor([True]), cfg)
    s_star = 10 + 25 * 1.5 + 25 * 5 / (2 * np.sqrt(3 * 5))
    expected = 3 * (1 - (25 / 30) ** 4) - 3 * (s_star / 30) ** 2
    assert a.item() == pytest.approx(expected, rel=1e-5)


def test_brakes_behind_a_slow_leader():
    # lane 1, leader 20 m ahead 10 m/s slower, both neighbour lanes blocked alongside
    obs = make_obs(L, ego_y=4.0, neighbours=[(20.0, 0.0, -10.0), (1.0, -4.0, 0.0), (-1.0, 4.0, 0.0)])
    action, target = decide(obs)
    assert target == 1
    assert action[0] < -0.5  # strong braking (a < -2.5 m/s^2)
    assert abs(action[1]) < 1e-3


def test_accelerates_on_a_free_road():
    action, target = decide(make_obs(L, ego_y=8.0, ego_v=22.0))
    assert target == 2 and action[0] > 0.2


def test_changes_into_a_free_faster_lane():
    # lane 1 blocked by a slow leader; lane 0 also slow; lane 2 empty
    obs = make_obs(L, ego_y=4.0, neighbours=[(25.0, 0.0, -8.0), (30.0, -4.0, -8.0)])
    action, target = decide(obs)
    assert target == 2
    assert action[1] > 0.1  # steer toward larger y (lane 2)


def test_keeps_its_lane_when_the_gap_is_unsafe():
    # same as above, but a vehicle in lane 2 is 8 m behind and 5 m/s faster
    obs = make_obs(L, ego_y=4.0, neighbours=[(25.0, 0.0, -8.0), (30.0, -4.0, -8.0), (-8.0, 4.0, 5.0)])
    _, target = decide(obs)
    assert target == 1
    # and a vehicle alongside in lane 2 blocks too
    obs = make_obs(L, ego_y=4.0, neighbours=[(25.0, 0.0, -8.0), (30.0, -4.0, -8.0), (2.0, 4.0, 0.0)])
    assert decide(obs)[1] == 1


def test_unseen_follower_blocks_a_change_when_every_slot_is_full():
    # four neighbours, none behind in lane 2: a follower could hide just beyond the 4th distance
    nbs = [(15.0, 0.0, -8.0), (16.0, -4.0, -8.0), (17.0, -4.0, -8.0), (18.0, 8.0, 0.0)]
    _, target = decide(make_obs(L, ego_y=4.0, neighbours=nbs))
    assert target == 1
    lenient = RuleExpert(L, RuleExpertConfig(assume_unseen_follower=False))
    assert int(lenient.decide(torch.as_tensor(make_obs(L, ego_y=4.0, neighbours=nbs)))[1]) == 2


@pytest.mark.parametrize("ego_y, outward", [(0.0, -1.0), (12.0, 1.0)])
def test_never_targets_a_lane_off_the_road(ego_y, outward):
    # outer lane, slow leader, the inner lane blocked: the only "free" side is off the road
    inner = -outward * 4.0
    obs = make_obs(L, ego_y=ego_y, neighbours=[(20.0, 0.0, -10.0), (0.0, inner, 0.0)])
    action, target = decide(obs)
    assert target == round(ego_y / 4.0)
    # heading toward the edge near it: steer back toward the road
    obs = make_obs(L, ego_y=ego_y + 0.8 * outward, heading=0.05 * outward)
    action, target = decide(obs)
    assert np.sign(action[1]) == -outward


def test_targets_stay_on_the_road_for_random_observations():
    gen = torch.Generator().manual_seed(0)
    obs = torch.rand(4096, L.obs_dim, generator=gen) * 2 - 1
    action, target = EXPERT.decide(obs)
    assert target.min() >= 0 and target.max() <= L.lanes_count - 1
    assert torch.all(action.abs() <= 1.0) and torch.isfinite(action).all()


def test_batched_equals_one_by_one():
    env = HighwayCMDPEnv(density="high")
    obs = [env.reset(seed=s)[0] for s in range(8)]
    batch = torch.as_tensor(np.stack(obs)).reshape(2, 4, -1)
    actions, targets = EXPERT.decide(batch)
    assert actions.shape == (2, 4, 2) and targets.shape == (2, 4)
    for i, o in enumerate(obs):
        a, t = EXPERT.decide(torch.as_tensor(o))
        torch.testing.assert_close(actions.reshape(8, 2)[i], a)
        assert targets.reshape(8)[i] == t


def test_closed_loop_short_episodes_stay_on_the_road():
    env = HighwayCMDPEnv(density="medium", duration=8.0)
    for seed in range(3):
        obs, _ = env.reset(seed=seed)
        done = False
        while not done:
            obs, _, term, trunc, info = env.step(EXPERT(torch.as_tensor(obs)).numpy())
            done = term or trunc
        assert not info["offroad"] and not info["crashed"]


def test_recentring_gains_apply_to_lane_keeping_only():
    soft = RuleExpert(L, RuleExpertConfig(recentre_kp_heading=2.5, recentre_kp_lateral=0.83))
    # 1.6 m left of lane 1's centre, heading further away, free road: it keeps lane 1
    drift = torch.as_tensor(make_obs(L, ego_y=5.6, heading=0.1))
    (a_hard, t_hard), (a_soft, t_soft) = EXPERT.decide(drift), soft.decide(drift)
    assert int(t_hard) == int(t_soft) == 1
    assert a_hard[1] < a_soft[1] < 0.0  # both steer back, the recentring gains less sharply
    assert a_hard[0] == pytest.approx(float(a_soft[0]))
    # a MOBIL lane change keeps the lane-change gains
    change = torch.as_tensor(make_obs(L, ego_y=4.0, neighbours=[(25.0, 0.0, -8.0), (30.0, -4.0, -8.0)]))
    (a_hard, t_hard), (a_soft, t_soft) = EXPERT.decide(change), soft.decide(change)
    assert int(t_hard) == int(t_soft) == 2
    assert torch.allclose(a_hard, a_soft)


def test_commit_offset_completes_a_begun_lane_change_when_safe():
    commit = RuleExpert(L, RuleExpertConfig(commit_offset=1.0))
    toward = torch.as_tensor(make_obs(L, ego_y=5.6, heading=0.1))  # 1.6 m toward lane 2, heading there
    assert int(EXPERT.decide(toward)[1]) == 1  # no gain in lane 2: MOBIL alone goes back
    action, target = commit.decide(toward)
    assert int(target) == 2 and action[1] > -0.05  # carries on instead of snapping back
    # not when heading back, not below the offset, not into an unsafe lane
    assert int(commit.decide(torch.as_tensor(make_obs(L, ego_y=5.6, heading=-0.1)))[1]) == 1
    assert int(commit.decide(torch.as_tensor(make_obs(L, ego_y=4.8, heading=0.1)))[1]) == 1
    blocked = make_obs(L, ego_y=5.6, heading=0.1, neighbours=[(1.0, 2.4, 0.0)])  # alongside in lane 2
    assert int(commit.decide(torch.as_tensor(blocked))[1]) == 1
    # on the road's edge lane there is no lane beyond to commit to
    edge = torch.as_tensor(make_obs(L, ego_y=(L.lanes_count - 1) * L.lane_width + 1.6, heading=0.1))
    assert int(commit.decide(edge)[1]) == L.lanes_count - 1


def test_heading_lookahead_brakes_for_the_leader_of_the_lane_the_heading_drifts_into():
    # the low-density crash of runs/e10 (seed 1001000011): the plan steers from lane 1 toward lane 0
    # at 33 m/s, where a car 16 m ahead is 11.6 m/s slower; lane 1 is free ahead
    look = RuleExpert(L, RuleExpertConfig(heading_lookahead=1.0))

    def acc(expert, heading, dy=-3.0):
        obs = make_obs(L, ego_y=3.0, ego_v=33.0, heading=heading, neighbours=[(16.0, dy, -11.6)])
        return float(expert.decide(torch.as_tensor(obs))[0][0])

    assert acc(EXPERT, -0.08) > -0.6  # its own lane is free: the plain rule barely brakes
    assert acc(look, -0.08) < -0.9  # heading into lane 0 within 1 s: brakes for its leader
    assert acc(look, +0.08) == pytest.approx(acc(EXPERT, +0.08))  # heading back to its lane centre
    assert acc(look, -0.01) == pytest.approx(acc(EXPERT, -0.01))  # not into lane 0 within 1 s
    # the slow car in lane 2 instead: not the lane the heading drifts into
    assert acc(look, -0.08, dy=5.0) == pytest.approx(acc(EXPERT, -0.08, dy=5.0))


def test_new_rule_options_are_range_checked():
    from wmrmoe_ray.core.strict_config import ConfigError, from_mapping

    for key in ("recentre_kp_lateral", "recentre_kp_heading", "commit_offset", "heading_lookahead"):
        with pytest.raises(ConfigError, match=f"rule.{key}"):
            from_mapping(RuleExpertConfig, {key: -1.0}).validate()
