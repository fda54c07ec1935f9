import numpy as np
import pytest

from wmrmoe_ray.rllib.replay import SequenceReplay


def episode(n, start, *, extra=None):
    rows = {
        "obs": np.arange(start, start + n, dtype=np.float32)[:, None].repeat(3, 1),
        "prev_action": np.zeros((n, 2), np.float32),
        "reward": np.arange(start, start + n, dtype=np.float32),
        "cost": np.zeros(n, np.float32),
        "cont": np.ones(n, np.float32),
        "is_first": np.eye(1, n, dtype=bool)[0],
    }
    rows.update(extra or {})
    return rows


def test_windows_are_consecutive_rows_and_start_a_sequence():
    rb = SequenceReplay(100, obs_dim=3, action_dim=2, seed=0)
    rb.add_episode(episode(30, 0))
    rb.add_episode(episode(30, 1000))
    batch = rb.sample(16, 8)
    assert batch["obs"].shape == (16, 8, 3) and batch["reward"].shape == (16, 8)
    assert batch["is_first"][:, 0].all()
    for b in range(16):
        r = batch["reward"][b]
        steps = np.diff(r)
        # consecutive inside an episode; a jump only where the next episode starts (is_first)
        for t, d in enumerate(steps, start=1):
            assert d == 1 or (batch["is_first"][b, t] and r[t] == 1000)


def test_ring_never_joins_newest_and_oldest_rows():
    rb = SequenceReplay(50, obs_dim=3, action_dim=2, seed=1)
    for i in range(7):
        rb.add_episode(episode(20, 100 * i))
    assert len(rb) == 50
    newest = 100 * 6 + 19
    for _ in range(50):
        batch = rb.sample(32, 10)
        r = batch["reward"]
        # a window never continues past the newest row into the oldest
        assert not np.any((r[:, :-1] == newest) & (r[:, 1:] != newest + 1))
        assert batch["is_first"][:, 0].all()


def test_extra_columns_and_validation():
    rb = SequenceReplay(10, obs_dim=3, action_dim=2, columns={"u": ((), np.float32), "w": ((3,), np.float32)})
    with pytest.raises(KeyError, match="lack columns"):
        rb.add_episode(episode(4, 0))
    rb.add_episode(episode(4, 0, extra={"u": np.ones(4, np.float32), "w": np.ones((4, 3), np.float32)}))
    bad = episode(4, 0, extra={"u": np.ones(4, np.float32), "w": np.ones((4, 3), np.float32)})
    bad["is_first"][0] = False
    with pytest.raises(ValueError, match="is_first"):
        rb.add_episode(bad)
    with pytest.raises(ValueError, match="fewer than one window"):
        rb.sample(2, 8)


def test_state_round_trip_keeps_rows_and_rng():
    rb = SequenceReplay(40, obs_dim=3, action_dim=2, seed=3)
    for i in range(5):
        rb.add_episode(episode(13, 100 * i))
    other = SequenceReplay(40, obs_dim=3, action_dim=2, seed=99)
    other.load_state_dict(rb.state_dict())
    a, b = rb.sample(8, 6), other.sample(8, 6)
    for key in a:
        np.testing.assert_array_equal(a[key], b[key])


def test_bytes_per_step_is_small():
    rb = SequenceReplay(1000, obs_dim=30, action_dim=2, columns={"trace": ((12,), np.float32)})
    assert rb.bytes_per_step < 250


def test_cost_prioritised_windows_hold_a_high_cost_row():
    rb = SequenceReplay(400, obs_dim=3, action_dim=2, seed=3)
    for i in range(12):  # wraps the ring: 12 x 40 rows into 400
        ep = episode(40, 100 * i)
        ep["cost"] = ep["cost"].copy()
        ep["cost"][-1] = 5.0  # the collision row ends every episode
        ep["cont"] = ep["cont"].copy()
        ep["cont"][-1] = 0.0
        rb.add_episode(ep)
    n_events = int((rb.data["cost"][: len(rb)] >= 1.0).sum())
    assert n_events == 10  # one per stored episode: rare among 400 rows
    hits, hits_uniform, n = 0, 0, 0
    for _ in range(50):
        batch = rb.sample(16, 8, cost_fraction=0.25, cost_threshold=1.0)
        assert batch["is_first"][:, 0].all()
        has = (batch["cost"] >= 1.0).any(axis=1)
        hits += int(has[:4].sum())  # round(0.25 * 16) = 4 prioritised windows come first
        hits_uniform += int(has[4:].sum())
        n += 1
        # still consecutive rows or a new episode start
        steps = np.diff(batch["reward"], axis=1)
        assert np.all((steps == 1) | batch["is_first"][:, 1:])
    assert hits == 4 * n  # every prioritised window holds the event
    assert hits_uniform < 0.5 * 12 * n  # uniform windows hold it about 8 / 40 of the time


def test_cost_prioritised_replay_without_events_is_uniform():
    a = SequenceReplay(100, obs_dim=3, action_dim=2, seed=4)
    b = SequenceReplay(100, obs_dim=3, action_dim=2, seed=4)
    for rb in (a, b):
        rb.add_episode(episode(60, 0))
    x = a.sample(8, 5)
    y = b.sample(8, 5, cost_fraction=0.5)
    assert np.array_equal(x["reward"], y["reward"])


def test_recency_mixed_replay_draws_the_newest_rows():
    rb = SequenceReplay(1_000, obs_dim=3, action_dim=2, seed=5)
    for i in range(20):  # 800 rows; reward counts the row's age: the newest rows are 700..799
        rb.add_episode(episode(40, 40 * i))
    newest = 100
    for _ in range(20):
        batch = rb.sample(16, 8, recent_fraction=0.5, recent_steps=newest)
        first = batch["reward"][:, 0]
        assert (first[:8] >= 800 - newest).all()  # round(0.5 * 16) recent windows come first
        assert (batch["reward"][:8, -1] <= 799).all()  # and end inside the stored rows
    # uniform windows reach the old rows: the check above can fail
    uniform = np.concatenate([rb.sample(16, 8)["reward"][:, 0] for _ in range(20)])
    assert (uniform < 800 - newest).mean() > 0.5


def test_recency_mixed_replay_shares_the_batch_with_cost_windows():
    rb = SequenceReplay(400, obs_dim=3, action_dim=2, seed=6)
    for i in range(8):
        ep = episode(40, 40 * i)
        ep["cost"] = ep["cost"].copy()
        ep["cost"][5] = 5.0  # an early event in every episode: old ones included
        rb.add_episode(ep)
    batch = rb.sample(16, 8, cost_fraction=0.25, cost_threshold=1.0, recent_fraction=0.5, recent_steps=40)
    assert (batch["cost"][:4] >= 1.0).any(axis=1).all()  # the cost windows stay first
    assert (batch["reward"][4:12, 0] >= 280).all()  # then 8 windows inside the newest 40 rows
